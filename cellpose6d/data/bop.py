"""BOP-format datasets: reader (frames + ground truth + masks), scene writer, results CSV.

BOP conventions (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):

- ``scene_camera.json``: per image ``cam_K`` (9 numbers, row-major), ``depth_scale``
  (depth PNG value x depth_scale = millimetres), optional ``cam_R_w2c`` / ``cam_t_w2c``
  (world -> camera, t in mm). Here world = robot base, so ``T_base_cam = inv(T_cam_world)``.
- ``scene_gt.json``: per image a list of ``{obj_id, cam_R_m2c (row-major), cam_t_m2c (mm)}``.
- ``scene_gt_info.json``: per image, per GT instance ``visib_fract``, ``px_count_*``, ``bbox_*``.
- ``rgb/IMID.png|jpg`` (or ``gray/``), ``depth/IMID.png`` (uint16), ``mask_visib/IMID_GTIDX.png``.

Inside the package everything is metres: poses are 4x4 float64 ``T_cam_obj``.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator

import cv2
import numpy as np

from ..errors import DatasetError, InputError
from ..types import CameraIntrinsics, Frame, Instance

if TYPE_CHECKING:
    from ..objects.model import ObjectLibrary

SPLIT_PREFERENCE = ("test", "val", "train_pbr", "train", "train_real", "train_synt", "train_synth")
RGB_DIRS = ("rgb", "gray")
IMG_EXTS = (".png", ".jpg", ".jpeg", ".tif")


@dataclass
class GTInstance:
    """One annotated object instance.

    obj_id: BOP object id. T_cam_obj: 4x4 float64 (metres). mask_visib: (H, W) bool visible
    pixels, or None when the dataset has no masks. visib_fract: visible / projected pixels
    (NaN when the dataset has no scene_gt_info.json). gt_index: position in scene_gt.json.
    """

    obj_id: int
    T_cam_obj: np.ndarray
    mask_visib: np.ndarray | None
    visib_fract: float
    gt_index: int
    info: dict[str, Any] = field(default_factory=dict)  # raw scene_gt_info entry (px counts, bboxes)


@dataclass
class BopSample:
    """One image of a BOP scene: the Frame (depth metres or None, rgb or None, intrinsics,
    T_base_cam when the dataset gives cam_R_w2c/cam_t_w2c) and its ground truth."""

    scene_id: int
    im_id: int
    frame: Frame
    gt: list[GTInstance]
    # Optional side data. The synthetic generator puts "depth_clean" (H, W) float32 m (noise-free),
    # "depth_raw" (H, W) uint16 as written, "depth_scale_mm", "px_count_all" and "bbox_obj" per GT here.
    extras: dict[str, Any] = field(default_factory=dict)


def gt_instances(sample: BopSample, library: ObjectLibrary, min_visib: float = 0.0,
                 min_px: int = 0) -> tuple[list[Instance], list[GTInstance]]:
    """The sample's GT visible masks as segmenter-free ``Instance``s (known class, source
    "gt", ``instance_id = gt_index``) and their GT entries, in GT order.

    Kept: objects in ``library`` with a visible mask, ``visib_fract >= min_visib`` (NaN, no
    scene_gt_info.json, counts as fully visible) and at least ``min_px`` mask pixels.
    """
    insts, gts = [], []
    for g in sample.gt:
        vf = g.visib_fract if np.isfinite(g.visib_fract) else 1.0
        if g.obj_id not in library or g.mask_visib is None or vf < min_visib or int(g.mask_visib.sum()) < min_px:
            continue
        insts.append(Instance(g.mask_visib, [library[g.obj_id].name], source="gt", instance_id=g.gt_index))
        gts.append(g)
    return insts, gts


# ----------------------------------------------------------------------------------------
# low-level helpers
# ----------------------------------------------------------------------------------------
def load_json(path: Path, required: bool = True) -> Any:
    """Parse a JSON file; DatasetError names the file when it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        if required:
            raise DatasetError(f"{path}: file not found; expected a BOP JSON file here")
        return None
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: malformed JSON ({e}); expected a BOP JSON object keyed by image id") from e


