"""Classical depth-only segmentation: remove the cell's static geometry, then cluster.

1. Background removal, one of
   - ``cell``: with a hand-eye calibration (``frame.T_base_cam`` or ``cell.T_base_cam``) and
     the cell's bin / table boxes, every pixel whose point lies within ``cell_tol_m`` of a bin
     box or the table box, or below the table top, is background;
   - ``plane``: without a calibrated cell, the dominant RANSAC plane (Open3D
     ``segment_plane``, seeded, one thread) and everything behind it is background;
   ``auto`` (default) picks ``cell`` when the geometry and calibration are there.
2. Clustering of the remaining pixels into instances, one of
   - ``components`` (default): connected components of the organised depth image, where
     4-neighbours join when their depth differs by less than ``depth_jump_m + depth_jump_rel * z``
     (parts lying apart, or on top of each other with a depth step, separate; O(pixels));
   - ``dbscan``: Open3D DBSCAN on the 3-D points (``dbscan_eps_m``).
   Thin strips (side walls seen at a grazing angle, which step by centimetres between
   neighbouring pixels) are merged into the nearer component beside them.
   Measured on generated piles of touching built-in parts (12 frames, default cell): 55/65
   instances with visib_fract >= 0.3 matched at IoU >= 0.5 with ``components`` (~0.1 s a
   frame), 49/65 with ``dbscan`` (~0.4 s); touching parts at the same height merge.
3. Size filter: clusters with fewer than ``min_pixels`` pixels, or whose 3-D extent is below
   ``min_extent_m`` or above ``max_extent_factor`` x the library's largest diameter, are
   dropped (a note each in ``last_notes``).

Instances carry ``obj_ids = []`` ("any library object"): the estimator tries every library
object and the verifier picks.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import ConfigError
from ..geometry.clouds import open3d_threads
from ..geometry.transforms import DEPTH_STEP_M, DEPTH_STEP_REL, backproject, invert, transform_points
from ..objects.model import ObjectLibrary
from ..types import Frame, Instance
from .base import Segmenter

log = logging.getLogger(__name__)

BACKGROUNDS = ("auto", "cell", "plane")
CLUSTERS = ("components", "dbscan")


def _rows32(T: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The x, y, z rows (each (N,) float32) of the points ``cols`` (3, N) (one contiguous row
    per axis) mapped by the 4x4 ``T``: row by row, ~3x faster than an (N, 3) x (3, 3) product
    at a few thousand points."""
    T = np.asarray(T, np.float64)
    return tuple((T[i, 0] * cols[0] + T[i, 1] * cols[1] + T[i, 2] * cols[2] + T[i, 3]).astype(np.float32)
                 for i in range(3))


def _box_frames(T_base_cam: np.ndarray, cell) -> list[tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]], bool]]:
    """The cell's boxes grouped by the frame they are axis-aligned in: [(T_frame_cam 4x4,
    [(size (3,) m, T_frame_box 4x4)], is the table)], the bin's boxes in the bin's frame and
    the table's in base, so that points are mapped once per frame, not once per box."""
    groups = []
    if cell.bin is not None:
        T_bin_base = invert(cell.bin.T_base_bin)
        groups.append((T_bin_base @ T_base_cam, [(sz, T_bin_base @ T) for sz, T in cell.bin.boxes()], False))
    if cell.table is not None:
        groups.append((np.asarray(T_base_cam, np.float64), [cell.table.box()], True))
    return groups


def _axis_aligned(T: np.ndarray) -> bool:
    return bool(np.abs(T[:3, :3] - np.eye(3)).max() < 1e-9)


