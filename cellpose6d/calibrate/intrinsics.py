"""Camera intrinsics and lens distortion from board views (``cv2.calibrateCameraExtended``).

Views whose reprojection error stands out from the others (a moved board, motion blur, a
mis-detected corner) are flagged and the camera is re-calibrated without them; the corners'
coverage of the frame is measured and drawn, and too few views, too little coverage or too
little board tilt come with a recommendation.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..types import CameraIntrinsics
from .boards import BoardDetector, Detection

MIN_VIEWS = 4  # fewer usable views leave focal length and distortion undetermined
COVERAGE_GRID = (8, 6)  # image cells (cols, rows) for the coverage figure
RECOMMENDED_VIEWS = 10
RECOMMENDED_COVERAGE = 0.6
RECOMMENDED_TILT_DEG = 20.0


@dataclass
class ViewError:
    """Per-view reprojection RMS (px) and whether the view was rejected as an outlier."""

    name: str
    n_corners: int
    rms_px: float
    rejected: bool = False


@dataclass
class IntrinsicsResult:
    """Calibrated camera (``intrinsics`` carries ``dist``), RMS reprojection error (px) over the
    kept views, per-view errors, images without a board, coverage (fraction of
    ``COVERAGE_GRID`` cells holding a corner), the board poses ``T_cam_board`` (4x4, m) of
    the kept views, the intrinsics' standard deviations and the recommendations."""

    intrinsics: CameraIntrinsics
    rms_px: float
    views: list[ViewError]
    not_found: list[str]
    coverage: float
    T_cam_board: dict[str, np.ndarray]
    std: dict[str, float] = field(default_factory=dict)
    tilt_range_deg: float = 0.0
    recommendations: list[str] = field(default_factory=list)

    @property
    def rejected(self) -> list[str]:
        return [v.name for v in self.views if v.rejected]

    def summary(self) -> dict:
        """Plain-number summary for the cell file and reports."""
        K = self.intrinsics
        return {"rms_px": round(self.rms_px, 4), "views_used": len(self.views) - len(self.rejected),
                "views_rejected": self.rejected, "board_not_found": self.not_found,
                "coverage": round(self.coverage, 3), "tilt_range_deg": round(self.tilt_range_deg, 1),
                "per_view_rms_px": {v.name: round(v.rms_px, 4) for v in self.views},
                "std_px": {k: round(v, 4) for k, v in self.std.items()},
                "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}


def detect_views(images: list[tuple[str, np.ndarray]], detector: BoardDetector,
                 progress: bool = False) -> tuple[dict[str, Detection], list[str]]:
    """Detect the board in each (name, image); returns ({name: Detection}, names without a board)."""
    it = images
    if progress:
        from tqdm import tqdm
        it = tqdm(images, desc="detect board", unit="img")
    found, missing = {}, []
    for name, img in it:
        d = detector.detect(img)
        if d is None:
            missing.append(name)
        else:
            found[name] = d
    return found, missing


def load_images(paths: list[str | Path]) -> list[tuple[str, np.ndarray]]:
    """Read image files as (basename, (H, W) uint8 grey); all must have one size."""
    out = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise InputError(f"image {p} does not exist")
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"could not read image {p}; expected PNG/JPG")
        out.append((p.name, img))
    sizes = {im.shape for _, im in out}
    if len(sizes) > 1:
        raise InputError(f"calibration images have different sizes {sorted(sizes)}; expected one camera's images")
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise InputError("calibration images must have distinct file names (poses are matched by name)")
    return out


def calibrate_intrinsics(detections: dict[str, Detection], image_size: tuple[int, int],
                         n_coeffs: int = 5, not_found: list[str] | None = None,
                         outlier_factor: float = 3.0, outlier_min_px: float = 0.3,
                         min_views: int = MIN_VIEWS) -> IntrinsicsResult:
    """Calibrate K and distortion from detected corners.

    Args:
        detections: {image name: Detection} of the views where the board was found.
        image_size: (width, height) in pixels.
        n_coeffs: 5 (k1 k2 p1 p2 k3) or 8 (rational model, + k4 k5 k6).
        outlier_factor, outlier_min_px: a view is rejected when its RMS exceeds both
            ``outlier_factor`` x the median view RMS and ``outlier_min_px``; the camera is
            re-calibrated without the rejected views (at most 3 rounds, never below
            ``min_views`` views).
    """
    if n_coeffs not in (5, 8):
        raise InputError(f"distortion model must have 5 or 8 coefficients, got {n_coeffs}")
    not_found = list(not_found or [])
    if len(detections) < min_views:
        raise InputError(f"board found in {len(detections)} images (not found in: {', '.join(not_found) or 'none'}); "
                         f"expected at least {min_views} usable views")
    W, H = int(image_size[0]), int(image_size[1])
    flags = cv2.CALIB_RATIONAL_MODEL if n_coeffs == 8 else 0
    names = list(detections)
    kept = list(names)
    rejected: set[str] = set()
    for _ in range(4):
        obj = [detections[n].object_points.astype(np.float32) for n in kept]
        img = [detections[n].image_points.astype(np.float32) for n in kept]
        rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
            obj, img, (W, H), None, None, flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
        per_view = per_view.reshape(-1)
        med = float(np.median(per_view))
        bad = [n for n, e in zip(kept, per_view) if e > outlier_factor * med and e > outlier_min_px]
        if not bad or len(kept) - len(bad) < min_views:
            break
        rejected |= set(bad)
        kept = [n for n in kept if n not in rejected]
    errors = dict(zip(kept, per_view))
    views = []
    for n in names:
        if n in errors:
            views.append(ViewError(n, len(detections[n].ids), float(errors[n])))
        else:  # rejected: its error against the final camera (solvePnP with the kept intrinsics)
            views.append(ViewError(n, len(detections[n].ids), _view_rms(detections[n], K, dist), rejected=True))
    intr = CameraIntrinsics.from_K(K, W, H, dist.reshape(-1)[:n_coeffs])
    poses = {}
    for n, rv, tv in zip(kept, rvecs, tvecs):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rv)[0]
        T[:3, 3] = np.asarray(tv).reshape(3)
        poses[n] = T
    std_in = std_in.reshape(-1)
    std = {"fx": float(std_in[0]), "fy": float(std_in[1]), "cx": float(std_in[2]), "cy": float(std_in[3])}
    cov = coverage([detections[n] for n in kept], (W, H))
    tilts = [np.degrees(np.arccos(np.clip(abs(T[2, 2]), 0, 1))) for T in poses.values()]
    tilt_range = float(max(tilts) - min(tilts)) if tilts else 0.0
    res = IntrinsicsResult(intr, float(rms), views, not_found, cov, poses, std, tilt_range)
    res.recommendations = recommend(res)
    return res