def _imid_dict(data: Any, path: Path) -> dict[int, Any]:
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object keyed by image id, got {type(data).__name__}")
    out = {}
    for k, v in data.items():
        try:
            out[int(k)] = v
        except ValueError as e:
            raise DatasetError(f"{path}: key {k!r} is not an integer image id") from e
    return out


def _floats(v: Any, n: int, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{what}: expected {n} numbers, got {v!r}") from e
    if a.size != n or not np.all(np.isfinite(a)):
        raise DatasetError(f"{what}: expected {n} finite numbers, got {a.size} ({v!r})")
    return a


def pose_from_bop(R: Any, t_mm: Any, what: str) -> np.ndarray:
    """4x4 metres pose from BOP row-major R (9) and t in mm (3)."""
    T = np.eye(4)
    T[:3, :3] = _floats(R, 9, f"{what} R").reshape(3, 3)
    T[:3, 3] = _floats(t_mm, 3, f"{what} t").reshape(3) / 1000.0
    R = T[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > 0.05 or np.linalg.det(R) <= 0:
        raise DatasetError(f"{what}: R is not a rotation matrix (|R R^T - I| = {err:.3g}, det = {np.linalg.det(R):.3g})")
    if err > 1e-9:
        # Some official GT (e.g. LM-O) is stored with ~1e-2 non-orthonormality: snap to the
        # closest rotation (SVD) so downstream pose checks hold.
        U, _, Vt = np.linalg.svd(R)
        T[:3, :3] = U @ Vt
    return T


def pose_to_bop(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(R row-major 9 floats, t in mm 3 floats) of a 4x4 metres pose."""
    T = np.asarray(T, dtype=np.float64)
    return [float(x) for x in T[:3, :3].reshape(-1)], [float(x) for x in T[:3, 3] * 1000.0]


def read_image(path: Path, what: str) -> np.ndarray:
    """Read a PNG/JPG unchanged (uint16 depth stays uint16; colour is returned RGB)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot read {what} image (missing or not an image file)")
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)
    return img


def _find_image(folder: Path, stem: str) -> Path | None:
    for ext in IMG_EXTS:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def _is_scene_dir(p: Path) -> bool:
    return p.is_dir() and (p / "scene_camera.json").is_file()


def _scene_dirs(split: Path) -> list[Path]:
    return sorted((p for p in split.iterdir() if _is_scene_dir(p) and p.name.isdigit()), key=lambda p: int(p.name))


# ----------------------------------------------------------------------------------------
# reader
# ----------------------------------------------------------------------------------------
class _Scene:
    """Parsed JSONs of one scene folder."""

    def __init__(self, d: Path) -> None:
        self.dir = d
        try:
            self.scene_id = int(d.name)
        except ValueError:
            self.scene_id = 0
        cam_p, gt_p, info_p = d / "scene_camera.json", d / "scene_gt.json", d / "scene_gt_info.json"
        self.cams = _imid_dict(load_json(cam_p), cam_p)
        gt = load_json(gt_p, required=False)
        self.gts = _imid_dict(gt, gt_p) if gt is not None else {}
        info = load_json(info_p, required=False)
        self.infos = _imid_dict(info, info_p) if info is not None else None
        self.im_ids = sorted(self.cams)
        self.rgb_dir = next((d / n for n in RGB_DIRS if (d / n).is_dir()), None)
        self.depth_dir = d / "depth" if (d / "depth").is_dir() else None
        self.mask_dir = d / "mask_visib" if (d / "mask_visib").is_dir() else None
        if self.rgb_dir is None and self.depth_dir is None:
            raise DatasetError(f"{d}: has neither rgb/ (or gray/) nor depth/; expected BOP image folders")


class BopDataset:
    """Iterate a BOP dataset as :class:`BopSample` (frames + ground truth + visible masks).

    ``root`` may be a dataset dir (containing ``test/``, ``train_pbr/``, ...; pick one with
    ``split_dir``, else the first of :data:`SPLIT_PREFERENCE` present), a split dir
    containing scene folders, or a single scene folder. ``load_rgb/load_depth/load_masks``
    skip reading those images (faster iteration of ground truth only).
    """

    def __init__(self, root: str | Path, split_dir: str | None = None, *, load_rgb: bool = True,
                 load_depth: bool = True, load_masks: bool = True) -> None:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: not a directory; expected a BOP dataset, split or scene folder")
        self.load_rgb, self.load_depth, self.load_masks = load_rgb, load_depth, load_masks
        if split_dir is not None:
            split = root / split_dir
            if not split.is_dir():
                raise DatasetError(f"{split}: split folder not found in {root}")
            scene_dirs = _scene_dirs(split)
        elif _is_scene_dir(root):
            scene_dirs = [root]
        elif _scene_dirs(root):
            scene_dirs = _scene_dirs(root)
        else:
            scene_dirs = []
            for name in SPLIT_PREFERENCE + tuple(sorted(p.name for p in root.iterdir() if p.is_dir())):
                if (root / name).is_dir() and _scene_dirs(root / name):
                    scene_dirs = _scene_dirs(root / name)
                    break
        if not scene_dirs:
            raise DatasetError(
                f"{root}: no BOP scene folders found; expected NNNNNN/scene_camera.json under the root, "
                f"a split folder ({', '.join(SPLIT_PREFERENCE)}) or the root itself"
            )
        self.root = root
        self._scenes = [_Scene(d) for d in scene_dirs]
        self.index: list[tuple[int, int]] = [(si, im) for si, s in enumerate(self._scenes) for im in s.im_ids]

    @property
    def scene_ids(self) -> list[int]:
        return [s.scene_id for s in self._scenes]

    @property
    def has_gt(self) -> bool:
        """Every scene has ground-truth poses (``scene_gt.json``)."""
        return all((s.dir / "scene_gt.json").is_file() for s in self._scenes)

    @property
    def has_masks(self) -> bool:
        """Every scene has visible-part masks (``mask_visib/``)."""
        return all(s.mask_dir is not None for s in self._scenes)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> BopSample:
        if not -len(self.index) <= i < len(self.index):
            raise IndexError(f"sample {i} out of range 0..{len(self.index) - 1}")
        si, im = self.index[i]
        return self._load(self._scenes[si], im)

    def samples(self) -> Iterator[BopSample]:
        """All images of all scenes, in (scene_id, im_id) order."""
        for si, im in self.index:
            yield self._load(self._scenes[si], im)

    __iter__ = samples

    def sample(self, scene_id: int, im_id: int) -> BopSample:
        for s in self._scenes:
            if s.scene_id == scene_id:
                if im_id not in s.cams:
                    raise DatasetError(f"{s.dir}: image {im_id} not in scene_camera.json")
                return self._load(s, im_id)
        raise DatasetError(f"{self.root}: scene {scene_id} not found (scenes: {self.scene_ids})")

    # -- one image ------------------------------------------------------------------------
    def _load(self, s: _Scene, im: int) -> BopSample:
        cam_p = s.dir / "scene_camera.json"
        cam = s.cams[im]
        if not isinstance(cam, dict) or "cam_K" not in cam:
            raise DatasetError(f"{cam_p}: image {im} has no 'cam_K'; expected 9 row-major numbers")
        stem = f"{im:06d}"
        rgb = depth_raw = None
        if s.rgb_dir is not None and self.load_rgb:
            p = _find_image(s.rgb_dir, stem)
            if p is None:
                raise DatasetError(f"{s.rgb_dir}: image {stem}.png/.jpg not found (listed in {cam_p.name})")
            rgb = read_image(p, "rgb")
            if rgb.ndim == 2:  # gray/ datasets (e.g. ITODD): replicate to 3 channels
                rgb = np.repeat(rgb[:, :, None], 3, axis=2)
            if rgb.dtype != np.uint8:
                raise DatasetError(f"{p}: expected an 8-bit colour image, got {rgb.dtype}")
        if s.depth_dir is not None and self.load_depth:
            p = _find_image(s.depth_dir, stem)
            if p is None:
                raise DatasetError(f"{s.depth_dir}: depth image {stem}.png not found (listed in {cam_p.name})")
            depth_raw = read_image(p, "depth")
            if depth_raw.ndim != 2:
                raise DatasetError(f"{p}: expected a single-channel depth image, got shape {depth_raw.shape}")
        if rgb is None and depth_raw is None:
            raise DatasetError(f"{s.dir}: image {im}: nothing to load (rgb and depth both disabled or absent)")
        H, W = (depth_raw if depth_raw is not None else rgb).shape[:2]
        try:
            K = CameraIntrinsics.from_K(_floats(cam["cam_K"], 9, f"{cam_p}: image {im} cam_K"), W, H)
        except InputError as e:
            raise DatasetError(f"{cam_p}: image {im}: {e}") from e
        T_base_cam = None
        if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
            T_cam_world = pose_from_bop(cam["cam_R_w2c"], cam["cam_t_w2c"], f"{cam_p}: image {im} cam_*_w2c")
            T_base_cam = _invert(T_cam_world)
        scale_mm = float(cam.get("depth_scale", 1.0))
        if depth_raw is not None and (not math.isfinite(scale_mm) or scale_mm <= 0):
            raise DatasetError(f"{cam_p}: image {im}: depth_scale must be > 0 (mm per unit), got {scale_mm}")
        try:
            frame = Frame.from_raw(depth_raw, K, depth_scale_m=scale_mm / 1000.0, rgb=rgb, T_base_cam=T_base_cam,
                                   frame_id=f"{s.scene_id:06d}/{stem}")
        except InputError as e:
            raise DatasetError(f"{s.dir}: image {im}: {e}") from e
        return BopSample(s.scene_id, im, frame, self._gt(s, im, H, W))

    def _gt(self, s: _Scene, im: int, H: int, W: int) -> list[GTInstance]:
        gt_p, info_p = s.dir / "scene_gt.json", s.dir / "scene_gt_info.json"
        entries = s.gts.get(im, [])
        if not isinstance(entries, list):
            raise DatasetError(f"{gt_p}: image {im}: expected a list of GT instances")
        infos = None
        if s.infos is not None:
            infos = s.infos.get(im)
            if not isinstance(infos, list) or len(infos) != len(entries):
                raise DatasetError(f"{info_p}: image {im}: expected {len(entries)} entries matching scene_gt.json, "
                                   f"got {len(infos) if isinstance(infos, list) else type(infos).__name__}")
        out = []
        for k, e in enumerate(entries):
            if not isinstance(e, dict) or not {"obj_id", "cam_R_m2c", "cam_t_m2c"} <= set(e):
                raise DatasetError(f"{gt_p}: image {im} instance {k}: expected keys obj_id, cam_R_m2c, cam_t_m2c")
            T = pose_from_bop(e["cam_R_m2c"], e["cam_t_m2c"], f"{gt_p}: image {im} instance {k}")
            mask = None
            if s.mask_dir is not None and self.load_masks:
                p = s.mask_dir / f"{im:06d}_{k:06d}.png"
                if not p.is_file():
                    raise DatasetError(f"{p}: visible mask not found; expected mask_visib/IMID_GTIDX.png for every "
                                       "instance in scene_gt.json")
                m = read_image(p, "mask")
                if m.shape[:2] != (H, W):
                    raise DatasetError(f"{p}: mask is {m.shape[1]}x{m.shape[0]}, image is {W}x{H}")
                mask = (m if m.ndim == 2 else m[..., 0]) > 0
            info = infos[k] if infos is not None else {}
            vf = float(info.get("visib_fract", float("nan"))) if isinstance(info, dict) else float("nan")
            out.append(GTInstance(int(e["obj_id"]), T, mask, vf, k, dict(info) if isinstance(info, dict) else {}))
        return out


def _invert(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


# ----------------------------------------------------------------------------------------
# scene writer
# ----------------------------------------------------------------------------------------
def _json_dump(obj: dict[str, Any], path: Path) -> None:
    """One image per line (bop_toolkit style, compact). Fixed key order + repr floats ->
    byte-identical files for identical content."""
    lines = [f"  {json.dumps(k)}: {json.dumps(v, separators=(', ', ': '))}" for k, v in obj.items()]
    path.write_text("{\n" + ",\n".join(lines) + ("\n}\n" if lines else "}\n"))


def _bbox(mask: np.ndarray) -> list[int]:
    """BOP bbox [x, y, w, h] of a bool mask; [-1, -1, 0, 0] when empty (bop_toolkit convention)."""
    vs, us = np.nonzero(mask)
    if us.size == 0:
        return [-1, -1, 0, 0]
    return [int(us.min()), int(vs.min()), int(us.max() - us.min() + 1), int(vs.max() - vs.min() + 1)]


def _png_params(level: int, strategy: str, filt: str) -> list[int]:
    """cv2.imwrite PNG parameters; the filter flag only exists in newer OpenCV builds."""
    p = [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, getattr(cv2, strategy)]
    if hasattr(cv2, "IMWRITE_PNG_FILTER") and hasattr(cv2, filt):
        p += [cv2.IMWRITE_PNG_FILTER, getattr(cv2, filt)]
    return p


class BopSceneWriter:
    """Write one BOP scene folder image by image; ``close()`` writes the three JSON files.

    depth is stored as uint16 PNG with ``depth_scale`` mm per unit (default 0.1 like YCB-V:
    0.1 mm resolution, max 6.5535 m). Masks are 0/255 uint8 PNGs.
    """

    def __init__(self, scene_dir: str | Path, depth_scale_mm: float = 0.1, rgb_ext: str = ".png",
                 png_compression: int = 3) -> None:
        self.dir = Path(scene_dir)
        # Encoder settings measured on 640x480 frames (CPU ms, see benchmarks/synth_throughput.py):
        # noisy depth/RGB barely compress with LZ77, so Huffman-only + the cheap SUB filter costs
        # 10 ms instead of 45 ms for a 3 % larger file; binary masks are runs: RLE without filter
        # takes 0.6 ms instead of 3 ms. All still plain 8/16-bit PNGs any reader loads.
        c = int(png_compression)
        self._png = _png_params(c, "IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY", "IMWRITE_PNG_FILTER_SUB")
        self._png_mask = _png_params(c, "IMWRITE_PNG_STRATEGY_RLE", "IMWRITE_PNG_FILTER_NONE")
        self.depth_scale_mm = float(depth_scale_mm)
        self.rgb_ext = rgb_ext
        for sub in ("rgb", "depth", "mask_visib"):
            (self.dir / sub).mkdir(parents=True, exist_ok=True)
        self.cams: dict[str, Any] = {}
        self.gts: dict[str, Any] = {}
        self.infos: dict[str, Any] = {}

    def add(self, im_id: int, frame: Frame, gt: list[GTInstance], px_count_all: list[int] | None = None,
            bbox_obj: list[list[int]] | None = None, depth_raw: np.ndarray | None = None) -> None:
        """Write images of one frame and record its camera + GT. ``px_count_all[k]``: pixels of
        instance k rendered alone (for visib_fract). ``frame.depth`` is written in units of
        depth_scale (values above 65535 units are clipped to 0 = missing), unless ``depth_raw``
        (H, W) uint16 already in those units is given (written as is)."""
        stem = f"{im_id:06d}"
        K = frame.intrinsics
        cam: dict[str, Any] = {"cam_K": [float(x) for x in K.K.reshape(-1)], "depth_scale": self.depth_scale_mm}
        if frame.T_base_cam is not None:
            R, t = pose_to_bop(_invert(frame.T_base_cam))
            cam["cam_R_w2c"], cam["cam_t_w2c"] = R, t
        self.cams[str(im_id)] = cam
        if frame.rgb is not None:
            ok = cv2.imwrite(str(self.dir / "rgb" / f"{stem}{self.rgb_ext}"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR),
                             self._png if self.rgb_ext == ".png" else [cv2.IMWRITE_JPEG_QUALITY, 95])
            if not ok:
                raise DatasetError(f"{self.dir / 'rgb'}: could not write {stem}{self.rgb_ext}")
        valid = None
        if depth_raw is not None:
            if depth_raw.dtype != np.uint16 or depth_raw.shape != frame.shape:
                raise InputError(f"depth_raw must be {frame.shape} uint16, got {depth_raw.shape} {depth_raw.dtype}")
            cv2.imwrite(str(self.dir / "depth" / f"{stem}.png"), depth_raw, self._png)
            valid = depth_raw > 0
        elif frame.depth is not None:
            units = np.round(frame.depth.astype(np.float64) * 1000.0 / self.depth_scale_mm)
            units[(units > 65535) | (units < 0)] = 0
            d16 = units.astype(np.uint16)
            cv2.imwrite(str(self.dir / "depth" / f"{stem}.png"), d16, self._png)
            valid = d16 > 0
        gts, infos = [], []
        for k, g in enumerate(gt):
            R, t = pose_to_bop(g.T_cam_obj)
            gts.append({"cam_R_m2c": R, "cam_t_m2c": t, "obj_id": int(g.obj_id)})
            m = g.mask_visib if g.mask_visib is not None else np.zeros(frame.shape, bool)
            cv2.imwrite(str(self.dir / "mask_visib" / f"{stem}_{k:06d}.png"), m.astype(np.uint8) * 255, self._png_mask)
            n_vis = int(m.sum())
            n_all = int(px_count_all[k]) if px_count_all is not None else n_vis
            infos.append({
                "bbox_obj": bbox_obj[k] if bbox_obj is not None else _bbox(m),
                "bbox_visib": _bbox(m),
                "px_count_all": n_all,
                "px_count_valid": int((m & valid).sum()) if valid is not None else n_vis,
                "px_count_visib": n_vis,
                "visib_fract": float(g.visib_fract),
            })
        self.gts[str(im_id)] = gts
        self.infos[str(im_id)] = infos

    def close(self) -> None:
        _json_dump(self.cams, self.dir / "scene_camera.json")
        _json_dump(self.gts, self.dir / "scene_gt.json")
        _json_dump(self.infos, self.dir / "scene_gt_info.json")


# ----------------------------------------------------------------------------------------
# results CSV (bop_toolkit format)
# ----------------------------------------------------------------------------------------
RESULTS_HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]


@dataclass
class ResultRow:
    """One pose estimate: R (3x3) and t_m (3,) of T_cam_obj in metres; time_s = seconds spent
    on the whole image (bop_toolkit: identical for all rows of an image; -1 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_m: np.ndarray
    time_s: float

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t_m = np.asarray(self.t_m, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t_m)) and math.isfinite(self.score)):
            raise InputError(f"result row scene {self.scene_id} im {self.im_id} obj {self.obj_id}: "
                             "R, t and score must be finite")


def write_results_csv(path: str | Path, rows: Iterable[ResultRow]) -> Path:
    """Write BOP results: ``scene_id,im_id,obj_id,score,R,t,time``; R row-major space-separated,
    t in mm, time in s. Raises InputError when the rows of one image carry different times
    (the bop_toolkit rejects such files)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    times: dict[tuple[int, int], float] = {}
    lines = [",".join(RESULTS_HEADER)]
    for r in rows:
        key = (int(r.scene_id), int(r.im_id))
        if key in times and times[key] != float(r.time_s):
            raise InputError(f"results for scene {key[0]} image {key[1]} have different times "
                             f"({times[key]} vs {r.time_s}); expected one per-image time")
        times[key] = float(r.time_s)
        R = " ".join(repr(float(x)) for x in r.R.reshape(-1))
        t = " ".join(repr(float(x)) for x in r.t_m * 1000.0)
        lines.append(f"{key[0]},{key[1]},{int(r.obj_id)},{float(r.score)!r},{R},{t},{float(r.time_s)!r}")
    path.write_text("\n".join(lines) + "\n")
    return path


def read_results_csv(path: str | Path) -> list[ResultRow]:
    """Read a BOP results CSV (header optional, as in bop_toolkit's ``load_bop_results``)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: results CSV not found")
    rows = []
    with path.open(newline="") as fh:
        for n, rec in enumerate(csv.reader(fh), start=1):
            if not rec or (n == 1 and rec[0].strip() == "scene_id"):
                continue
            if len(rec) != 7:
                raise DatasetError(f"{path}:{n}: expected 7 fields ({','.join(RESULTS_HEADER)}), got {len(rec)}")
            try:
                R = np.array([float(x) for x in rec[4].split()])
                t = np.array([float(x) for x in rec[5].split()])
                if R.size != 9 or t.size != 3:
                    raise ValueError(f"R has {R.size} numbers (expected 9), t has {t.size} (expected 3)")
                rows.append(ResultRow(int(rec[0]), int(rec[1]), int(rec[2]), float(rec[3]), R.reshape(3, 3),
                                      t / 1000.0, float(rec[6])))
            except (ValueError, InputError) as e:
                raise DatasetError(f"{path}:{n}: malformed row: {e}") from e
    return rows