def cell_clearance(pc: np.ndarray, T_base_cam: np.ndarray, cell) -> np.ndarray:
    """(N,) m: the distance of each camera-frame point ``pc`` (N, 3) m to the nearest of the
    cell's bin boxes and table box (0 inside one, and below the table top); float32 inside
    (sub-micrometre here)."""
    cols = np.ascontiguousarray(np.asarray(pc, np.float64).reshape(-1, 3).T)
    d2 = np.full(cols.shape[1], np.inf, np.float32)
    for T_frame_cam, boxes, _ in _box_frames(T_base_cam, cell):
        q = None
        for size, T_frame_box in boxes:
            half = np.asarray(size, np.float32) / 2
            if _axis_aligned(T_frame_box):  # one transform for all the frame's boxes
                if q is None:
                    q = _rows32(T_frame_cam, cols)
                c = T_frame_box[:3, 3].astype(np.float32)
                e = [np.maximum(np.abs(q[i] - c[i]) - half[i], 0.0) for i in range(3)]
            else:
                r = _rows32(invert(T_frame_box) @ T_frame_cam, cols)
                e = [np.maximum(np.abs(r[i]) - half[i], 0.0) for i in range(3)]
            d2 = np.minimum(d2, e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    d = np.sqrt(d2).astype(np.float64)
    if cell.table is not None:
        Tz = np.asarray(T_base_cam, np.float64)[2]
        z = (Tz[0] * cols[0] + Tz[1] * cols[1] + Tz[2] * cols[2] + Tz[3]).astype(np.float32)
        d[z < cell.table.height] = 0.0
    return d


class ClassicalSegmenter(Segmenter):
    """Args (metres unless noted):
        background: "auto" | "cell" | "plane" (see module doc).
        cell_tol_m: margin around bin/table boxes counted as background (sensor noise).
        plane_dist_m: RANSAC plane inlier distance; ransac_iters: its iterations.
        cluster: "components" | "dbscan".
        depth_jump_m, depth_jump_rel: neighbour depth step that separates components.
        dbscan_eps_m, dbscan_min_points: DBSCAN parameters.
        min_pixels: smallest instance (pixels); max_pixels: largest (None = no limit).
        min_extent_m: smallest 3-D bounding-box diagonal of an instance.
        max_extent_factor: largest diagonal, as a multiple of the library's largest diameter.
        concave_split_deg: also cut between neighbours on a concave crease sharper than this
            (where touching parts meet; None = off). Parts with concave features of their
            own (inner corners) may then come out in pieces.
        normal_step: pixel step of the depth normals used for the crease test.
        merge_strips: merge thin strips (components that a 1-pixel erosion all but removes)
            into the nearer-lying component beside them: side walls seen at a grazing angle
            step by centimetres between neighbouring pixels and would otherwise come out as
            separate 1-2 px wide instances.
        merge_ring_px: width of the ring around a strip that decides which component it joins.
        seed: RANSAC seed.
    """

    name = "classical"

    def __init__(self, background: str = "auto", cell_tol_m: float = 0.004, plane_dist_m: float = 0.005,
                 ransac_iters: int = 500, cluster: str = "components", depth_jump_m: float = DEPTH_STEP_M,
                 depth_jump_rel: float = DEPTH_STEP_REL, dbscan_eps_m: float = 0.012, dbscan_min_points: int = 10,
                 min_pixels: int = 100, max_pixels: int | None = None, min_extent_m: float = 0.005,
                 max_extent_factor: float = 2.5, concave_split_deg: float | None = None,
                 normal_step: int = 2, merge_strips: bool = True, merge_ring_px: int = 3,
                 seed: int = 0) -> None:
        if background not in BACKGROUNDS:
            raise ConfigError(f"background {background!r}; expected one of {BACKGROUNDS}")
        if cluster not in CLUSTERS:
            raise ConfigError(f"cluster {cluster!r}; expected one of {CLUSTERS}")
        for k, v in dict(cell_tol_m=cell_tol_m, plane_dist_m=plane_dist_m, depth_jump_m=depth_jump_m,
                         dbscan_eps_m=dbscan_eps_m, max_extent_factor=max_extent_factor).items():
            if not v > 0:
                raise ConfigError(f"{k} must be > 0, got {v}")
        self.background, self.cluster = background, cluster
        self.cell_tol_m, self.plane_dist_m, self.ransac_iters = float(cell_tol_m), float(plane_dist_m), int(ransac_iters)
        self.depth_jump_m, self.depth_jump_rel = float(depth_jump_m), float(depth_jump_rel)
        self.dbscan_eps_m, self.dbscan_min_points = float(dbscan_eps_m), int(dbscan_min_points)
        self.min_pixels, self.max_pixels = int(min_pixels), max_pixels
        self.min_extent_m, self.max_extent_factor = float(min_extent_m), float(max_extent_factor)
        self.concave_split_deg = None if concave_split_deg is None else float(concave_split_deg)
        self.normal_step = int(normal_step)
        self.merge_strips, self.merge_ring_px = bool(merge_strips), int(merge_ring_px)
        self.seed = int(seed)
        self.last_notes: list[str] = []
        self.last_background: str = ""

    # -- public ------------------------------------------------------------------------------
    def segment(self, frame: Frame, library: ObjectLibrary, cell=None,
                given: list[Instance] | None = None) -> list[Instance]:
        """Instances found in ``frame.depth`` (``given`` is ignored). Empty list (with a note)
        when nothing but background is seen or the frame has no valid depth."""
        self.last_notes = []
        if frame.depth is None:
            self.last_notes.append("classical segmenter: frame has no depth; no instances")
            return []
        depth = frame.depth
        valid = depth > 0
        if not valid.any():
            self.last_notes.append("classical segmenter: depth is all zero (missing); no instances")
            return []
        P = backproject(depth, frame.intrinsics, organised=True)
        fg = valid & ~self.background_mask(P, valid, frame, cell)
        normals = None
        if self.concave_split_deg is not None and self.cluster == "components":
            from ..geometry.normals import normals_from_depth

            normals = normals_from_depth(depth, frame.intrinsics, step=self.normal_step).astype(np.float64)
        labels = self._cluster(P, depth, fg, normals)
        if self.merge_strips:
            labels = self._merge_strips(labels, depth)
        return self._instances(labels, P, library)

    def background_mask(self, P: np.ndarray, valid: np.ndarray, frame: Frame, cell=None) -> np.ndarray:
        """(H, W) bool background pixels of organised points P (H, W, 3) camera frame."""
        T_base_cam = frame.T_base_cam if frame.T_base_cam is not None else getattr(cell, "T_base_cam", None)
        has_geom = cell is not None and (getattr(cell, "bin", None) is not None or getattr(cell, "table", None) is not None)
        mode = self.background
        if mode == "auto":
            mode = "cell" if (has_geom and T_base_cam is not None) else "plane"
        if mode == "cell" and not (has_geom and T_base_cam is not None):
            raise ConfigError("background='cell' needs a cell with bin/table geometry and a hand-eye "
                              "calibration (T_base_cam in the frame or the cell)")
        self.last_background = mode
        if mode == "cell":
            return self._cell_background(P, valid, T_base_cam, cell)
        return self._plane_background(P, valid)

    # -- background --------------------------------------------------------------------------
    def _cell_background(self, P, valid, T_base_cam, cell) -> np.ndarray:
        bg = np.zeros(valid.shape, dtype=bool)
        idx = np.flatnonzero(valid)
        bg.reshape(-1)[idx[self.cell_hits(P.reshape(-1, 3)[idx], T_base_cam, cell)]] = True
        return bg

    def cell_tests(self, T_base_cam: np.ndarray, cell) -> list[tuple]:
        """The cell's box tests for camera-frame points, prepared once per camera pose: per
        frame the boxes are axis-aligned in (the bin's, the base for the table), (T_frame_cam
        4x4, the table top + ``cell_tol_m`` in that frame or None, [(half sizes + tol (3,)
        float32, box centre (3,) float32 or None, T_box_frame 4x4 where the box is rotated, the
        axes thinnest first)])."""
        tol = self.cell_tol_m
        tests = []
        for T_frame_cam, boxes, is_table in _box_frames(T_base_cam, cell):
            prepared = []
            for size, T_frame_box in boxes:
                half = (np.asarray(size) / 2 + tol).astype(np.float32)
                # the box's thinnest axis first (a wall's), then the others on the points that pass
                order = tuple(int(i) for i in np.argsort(half, kind="stable"))
                if _axis_aligned(T_frame_box):
                    prepared.append((half, T_frame_box[:3, 3].astype(np.float32), None, order))
                else:
                    prepared.append((half, None, invert(T_frame_box), order))
            tests.append((T_frame_cam, cell.table.height + tol if is_table else None, prepared))
        return tests

    def cell_hits(self, pc: np.ndarray, T_base_cam: np.ndarray | None = None, cell=None,
                  tests: list[tuple] | None = None) -> np.ndarray:
        """(N,) bool: camera-frame points ``pc`` (N, 3) m within ``cell_tol_m`` of one of the
        cell's bin boxes or the table box, or below the table top; ``tests``: those of
        :meth:`cell_tests` (else prepared from ``T_base_cam`` and ``cell``)."""
        if tests is None:
            tests = self.cell_tests(T_base_cam, cell)
        hit = np.zeros(len(pc), dtype=bool)
        cols = np.ascontiguousarray(np.asarray(pc, np.float64).reshape(-1, 3).T)
        # Boxes are tested in the frame they are axis-aligned in (bin boxes in the bin frame,
        # the table in base): one point transform per frame, not one per box; float32 is
        # plenty for a millimetre tolerance and halves the memory traffic.
        n = cols.shape[1]
        for T_frame_cam, below, boxes in tests:
            axes = _rows32(T_frame_cam, cols)
            if below is not None:
                # Anything below the table top (floor, table legs) is not a part.
                hit |= axes[2] < below
            aligned = [bx for bx in boxes if bx[1] is not None]
            if len(aligned) > 1 and n * len(aligned) <= 30000:
                # few points (a growth ring's): all axis-aligned boxes in one broadcast test,
                # the same comparisons as the per-box cascade below with fewer numpy calls
                q = np.stack(axes)[None]  # (1, 3, n)
                t = np.stack([bx[1] for bx in aligned])[:, :, None]
                half = np.stack([bx[0] for bx in aligned])[:, :, None]
                hit |= (np.abs(q - t) <= half).all(1).any(0)
                boxes = [bx for bx in boxes if bx[1] is None]
            for half, t, T_box_frame, (a, b, c) in boxes:
                if t is not None:
                    cand = np.flatnonzero(np.abs(axes[a] - t[a]) <= half[a])
                    cand = cand[np.abs(axes[b][cand] - t[b]) <= half[b]]
                    inside = np.abs(axes[c][cand] - t[c]) <= half[c]
                else:
                    q = np.stack(axes, 1)
                    d = transform_points(T_box_frame, q).astype(np.float32)
                    cand = np.flatnonzero(np.abs(d[:, 2]) <= half[2])
                    inside = (np.abs(d[cand, 0]) <= half[0]) & (np.abs(d[cand, 1]) <= half[1])
                hit[cand[inside]] = True
        return hit

    def _plane_background(self, P, valid) -> np.ndarray:
        import open3d as o3d

        idx = np.flatnonzero(valid)
        pts = P.reshape(-1, 3)[idx]
        bg = np.zeros(valid.shape, dtype=bool)
        if len(pts) < 3:
            return bg
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        # RANSAC on a voxel-subsampled copy for speed; the plane is then applied to all points.
        sub = pcd.voxel_down_sample(max(self.plane_dist_m, 0.003))
        if len(sub.points) < 3:
            return bg
        with open3d_threads(1, seed=self.seed):
            plane, inl = sub.segment_plane(self.plane_dist_m, 3, self.ransac_iters)
        a = np.asarray(plane[:3], dtype=np.float64)
        dval = float(plane[3])
        nrm = np.linalg.norm(a)
        if len(inl) < 0.05 * len(sub.points) or nrm == 0:
            self.last_notes.append("classical segmenter: no dominant plane found; nothing removed as background")
            return bg
        sd = (pts @ a + dval) / nrm
        # Orient so that the camera (origin) is on the positive side: negative = behind the plane.
        if dval < 0:
            sd = -sd
        bg.reshape(-1)[idx[sd < self.plane_dist_m]] = True
        return bg

    # -- clustering ----------------------------------------------------------------------------
    def _cluster(self, P: np.ndarray, depth: np.ndarray, fg: np.ndarray,
                 normals: np.ndarray | None = None) -> np.ndarray:
        """(H, W) int labels, -1 = not an instance."""
        labels = np.full(fg.shape, -1, dtype=np.int64)
        idx = np.flatnonzero(fg)
        if idx.size == 0:
            return labels
        if self.cluster == "dbscan":
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P.reshape(-1, 3)[idx]))
            lab = np.asarray(pcd.cluster_dbscan(self.dbscan_eps_m, self.dbscan_min_points, print_progress=False))
            labels.reshape(-1)[idx] = lab
            return labels
        H, W = fg.shape
        z = depth.astype(np.float64)
        pos = -np.ones(H * W, dtype=np.int64)
        pos[idx] = np.arange(idx.size)
        rows, cols = [], []
        for di, dj in ((0, 1), (1, 0)):
            a = fg[: H - di, : W - dj] & fg[di:, dj:]
            za, zb = z[: H - di, : W - dj], z[di:, dj:]
            a &= np.abs(za - zb) < self.depth_jump_m + self.depth_jump_rel * np.minimum(za, zb)
            if normals is not None and self.concave_split_deg is not None:
                # Cut concave creases (where touching parts meet): normals turned towards each
                # other by more than concave_split_deg.
                na, nb = normals[: H - di, : W - dj], normals[di:, dj:]
                dp = P[di:, dj:] - P[: H - di, : W - dj]
                cosang = np.einsum("hwk,hwk->hw", na, nb)
                concave = np.einsum("hwk,hwk->hw", nb - na, dp) < 0
                a &= ~(concave & (cosang < np.cos(np.deg2rad(self.concave_split_deg))))
            ia = np.flatnonzero(a)
            r, c = np.divmod(ia, W - dj)
            pa = r * W + c
            pb = (r + di) * W + (c + dj)
            rows.append(pos[pa])
            cols.append(pos[pb])
        rows_a, cols_a = np.concatenate(rows), np.concatenate(cols)
        g = coo_matrix((np.ones(rows_a.size, dtype=np.int8), (rows_a, cols_a)), shape=(idx.size, idx.size))
        _, lab = connected_components(g, directed=False)
        labels.reshape(-1)[idx] = lab
        return labels

    def _merge_strips(self, labels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Merge each thin component (a 1-px erosion keeps < 30 % of it) into the component
        owning most of the labelled pixels in the ``merge_ring_px`` ring around it, when that
        owner lies nearer the camera there (a side wall drops away from the face above it)."""
        import cv2

        flat = labels.reshape(-1)
        ok = flat >= 0
        if not ok.any():
            return labels
        counts = np.bincount(flat[ok])
        if len(counts) < 2:
            return labels
        from scipy import ndimage

        labels = labels.copy()
        ring_k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * self.merge_ring_px + 1,) * 2)
        cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
        r = self.merge_ring_px + 1
        H, W = labels.shape
        boxes = ndimage.find_objects(labels + 1)  # boxes[k] = bounding slices of label k
        for lab in np.argsort(counts, kind="stable"):
            if counts[lab] < 5:
                continue  # specks: dropped later by min_pixels anyway
            sl = boxes[lab]
            v0, v1 = max(sl[0].start - r, 0), min(sl[0].stop + r, H)
            u0, u1 = max(sl[1].start - r, 0), min(sl[1].stop + r, W)
            lab_crop = labels[v0:v1, u0:u1]
            mb = lab_crop == lab
            mc = mb.astype(np.uint8)
            if cv2.erode(mc, cross).sum() >= 0.3 * mb.sum():
                continue  # not a strip
            ring = cv2.dilate(mc, ring_k).astype(bool) & ~mb
            owners = lab_crop[ring]
            owners = owners[(owners >= 0) & (owners != lab)]
            if owners.size == 0:
                continue
            vals, cnt = np.unique(owners, return_counts=True)
            best = int(vals[np.argmax(cnt)])
            if cnt.max() < 0.5 * owners.size:
                continue
            d_crop = depth[v0:v1, u0:u1]
            if np.median(d_crop[mb]) > np.median(d_crop[ring & (lab_crop == best)]):
                lab_crop[mb] = best  # a view: writes into labels
                counts[best] += counts[lab]
                counts[lab] = 0
                # the owner's box grows to cover the strip
                ob = boxes[best]
                boxes[best] = (slice(min(ob[0].start, sl[0].start), max(ob[0].stop, sl[0].stop)),
                                   slice(min(ob[1].start, sl[1].start), max(ob[1].stop, sl[1].stop)))
        return labels

    def _instances(self, labels: np.ndarray, P: np.ndarray, library: ObjectLibrary) -> list[Instance]:
        flat = labels.reshape(-1)
        ok = flat >= 0
        if not ok.any():
            self.last_notes.append("classical segmenter: no foreground left after background removal")
            return []
        counts = np.bincount(flat[ok])
        dmax = max((m.diameter for m in library), default=np.inf)
        max_ext = self.max_extent_factor * dmax
        out: list[Instance] = []
        # Largest clusters first: deterministic order, most promising first.
        for lab in np.argsort(-counts, kind="stable"):
            n = int(counts[lab])
            if n < self.min_pixels:
                break
            if self.max_pixels is not None and n > self.max_pixels:
                self.last_notes.append(f"cluster of {n} px > max_pixels {self.max_pixels}; dropped")
                continue
            mask = labels == lab
            pts = P[mask]
            ext = float(np.linalg.norm(np.percentile(pts, 98, axis=0) - np.percentile(pts, 2, axis=0)))
            if ext < self.min_extent_m:
                self.last_notes.append(f"cluster of {n} px: extent {ext * 1e3:.1f} mm < min_extent_m; dropped")
                continue
            if ext > max_ext:
                self.last_notes.append(f"cluster of {n} px: extent {ext * 1e3:.0f} mm > {self.max_extent_factor} x "
                                       f"largest diameter ({dmax * 1e3:.0f} mm); dropped (background left over?)")
                continue
            out.append(Instance(mask=mask, obj_ids=[], score=1.0, source="classical", instance_id=len(out)))
        for note in self.last_notes:
            log.info(note)
        return out
