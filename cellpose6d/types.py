"""Core data types flowing through the pipeline.

Data flows one way::

    Frame -> [Instance] -> [Hypothesis] -> [Hypothesis (refined)] -> [PoseResult]

Conventions: metres and radians; poses are 4x4 float64 ``T_a_b`` mapping points in
frame ``b`` to frame ``a`` (``p_a = T_a_b @ p_b``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import InputError, IntrinsicsError, UnitsError

# A depth camera looking into a bin sees between ~5 cm and ~10 m. Values outside that
# range after conversion to metres mean the caller used the wrong units/scale.
DEPTH_MIN_PLAUSIBLE_M = 0.05
DEPTH_MAX_PLAUSIBLE_M = 10.0
# A pinhole focal length below this fraction of the image size (px/px) means a field of view
# over 168 deg: not a pinhole camera, or focal given in other units (mm, normalised).
MIN_FOCAL_PER_PX = 0.05


def _as_pose(T: Any, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{name}: expected a 4x4 pose matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: pose contains NaN/inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"{name}: last row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(f"{name}: rotation block is not a proper rotation (R R^T != I or det < 0)")
    return T


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    ``fx, fy, cx, cy`` in pixels. A pixel (u, v) with depth z (m) back-projects to
    ``((u - cx) z / fx, (v - cy) z / fy, z)`` in the camera frame (x right, y down, z forward).

    ``dist``: lens distortion in OpenCV order (k1, k2, p1, p2, k3[, k4, k5, k6]), 5 or 8
    coefficients, or None (pinhole). The back-projection above holds for undistorted images:
    the Pipeline undistorts frames whose intrinsics carry distortion before any stage runs
    (:func:`cellpose6d.calibrate.undistort.undistort_frame`).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.dist is not None:
            d = tuple(float(x) for x in np.asarray(self.dist, dtype=np.float64).reshape(-1))
            if len(d) not in (5, 8) or not all(np.isfinite(d)):
                raise IntrinsicsError(f"dist must be 5 or 8 finite OpenCV coefficients (k1 k2 p1 p2 k3 [k4 k5 k6]), "
                                      f"got {list(d)}")
            object.__setattr__(self, "dist", d if any(d) else None)
        for k in ("fx", "fy", "cx", "cy"):
            v = getattr(self, k)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise IntrinsicsError(f"{k} must be a number (pixels), got {type(v).__name__} {v!r}")
        for k in ("width", "height"):
            v = getattr(self, k)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not float(v).is_integer():
                raise IntrinsicsError(f"{k} must be a whole number of pixels, got {type(v).__name__} {v!r}")
            object.__setattr__(self, k, int(v))
        vals = [self.fx, self.fy, self.cx, self.cy]
        if not all(np.isfinite(v) for v in vals):
            raise IntrinsicsError(f"intrinsics must be finite, got fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise IntrinsicsError(f"focal lengths must be > 0 px, got fx={self.fx}, fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise IntrinsicsError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx < MIN_FOCAL_PER_PX * self.width or self.fy < MIN_FOCAL_PER_PX * self.height:
            raise IntrinsicsError(
                f"focal lengths fx={self.fx}, fy={self.fy} px are implausibly short for a "
                f"{self.width}x{self.height} image (field of view > 168 deg); expected pixels, "
                f"at least {MIN_FOCAL_PER_PX} x the image size (e.g. fx ~ 600 for 640 px)")
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise IntrinsicsError(
                f"principal point ({self.cx}, {self.cy}) lies outside the {self.width}x{self.height} image"
            )

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix (float64, pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: Any, width: int, height: int, dist: Any = None) -> "CameraIntrinsics":
        """From a 3x3 matrix (or 9 row-major numbers, BOP ``cam_K``) and optional distortion."""
        K = np.asarray(K, dtype=np.float64).reshape(-1)
        if K.size != 9:
            raise IntrinsicsError(f"K must have 9 entries (3x3), got {K.size}")
        K = K.reshape(3, 3)
        if abs(K[0, 1]) > 1e-6 or abs(K[1, 0]) > 1e-9 or not np.allclose(K[2], [0, 0, 1]):
            raise IntrinsicsError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew), got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                   None if dist is None else tuple(np.asarray(dist, dtype=np.float64).reshape(-1)))

    def scaled(self, s: float) -> "CameraIntrinsics":
        """Intrinsics of the image resized by factor ``s`` (distortion acts on normalised
        coordinates, so ``dist`` is kept)."""
        return CameraIntrinsics(self.fx * s, self.fy * s, self.cx * s, self.cy * s,
                                int(round(self.width * s)), int(round(self.height * s)), self.dist)


@dataclass
class Frame:
    """One synchronous camera observation.

    Attributes:
        depth: (H, W) float32 metres, 0 = missing. Required unless the estimator is RGB-only
            (then pass ``None``).
        rgb: optional (H, W, 3) uint8.
        intrinsics: must match (H, W).
        T_base_cam: optional 4x4 hand-eye calibration (camera pose in the robot base frame).
        frame_id: free-form identifier carried into results.
    """

    depth: np.ndarray | None
    intrinsics: CameraIntrinsics
    rgb: np.ndarray | None = None
    T_base_cam: np.ndarray | None = None
    frame_id: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise IntrinsicsError(f"Frame intrinsics must be a CameraIntrinsics, got {type(self.intrinsics).__name__}; "
                                  "use CameraIntrinsics.from_K(K, width, height)")
        if self.depth is None and self.rgb is None:
            raise InputError("Frame needs depth, rgb or both; got neither")
        H, W = self.intrinsics.height, self.intrinsics.width
        if self.depth is not None:
            d = self.depth
            if not isinstance(d, np.ndarray):
                raise InputError(f"depth must be a numpy array, got {type(d).__name__}")
            if d.dtype != np.float32:
                raise InputError(
                    f"depth must be float32 metres, got dtype {d.dtype}; use Frame.from_raw(depth_u16, depth_scale_m=...)"
                    " for raw sensor values"
                )
            if d.ndim != 2:
                raise InputError(f"depth must be (H, W), got shape {d.shape}")
            if not np.all(np.isfinite(d)):
                n = int((~np.isfinite(d)).sum())
                raise InputError(f"depth contains {n} NaN/inf values; expected finite metres with 0 = missing")
            if (d < 0).any():
                raise InputError("depth has negative values; expected metres >= 0 with 0 = missing")
            valid = d[d > 0]
            if valid.size:
                med = float(np.median(valid))
                if med > DEPTH_MAX_PLAUSIBLE_M:
                    raise UnitsError(
                        f"median depth {med:.1f} 'm' is implausible (> {DEPTH_MAX_PLAUSIBLE_M} m): "
                        "depth looks like millimetres; expected metres"
                    )
                if med < DEPTH_MIN_PLAUSIBLE_M:
                    raise UnitsError(
                        f"median depth {med:.4f} m is implausible (< {DEPTH_MIN_PLAUSIBLE_M} m): expected metres"
                    )
            if d.shape != (H, W):
                raise IntrinsicsError(f"depth is {d.shape[1]}x{d.shape[0]} (WxH) but intrinsics are for {W}x{H}")
        if self.rgb is not None:
            c = self.rgb
            if not isinstance(c, np.ndarray) or c.dtype != np.uint8 or c.ndim != 3 or c.shape[2] != 3:
                raise InputError(
                    f"rgb must be (H, W, 3) uint8, got {getattr(c, 'shape', None)} {getattr(c, 'dtype', type(c).__name__)}"
                )
            if c.shape[:2] != (H, W):
                raise IntrinsicsError(f"rgb is {c.shape[1]}x{c.shape[0]} (WxH) but intrinsics are for {W}x{H}")
        if self.T_base_cam is not None:
            self.T_base_cam = _as_pose(self.T_base_cam, "T_base_cam")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.intrinsics.height, self.intrinsics.width)

    def resized(self, s: float) -> "Frame":
        """This frame resized by factor ``s`` (0 < s <= 1 to downsample a frame larger than the
        Pipeline accepts): depth by nearest neighbour (no mixed-surface depths), RGB by area
        averaging, intrinsics scaled (CameraIntrinsics.scaled). Poses in metres are unchanged."""
        import cv2

        if not np.isfinite(s) or not 0 < s <= 1:
            raise InputError(f"resize factor must be in (0, 1], got {s}")
        K = self.intrinsics.scaled(float(s))
        size = (K.width, K.height)
        depth = None if self.depth is None else cv2.resize(self.depth, size, interpolation=cv2.INTER_NEAREST)
        rgb = None if self.rgb is None else cv2.resize(self.rgb, size, interpolation=cv2.INTER_AREA)
        return Frame(depth=depth, intrinsics=K, rgb=rgb, T_base_cam=self.T_base_cam, frame_id=self.frame_id)

    @classmethod
    def from_raw(
        cls,
        depth_raw: np.ndarray | None,
        intrinsics: CameraIntrinsics,
        depth_scale_m: float = 0.001,
        rgb: np.ndarray | None = None,
        T_base_cam: np.ndarray | None = None,
        frame_id: str = "",
    ) -> "Frame":
        """From raw sensor depth (uint16 or float, ``value * depth_scale_m`` = metres).

        BOP: ``depth_scale_m = scene_camera['depth_scale'] / 1000`` (depth_scale is in mm per unit).
        """
        depth = None
        if depth_raw is not None:
            depth_raw = np.asarray(depth_raw)
            if depth_raw.dtype.kind not in "uif":
                raise InputError(f"raw depth must be integer or float, got dtype {depth_raw.dtype}")
            if not np.isfinite(depth_scale_m) or depth_scale_m <= 0:
                raise InputError(f"depth_scale_m must be > 0 (metres per unit), got {depth_scale_m}")
            depth = (depth_raw.astype(np.float64) * depth_scale_m).astype(np.float32)
        return cls(depth=depth, intrinsics=intrinsics, rgb=rgb, T_base_cam=T_base_cam, frame_id=frame_id)



def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) inclusive-exclusive pixel box of the True pixels of a (H, W) mask;
    zeros when empty. Row and column reductions: ~20x faster than ``np.nonzero`` on a
    640 x 480 mask.

    >>> m = np.zeros((4, 5), bool); m[1:3, 2] = True
    >>> mask_box(m)
    (2, 1, 3, 3)
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return (0, 0, 0, 0)
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)

@dataclass
class Instance:
    """One segmented object instance in a frame.

    Attributes:
        mask: (H, W) bool pixels of the instance.
        obj_ids: candidate object names; one name when the segmenter knows the class,
            several when the estimator/verifier must choose, empty = any library object.
        score: segmentation confidence in [0, 1].
        source: which segmenter made it ("gt", "classical", a user's detector, ...).
        obj_probs: the class probabilities of ``obj_ids`` (same order, ranked best first) when
            the segmenter estimates them; empty = not given.
    """

    mask: np.ndarray
    obj_ids: list[str] = field(default_factory=list)
    score: float = 1.0
    source: str = ""
    instance_id: int = 0
    obj_probs: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        m = np.asarray(self.mask)
        if m.ndim != 2:
            raise InputError(f"instance mask must be (H, W), got shape {m.shape} (one Instance per mask, "
                             "not a stack)")
        if m.dtype != bool:
            if m.dtype.kind not in "uif" or not np.isin(np.unique(m), (0, 1, 255)).all():
                vals = np.unique(m)[:6] if m.dtype.kind in "uifb" else m.dtype
                raise InputError(f"instance mask must be bool or 0/1 (0/255), got values {vals} (a label image? "
                                 "pass one Instance per label)")
        self.mask = m.astype(bool, copy=False)
        if isinstance(self.obj_ids, str) or not all(isinstance(o, str) for o in self.obj_ids):
            raise InputError(f"obj_ids must be a list of object names, got {self.obj_ids!r}")
        self.obj_ids = list(self.obj_ids)
        if not isinstance(self.score, (int, float, np.integer, np.floating)) or not 0.0 <= float(self.score) <= 1.0:
            raise InputError(f"instance score must be a number in [0, 1], got {self.score!r}")
        if self.obj_probs and len(self.obj_probs) != len(self.obj_ids):
            raise InputError(f"obj_probs has {len(self.obj_probs)} entries for {len(self.obj_ids)} obj_ids; "
                             "expected one probability per candidate (or none)")
        if self.obj_probs and not all(isinstance(q, (int, float, np.integer, np.floating)) and 0.0 <= float(q) <= 1.0
                                      for q in self.obj_probs):
            raise InputError(f"obj_probs must be probabilities in [0, 1], got {list(self.obj_probs)!r}")
        self.obj_probs = [float(q) for q in self.obj_probs]

    @property
    def bbox(self) -> tuple[int, int, int, int]:
        """(u0, v0, u1, v1) inclusive-exclusive pixel box of the mask; zeros when empty."""
        return mask_box(self.mask)


@dataclass
class RefineFit:
    """How well a refiner fit the observed points: fitness = inlier fraction of observed
    points, inlier_rmse in metres, iterations run, time in ms."""

    fitness: float = 0.0
    inlier_rmse: float = float("inf")
    iterations: int = 0
    time_ms: float = 0.0
    refiner: str = "none"


@dataclass
class CropFeatures:
    """What a learned crop estimator hands to the learned refiner trained on it, so that the
    refiner need not crop and run the network again.

    key: fingerprint of the estimator's weights (the refiner uses the features only when it
    was trained on the same weights); points (N, 3) float32 camera-frame metres minus
    ``centroid`` (3,) float64; emb: the network's per-point features, a (N, D) torch tensor.
    """

    key: str
    points: np.ndarray
    centroid: np.ndarray
    emb: Any


@dataclass
class Hypothesis:
    """A pose hypothesis of one object for one instance.

    ``T_cam_obj``: 4x4 float64 (object frame -> camera frame, metres). ``score`` in [0, 1]:
    the estimator's confidence (later replaced by verification). ``notes`` carries reasons
    (e.g. "too few points", "fallback to fpfh"). ``crop``: a learned crop estimator's
    features for its learned refiner (None from other estimators).
    """

    obj_id: str
    T_cam_obj: np.ndarray
    score: float
    instance_id: int
    estimator: str = ""
    fit: RefineFit | None = None
    notes: list[str] = field(default_factory=list)
    extras: dict[str, Any] = field(default_factory=dict)
    crop: CropFeatures | None = None

    def __post_init__(self) -> None:
        self.T_cam_obj = np.asarray(self.T_cam_obj, dtype=np.float64)
        if self.T_cam_obj.shape != (4, 4):
            raise InputError(f"T_cam_obj must be 4x4, got {self.T_cam_obj.shape}")


@dataclass
class VerifyScores:
    """Depth-consistency of a posed model against the observed depth.

    inlier_fraction: rendered model pixels whose observed depth is within tolerance.
    free_space_violation: fraction of rendered model pixels where the camera sees *behind*
    the model surface (the model would occlude what the camera saw: impossible).
    coverage: fraction of the instance's observed pixels explained by the rendered model.
    score: combined in [0, 1].
    edge: colour-edge agreement in [0, 1] (:mod:`cellpose6d.verify.edges`) where it was
    measured (a hypothesis close to its part's best on a frame with RGB), else None.
    averaged: scored against the instance's window-averaged depth (its per-pixel noise was
    above the verifier's floor: ``DepthVerifier.verification_depth``).
    """

    inlier_fraction: float = 0.0
    free_space_violation: float = 1.0
    coverage: float = 0.0
    score: float = 0.0
    edge: float | None = None
    averaged: bool = False


@dataclass
class Grasp:
    """A feasible grasp: gripper TCP pose (4x4, metres) in camera and base frame, jaw opening
    width (m), clearance (m, smallest distance to the scene; capped), approach angle (rad,
    between the approach axis and the preferred approach direction), rank score."""

    T_cam_tcp: np.ndarray
    T_base_tcp: np.ndarray | None
    width: float
    clearance: float
    approach_angle: float
    score: float
    grasp_index: int = -1


@dataclass
class PoseResult:
    """What ``estimate_and_refine`` returns per part found. ``timed_out``: the call's time
    budget ran out (``Pipeline.run(..., time_budget_ms=...)``): some parts or stages were
    skipped; ``notes`` say which. A timed-out part that missed verification or the collision
    check is never grasp-ready."""

    obj_id: str
    T_cam_obj: np.ndarray
    score: float
    T_base_obj: np.ndarray | None = None
    fit: RefineFit | None = None
    verification: VerifyScores | None = None
    collision_free: bool = True
    penetration_m: float = 0.0
    grasp_ready: bool = False
    grasps: list[Grasp] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    instance_id: int = 0
    estimator: str = ""
    notes: list[str] = field(default_factory=list)
    timed_out: bool = False