def _view_rms(d: Detection, K: np.ndarray, dist: np.ndarray) -> float:
    ok, rv, tv = cv2.solvePnP(d.object_points, d.image_points, K, dist)
    if not ok:
        return float("inf")
    uv, _ = cv2.projectPoints(d.object_points, rv, tv, K, dist)
    return float(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - d.image_points) ** 2, axis=1))))


def coverage_grid(detections: list[Detection], image_size: tuple[int, int],
                  grid: tuple[int, int] = COVERAGE_GRID) -> np.ndarray:
    """(rows, cols) int counts of detected corners per image cell."""
    W, H = image_size
    counts = np.zeros((grid[1], grid[0]), dtype=np.int64)
    for d in detections:
        c = np.clip((d.image_points[:, 0] / W * grid[0]).astype(int), 0, grid[0] - 1)
        r = np.clip((d.image_points[:, 1] / H * grid[1]).astype(int), 0, grid[1] - 1)
        np.add.at(counts, (r, c), 1)
    return counts


def coverage(detections: list[Detection], image_size: tuple[int, int]) -> float:
    """Fraction of the ``COVERAGE_GRID`` image cells holding at least one detected corner."""
    return float((coverage_grid(detections, image_size) > 0).mean())


def recommend(res: IntrinsicsResult) -> list[str]:
    """What to capture next when views, coverage or tilt are too few (empty when fine)."""
    out = []
    n_used = len(res.views) - len(res.rejected)
    if n_used < RECOMMENDED_VIEWS:
        out.append(f"only {n_used} usable views: capture at least {RECOMMENDED_VIEWS} (15 recommended)")
    if res.coverage < RECOMMENDED_COVERAGE:
        out.append(f"corners cover {res.coverage:.0%} of the image cells (< {RECOMMENDED_COVERAGE:.0%}): add views "
                   "with the board near the image corners and edges, where the distortion is strongest")
    if res.tilt_range_deg < RECOMMENDED_TILT_DEG:
        out.append(f"board tilt varies by only {res.tilt_range_deg:.0f} deg: tilt the board 20-45 deg towards "
                   "different sides; fronto-parallel views leave focal length and distance ambiguous")
    if res.rejected:
        out.append(f"{len(res.rejected)} outlier view(s) rejected ({', '.join(res.rejected)}): "
                   "check them for motion blur or a board that moved")
    return out


def draw_coverage(detections: dict[str, Detection], res: IntrinsicsResult, path: str | Path) -> Path:
    """PNG of the frame with every detected corner (kept views coloured by view, rejected
    views as red crosses) over the coverage grid (uncovered cells shaded red)."""
    W, H = res.intrinsics.width, res.intrinsics.height
    img = np.full((H, W, 3), 40, np.uint8)
    kept = [detections[v.name] for v in res.views if not v.rejected]
    counts = coverage_grid(kept, (W, H))
    gc, gr = COVERAGE_GRID
    for r in range(gr):
        for c in range(gc):
            x0, x1 = c * W // gc, (c + 1) * W // gc
            y0, y1 = r * H // gr, (r + 1) * H // gr
            if counts[r, c] == 0:
                img[y0:y1, x0:x1] = (40, 40, 110)
            cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), (90, 90, 90), 1)
    rad = max(2, W // 320)
    for k, v in enumerate(res.views):
        d = detections[v.name]
        if v.rejected:
            for u, w in d.image_points:
                cv2.drawMarker(img, (int(round(u)), int(round(w))), (0, 0, 255), cv2.MARKER_TILTED_CROSS, 3 * rad, 1)
            continue
        hue = int(180 * k / max(1, len(res.views)))
        col = cv2.cvtColor(np.uint8([[[hue, 200, 255]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
        for u, w in d.image_points:
            cv2.circle(img, (int(round(u)), int(round(w))), rad, col, -1, cv2.LINE_AA)
    txt = (f"{len(kept)} views, RMS {res.rms_px:.3f} px, coverage {res.coverage:.0%}"
           + (f", rejected {len(res.rejected)}" if res.rejected else ""))
    fs = max(0.5, W / 1600)
    cv2.putText(img, txt, (10, int(30 * fs)), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), max(1, int(2 * fs)),
                cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    return path
