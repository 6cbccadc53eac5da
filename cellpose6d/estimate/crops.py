"""Generic crop-based learned pose estimator, the one home of the learned crop estimators (the
pixel-wise fusion network, C/G-AF, DMG6D, GFA-Net).

Per instance: a square crop around the mask's bounding box (jittered in training), N points
sampled from the mask pixels that have depth, and the crop image: RGB, or for the
depth-only variant the DMG6D normal-vector-angle image (eq. 1) computed from the depth.
All instances of a frame go through the network as one batch; the network picks each crop's
pose (``select_poses``: the most confident point's, keypoint voting + least squares, or PnP).
The network class is a class attribute, so a subclass is a few lines (``PixelFusionEstimator``,
``CGAFEstimator``, ``DMG6DEstimator``, ``GFANetEstimator``); the network contract
(``forward``, ``select_poses``, ``training_loss``) is :class:`cellpose6d.nn.crop_net.CropNetwork`.

Crop geometry: a square box (centre (cu, cv), side ``side``, source pixels) maps to the
S x S crop by ``x' = s u + b`` with ``s = S / side`` and ``b = -s (cu - side / 2) - 0.5``
(pixel centres at integer coordinates, as in ``backproject``). The same affine map gives
the crop's intrinsics, so a crop is itself a pinhole image: training patches use this to
store small resampled views of each instance.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from .. import registry
from ..errors import CheckpointError, ConfigError, StageError, UnknownObjectError
from ..geometry.normals import normal_angle_image
from ..geometry.kabsch import kabsch_torch
from ..geometry.transforms import mask_pixels, memo_mask_box
from ..nn.crop_net import CropNetwork
from ..nn.onnx_backend import OnnxCropNet, check_backend, lazy_runner
from ..nn.threads import torch_threads
from ..objects.model import ObjectLibrary
from ..types import CropFeatures, Frame, Hypothesis, Instance
from .base import Estimator

# The image branch sees RGB and the normal-angle image normalised the same way.
IMG_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMG_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
MODALITIES = ("rgbd", "depth")


@dataclass
class CropConfig:
    """crop_size: S px; num_points: N sampled mask points; min_points: fewer valid mask
    points than this and the instance gets a score-0 hypothesis; margin: the square box is
    the bbox's longer side times (1 + margin); depth_window_m: mask points whose depth is
    farther than this from the mask's median depth are dropped (background seen through a
    bleeding mask, flying pixels); 0 = keep all. Training sets it to the largest object
    diameter."""

    crop_size: int = 64
    num_points: int = 256
    min_points: int = 32
    margin: float = 0.1
    depth_window_m: float = 0.0

    def __post_init__(self) -> None:
        if self.crop_size < 16 or self.num_points < 8 or self.min_points < 1 or self.margin < 0:
            raise ConfigError(f"invalid crop config {asdict(self)}; expected crop_size >= 16, num_points >= 8, "
                              "min_points >= 1, margin >= 0")


@dataclass
class Crop:
    """One network input. img (C, S, S) float32 normalised; points (N, 3) float32 camera-frame
    metres minus ``centroid`` (3,) float64; choose (N,) int64 flat crop pixel of each point;
    n_valid: mask pixels with depth inside the box; K_crop (4,) fx, fy, cx, cy of the crop."""

    img: np.ndarray
    points: np.ndarray
    centroid: np.ndarray
    choose: np.ndarray
    n_valid: int
    K_crop: np.ndarray


# ------------------------------------------------------------------------------ geometry

def mask_box(mask: np.ndarray, margin: float) -> np.ndarray | None:
    """(cu, cv, side) square box around a (H, W) bool mask (pixel-edge extent), None if empty."""
    pu0, pv0, pu1, pv1 = memo_mask_box(mask)
    if pu1 == 0:
        return None
    u0, u1, v0, v1 = pu0 - 0.5, pu1 - 0.5, pv0 - 0.5, pv1 - 0.5
    side = max(u1 - u0, v1 - v0) * (1.0 + margin)
    return np.array([(u0 + u1) / 2, (v0 + v1) / 2, max(side, 4.0)])


def jitter_box(box: np.ndarray, rng: np.random.Generator, shift: float = 0.08, scale: float = 0.12) -> np.ndarray:
    """Random shift (fraction of the side) and scale of a box: training crop jitter."""
    cu, cv, side = box
    d = rng.uniform(-shift, shift, 2) * side
    return np.array([cu + d[0], cv + d[1], side * float(np.exp(rng.uniform(-scale, scale)))])


def box_affine(box: np.ndarray, S: int) -> tuple[float, float, float]:
    """(s, bu, bv) of the map source px -> crop px: ``x' = s u + bu``, ``y' = s v + bv``."""
    cu, cv, side = (float(x) for x in box)
    s = S / side
    return s, -s * (cu - side / 2) - 0.5, -s * (cv - side / 2) - 0.5


def warp(img: np.ndarray, box: np.ndarray, S: int, nearest: bool = False) -> np.ndarray:
    """Resample the box of ``img`` (H, W[, C]) to (S, S[, C]); outside the image = 0."""
    s, bu, bv = box_affine(box, S)
    M = np.array([[s, 0.0, bu], [0.0, s, bv]])
    return cv2.warpAffine(img, M, (S, S), flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def region_normals(z: np.ndarray, fx: float, fy: float, cx: float, cy: float, step: int = 1,
                   max_jump_rel: float = 0.02) -> np.ndarray:
    """Unit normals (h, w, 3) of a depth region whose pixel (0, 0) has intrinsics (fx, fy, cx, cy)
    (cx/cy may lie outside the region). Central differences over ``step`` px, facing the
    camera; 0 where depth is missing or a neighbour lies across a depth jump.

    Same convention as :func:`cellpose6d.geometry.normals.normals_from_depth`, which needs
    full-image intrinsics; crops and training patches have an off-image principal point.
    """
    z = z.astype(np.float64)
    h, w = z.shape
    r = int(step)
    n = np.zeros((h, w, 3), np.float32)
    if h <= 2 * r or w <= 2 * r:
        return n
    # Camera points per coordinate and the cross product written out per component: the same
    # float64 operations as a stacked (h, w, 3) array and np.cross, at half the time.
    X = (np.arange(w, dtype=np.float64) - cx)[None, :] * z / fx
    Y = (np.arange(h, dtype=np.float64) - cy)[:, None] * z / fy
    c = (slice(r, h - r), slice(r, w - r))
    L, R = (slice(r, h - r), slice(0, w - 2 * r)), (slice(r, h - r), slice(2 * r, w))
    U, D = (slice(0, h - 2 * r), slice(r, w - r)), (slice(2 * r, h), slice(r, w - r))
    zc, zl, zr, zu, zd = z[c], z[L], z[R], z[U], z[D]
    ok = (zc > 0) & (zl > 0) & (zr > 0) & (zu > 0) & (zd > 0)
    tol = max_jump_rel * zc
    ok &= (np.abs(zl - zc) <= tol) & (np.abs(zr - zc) <= tol) & (np.abs(zu - zc) <= tol) & (np.abs(zd - zc) <= tol)
    a0, a1, a2 = X[R] - X[L], Y[R] - Y[L], zr - zl  # tangent along u
    b0, b1, b2 = X[D] - X[U], Y[D] - Y[U], zd - zu  # tangent along v
    c0 = a1 * b2 - a2 * b1
    c1 = a2 * b0 - a0 * b2
    c2 = a0 * b1 - a1 * b0
    norm = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    ok &= norm > 1e-15
    inv = np.maximum(norm, 1e-15)
    n0 = np.where(ok, c0 / inv, 0.0)
    n1 = np.where(ok, c1 / inv, 0.0)
    n2 = np.where(ok, c2 / inv, 0.0)
    sign = np.where((n0 * X[c] + n1 * Y[c]) + n2 * zc > 0, -1.0, 1.0)  # face the camera
    n[c] = np.stack([n0 * sign, n1 * sign, n2 * sign], -1)
    return n


def normal_angle_crop(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float, box: np.ndarray,
                      S: int) -> np.ndarray:
    """The DMG6D normal-angle image (S, S, 3) uint8 of a box of a depth image: normals at the
    source resolution over ~one crop pixel (step = side / S), encoded by
    :func:`cellpose6d.geometry.normals.normal_angle_image`, then resampled to the crop."""
    H, W = depth.shape
    cu, cv, side = box
    step = max(1, int(round(side / S)))
    pad = step + 1
    u0 = max(0, int(np.floor(cu - side / 2)) - pad)
    v0 = max(0, int(np.floor(cv - side / 2)) - pad)
    u1 = min(W, int(np.ceil(cu + side / 2)) + pad + 1)
    v1 = min(H, int(np.ceil(cv + side / 2)) + pad + 1)
    if u1 <= u0 or v1 <= v0:
        return np.zeros((S, S, 3), np.uint8)
    n = region_normals(depth[v0:v1, u0:u1], fx, fy, cx - u0, cy - v0, step)
    ang = normal_angle_image(n)
    return warp(ang, np.array([cu - u0, cv - v0, side]), S, nearest=False)


def normalise_image(img_u8: np.ndarray) -> np.ndarray:
    """(S, S, 3) uint8 -> (3, S, S) float32, ImageNet mean/std."""
    x = (img_u8.astype(np.float32) / 255.0 - IMG_MEAN) / IMG_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def sample_indices(n: int, k: int, rng: np.random.Generator | None) -> np.ndarray:
    """k indices into n items: random without replacement (rng given, n >= k), evenly spaced
    (rng None: deterministic inference), wrapped when n < k (DenseFusion's padding)."""
    if n >= k:
        if rng is None:
            return np.floor(np.arange(k) * (n / k)).astype(np.int64)
        return np.sort(rng.choice(n, size=k, replace=False))
    base = np.arange(n) if rng is None else rng.permutation(n)
    return np.resize(base, k).astype(np.int64)


def build_crop(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float, mask: np.ndarray,
               box: np.ndarray, cfg: CropConfig, modality: str, rgb: np.ndarray | None = None,
               rng: np.random.Generator | None = None) -> Crop | str:
    """A :class:`Crop` of one instance, or a reason string when it cannot be made.

    depth (H, W) float metres (0 = missing) with intrinsics fx, fy, cx, cy (px); mask (H, W)
    bool; box (cu, cv, side) source px; rgb (H, W, 3) uint8 for ``modality="rgbd"``.
    ``rng`` given: random point sampling (training); None: deterministic.
    """
    S, N = cfg.crop_size, cfg.num_points
    s, bu, bv = box_affine(box, S)
    cu, cv, side = box
    us, vs = mask_pixels(depth, mask)  # the instance points' pixels (shared with the refiners within a call memo)
    # The test is monotone in u and v: when the mask's box lies inside the crop's (inference
    # boxes are the mask's box plus a margin) every pixel passes and the selection is skipped.
    mu0, mv0, mu1, mv1 = memo_mask_box(mask)
    if not (mu0 >= cu - side / 2 and mu1 - 1 < cu + side / 2 and mv0 >= cv - side / 2 and mv1 - 1 < cv + side / 2):
        inside = (us >= cu - side / 2) & (us < cu + side / 2) & (vs >= cv - side / 2) & (vs < cv + side / 2)
        us, vs = us[inside], vs[inside]
    if cfg.depth_window_m > 0 and us.size:
        z = depth[vs, us]
        keep = np.abs(z - np.median(z)) <= cfg.depth_window_m
        if not keep.all():
            us, vs = us[keep], vs[keep]
    n_valid = int(us.size)
    if n_valid < cfg.min_points:
        return (f"only {n_valid} mask pixels with valid depth (< {cfg.min_points} needed by the network)")
    sel = sample_indices(n_valid, N, rng)
    us, vs = us[sel], vs[sel]
    z = depth[vs, us].astype(np.float64)
    pts = np.stack([(us - cx) * z / fx, (vs - cy) * z / fy, z], axis=1)
    centroid = pts.mean(0)
    xu = np.clip(np.floor(s * us + bu + 0.5), 0, S - 1).astype(np.int64)
    xv = np.clip(np.floor(s * vs + bv + 0.5), 0, S - 1).astype(np.int64)
    choose = xv * S + xu
    if modality == "rgbd":
        if rgb is None:
            raise StageError("the rgbd variant needs an RGB image; the frame has none (use the -depth variant)")
        img_u8 = warp(rgb, box, S)
    elif modality == "depth":
        img_u8 = normal_angle_crop(depth, fx, fy, cx, cy, box, S)
    else:
        raise ConfigError(f"modality must be one of {MODALITIES}, got {modality!r}")
    return Crop(img=normalise_image(img_u8), points=(pts - centroid).astype(np.float32), centroid=centroid,
                choose=choose, n_valid=n_valid, K_crop=np.array([fx * s, fy * s, s * cx + bu, s * cy + bv]))


def collate(crops: list[Crop], obj_idx: list[int], device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Stack crops into the contract's batch tensors (+ ``centroid`` (B, 3) float64, CPU)."""
    return {
        "img": torch.from_numpy(np.stack([c.img for c in crops])).to(device),
        "points": torch.from_numpy(np.stack([c.points for c in crops])).to(device),
        "choose": torch.from_numpy(np.stack([c.choose for c in crops])).to(device),
        "obj_idx": torch.as_tensor(obj_idx, dtype=torch.long, device=device),
        "centroid": torch.from_numpy(np.stack([c.centroid for c in crops])),
        "K_crop": torch.from_numpy(np.stack([c.K_crop for c in crops])),
    }


def correspondence_poses(res: dict[str, torch.Tensor], coords: torch.Tensor, points: torch.Tensor,
                         rows: torch.Tensor) -> None:
    """Pose the ``rows`` (B,) bool of a network's output ``res`` by correspondences: the
    conf-weighted Kabsch fit of the predicted object-frame coordinates ``coords`` (B, N, 3) m
    to the observed centred ``points`` (B, N, 3) becomes every point's pose there ("R",
    "trans"); "coords" and "coord_rows" are added for the loss. For parts without symmetry,
    whose per-point regressed rotations converge very slowly (see pixelfusion's module doc)."""
    N = points.shape[1]
    res["coords"], res["coord_rows"] = coords, rows
    idx = rows.nonzero().flatten()
    if len(idx):
        Rk, tk = kabsch_torch(coords[idx], points[idx], res["conf"][idx])
        res["R"] = res["R"].index_put((idx,), Rk[:, None].expand(-1, N, 3, 3))
        res["trans"] = res["trans"].index_put((idx,), tk[:, None].expand(-1, N, 3))


def coord_object_mask(num_objects: int, coord_objects) -> torch.Tensor:
    """(num_objects,) bool, True for the objects posed by correspondences."""
    mask = torch.zeros(int(num_objects), dtype=torch.bool)
    mask[list(coord_objects)] = True
    return mask


def poses_to_numpy(R: torch.Tensor, t: torch.Tensor, centroid: torch.Tensor) -> np.ndarray:
    """(B, 4, 4) float64 T_cam_obj from the centred-frame R, t and the crop centroids."""
    B = R.shape[0]
    T = np.tile(np.eye(4), (B, 1, 1))
    T[:, :3, :3] = R.detach().cpu().double().numpy()
    T[:, :3, 3] = t.detach().cpu().double().numpy() + centroid.cpu().double().numpy()
    return T


# ------------------------------------------------------------------------------ estimator

def repo_weights_dir() -> Path:
    """objects/weights/ at the top of the repository (shipped weights + manifests)."""
    return Path(__file__).resolve().parents[2] / "objects" / "weights"


def resolve_device(device: str) -> torch.device:
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but torch.cuda.is_available() is False; use device='cpu'")
    try:
        return torch.device(device)
    except RuntimeError as e:
        raise ConfigError(f"invalid torch device {device!r}: {e}") from e


class CropPoseEstimator(Estimator):
    """Learned crop estimator. Subclasses set ``network_cls`` (a contract network) and
    ``arch_name``; ``.rgbd(**kw)`` / ``.depth(**kw)`` are the registry factories.

    Args:
        weights: checkpoint path; None = ``objects/weights/{arch}-{modality}.pt``.
        modality: "rgbd" (RGB crop) or "depth" (normal-angle image; RGB not needed).
        device: "cpu" or "cuda[:i]".
        num_threads: torch CPU threads (None = leave as set).
        objects: object names the caller needs; CheckpointError if the network lacks one.
        strict_objects: an instance naming an object the network does not know raises
            UnknownObjectError instead of getting a score-0 hypothesis with a reason.
        batch_size: crops per forward pass.
        net, meta: a ready network + its meta (training and tests) instead of ``weights``.
        backend: "torch" or "onnx" (the network's layers in onnxruntime, exported once and
            cached on disk: :mod:`cellpose6d.nn.onnx_backend`; CPU only).
    """

    network_cls: Any = None
    arch_name: str = "crop"
    uses_device = True
    trainable = True

    def __init__(self, weights: str | Path | None = None, modality: str = "rgbd", device: str = "cpu",
                 num_threads: int | None = 2, objects: list[str] | None = None, strict_objects: bool = False,
                 batch_size: int = 32, net: torch.nn.Module | None = None, meta: dict | None = None,
                 backend: str = "torch") -> None:
        if modality not in MODALITIES:
            raise ConfigError(f"modality must be one of {MODALITIES}, got {modality!r}")
        self.modality = modality
        self.name = f"{self.arch_name}-{modality}"
        self.needs_depth = True
        self.needs_rgb = modality == "rgbd"
        self.device = resolve_device(device)
        self.backend = check_backend(backend, self.name)
        if backend == "onnx" and self.device.type != "cpu":
            raise ConfigError(f"{self.name}: backend 'onnx' runs on the CPU; use device='cpu' or backend='torch'")
        self.num_threads = num_threads  # applied within estimate() (torch) or to the onnxruntime session
        self.strict_objects = bool(strict_objects)
        self.batch_size = max(1, int(batch_size))
        if net is None:
            path = Path(weights) if weights is not None else repo_weights_dir() / f"{self.name}.pt"
            net, meta, self.key = self.load_network(path)
            self.weights_path: Path | None = path
        else:
            if meta is None:
                raise ConfigError("a ready net needs its meta (objects, diameters, crop)")
            self.key = str(meta.get("key", "in-memory"))
            self.weights_path = None
        if not isinstance(net, CropNetwork):
            raise ConfigError(f"{self.name}: {type(net).__name__} is not a crop network (expected forward, "
                              "select_poses and training_loss, see cellpose6d.nn.crop_net.CropNetwork)")
        self.net, self.meta = net.to(self.device).eval(), meta
        if backend == "onnx" and not callable(getattr(net, "graph", None)):
            raise ConfigError(f"{self.name}: backend 'onnx' needs a network with a split forward (prepare, graph, "
                              f"finish: every shipped crop network has it); {type(net).__name__} has none; "
                              "use backend='torch'")
        self.crop_cfg = CropConfig(**meta["crop"])
        self.objects: list[str] = list(meta["objects"])
        self.obj_index = {n: i for i, n in enumerate(self.objects)}
        self.diameters = dict(zip(self.objects, meta.get("diameters", [None] * len(self.objects))))
        missing = [o for o in (objects or []) if o not in self.obj_index]
        if missing:
            raise CheckpointError(f"{self.name}: the network was trained for {self.objects}, not for {missing}")
        self._checked_libs: set[int] = set()

    # -- factories ---------------------------------------------------------------------------
    @classmethod
    def rgbd(cls, **kw: Any) -> "CropPoseEstimator":
        return cls(modality="rgbd", **kw)

    @classmethod
    def depth(cls, **kw: Any) -> "CropPoseEstimator":
        return cls(modality="depth", **kw)

    # -- checkpoints -------------------------------------------------------------------------
    def load_network(self, path: Path) -> tuple[torch.nn.Module, dict, str]:
        """Network + meta + fingerprint from a checkpoint; CheckpointError when the file is
        missing or is for another architecture / modality / network class."""
        from ..weights import FORMAT_ESTIMATOR, fingerprint, load_checkpoint, load_state_strict

        blob = load_checkpoint(path, fmt=FORMAT_ESTIMATOR, architecture=self.arch_name, modality=self.modality)
        meta = blob["meta"]
        cls_name = getattr(self.network_cls, "__name__", "")
        if meta.get("network_class") != cls_name:
            raise CheckpointError(f"{path}: checkpoint holds a {meta.get('network_class')!r} network, "
                                  f"{self.name} needs {cls_name!r}")
        try:
            net = self.network_cls(**meta["net_kwargs"])
        except (TypeError, KeyError) as e:
            raise CheckpointError(f"{path}: cannot build {cls_name} from the checkpoint's net_kwargs: {e}") from e
        load_state_strict(net, blob["state_dict"], str(path))
        return net, meta, fingerprint(path)

    def check_library(self, library: ObjectLibrary) -> None:
        """CheckpointError when the network knows none of the library's objects, or when an
        object of the same name has another size (a checkpoint for other objects)."""
        if id(library) in self._checked_libs:
            return
        known = [m for m in library if m.name in self.obj_index]
        if not known:
            raise CheckpointError(f"{self.name}: checkpoint is for objects {self.objects}; none of them is in the "
                                  f"library {library.names}")
        for m in known:
            d = self.diameters.get(m.name)
            if d is not None and abs(m.diameter - d) > 0.03 * d:
                raise CheckpointError(f"{self.name}: checkpoint object {m.name!r} has diameter {d:.4f} m but the "
                                      f"library's has {m.diameter:.4f} m; the weights are for another object")
        self._checked_libs.add(id(library))

    # -- inference ---------------------------------------------------------------------------
    def crop_instance(self, frame: Frame, inst: Instance) -> Crop | str:
        """The deterministic inference crop of an instance (or a reason string)."""
        box = mask_box(inst.mask, self.crop_cfg.margin)
        if box is None:
            return "empty mask"
        K = frame.intrinsics
        return build_crop(frame.depth, K.fx, K.fy, K.cx, K.cy, inst.mask, box, self.crop_cfg, self.modality,
                          rgb=frame.rgb, rng=None)

    def backend_net(self) -> Any:
        """What runs the network: ``self.net`` (torch) or its onnxruntime runner (exported on
        first use, again when ``self.net`` is replaced)."""
        if self.backend == "torch":
            return self.net
        return lazy_runner(self, "_onnx", self.net,
                           lambda: OnnxCropNet(self.net, self.name, self.meta.get("net_kwargs"), self.num_threads))

    def run_network(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Network outputs for a collated batch (inference mode, chunks of ``batch_size``)."""
        outs: list[dict[str, torch.Tensor]] = []
        B = batch["img"].shape[0]
        net = self.backend_net()
        with torch.inference_mode():
            for i in range(0, B, self.batch_size):
                sl = slice(i, i + self.batch_size)
                outs.append(net(batch["img"][sl], batch["points"][sl], batch["choose"][sl],
                                     batch["obj_idx"][sl]))
        if len(outs) == 1:
            # one chunk (a frame's crops fit one batch): its tensors as they are, not copied by
            # a one-tensor cat (the per-point features alone are ~3 MB per 6-crop frame)
            return outs[0]
        return {k: torch.cat([o[k] for o in outs]) for k in outs[0]}

    def _failed(self, inst: Instance, obj: str, reason: str, frame: Frame) -> Hypothesis:
        T = np.eye(4)
        if frame.depth is not None:
            from ..geometry.transforms import backproject

            pts = backproject(frame.depth, frame.intrinsics, inst.mask)
            if len(pts):
                T[:3, 3] = pts.mean(0)
        return Hypothesis(obj_id=obj, T_cam_obj=T, score=0.0, instance_id=inst.instance_id, estimator=self.name,
                          notes=[f"{self.name}: {reason}; no pose"])

    def estimate(self, frame: Frame, instances: list[Instance], library: ObjectLibrary) -> list[Hypothesis]:
        """One hypothesis per (instance, candidate object), in input order. Score = the
        winning point's confidence; 0 with a note when the instance cannot be handled. A torch
        network runs on ``num_threads`` torch threads, restored after."""
        with torch_threads(self.num_threads if self.backend == "torch" else None):
            return self._estimate(frame, instances, library)

    def _estimate(self, frame: Frame, instances: list[Instance], library: ObjectLibrary) -> list[Hypothesis]:
        if self.needs_depth and frame.depth is None:
            raise StageError(f"{self.name} needs depth but the frame has none")
        if self.needs_rgb and frame.rgb is None:
            other = f"{self.arch_name}-depth"
            raise StageError(f"{self.name} needs RGB but the frame has none" +
                             (f"; use {other}" if other in registry.ESTIMATORS else ""))
        self.check_library(library)
        t0 = time.perf_counter()
        slots: list[Hypothesis | None] = []
        jobs: list[tuple[int, Instance, str, Crop]] = []
        known = [m.name for m in library if m.name in self.obj_index]
        cand_lists = [list(inst.obj_ids) or known for inst in instances]
        # The crops of the instances the network will see (each crop is a pure function of its
        # instance: the same crops as one by one). An RGB crop is ~1 ms of small numpy / OpenCV
        # calls that mostly hold the GIL: on two threads a 6-part frame's crops took longer
        # than in this thread (docs/runtime.md), so they are built here. Depth crops (normals
        # over the box, ~5 ms each) stay on the estimator's threads.
        from ..geometry.clouds import map_pinned

        need = [i for i, cands in enumerate(cand_lists) if any(o in self.obj_index for o in cands)]
        workers = int(self.num_threads or 1) if self.modality == "depth" else 1
        built = dict(zip(need, map_pinned(lambda i: self.crop_instance(frame, instances[i]), need, workers)))
        for i, inst in enumerate(instances):
            cands = cand_lists[i]
            crop: Crop | str | None = built.get(i)
            for obj in cands:
                library[obj]  # unknown to the library -> UnknownObjectError
                if obj not in self.obj_index:
                    if self.strict_objects:
                        raise UnknownObjectError(f"{self.name}: object {obj!r} is not one the network was trained "
                                                 f"for ({self.objects})")
                    slots.append(self._failed(inst, obj, f"object {obj!r} is not in the network's object list "
                                                          f"{self.objects}", frame))
                    continue
                if crop is None:
                    crop = self.crop_instance(frame, inst)
                if isinstance(crop, str):
                    slots.append(self._failed(inst, obj, crop, frame))
                    continue
                jobs.append((len(slots), inst, obj, crop))
                slots.append(None)
        if jobs:
            batch = collate([j[3] for j in jobs], [self.obj_index[j[2]] for j in jobs], self.device)
            out = self.run_network(batch)
            R, t, conf = self.net.select_poses(out, batch)
            Ts = poses_to_numpy(R, t, batch["centroid"])
            emb = out["emb"].detach().cpu()
            why = out.get("pose_notes") or [""] * len(jobs)  # select_poses' reasons for failed poses (PnP)
            for b, (k, inst, obj, crop) in enumerate(jobs):
                slots[k] = Hypothesis(
                    obj_id=obj, T_cam_obj=Ts[b], score=float(conf[b]), instance_id=inst.instance_id,
                    estimator=self.name, notes=[f"{self.name}: {why[b]}; no pose"] if why[b] else [],
                    extras={"conf": float(conf[b]), "n_valid_points": crop.n_valid},
                    # an RGB-only crop has no observed points for the learned refiner
                    crop=CropFeatures(key=self.key, points=crop.points, centroid=crop.centroid, emb=emb[b])
                    if self.needs_depth else None)
        dt = (time.perf_counter() - t0) * 1e3
        for h in slots:
            h.extras["estimate_ms"] = dt / max(1, len(slots))
        return [h for h in slots if h is not None]


class FusedCropEstimator(CropPoseEstimator):
    """A crop estimator whose network has ``fused_for_inference()`` (BatchNorms folded; the same
    outputs to float rounding, faster on the CPU).

    Extra argument ``fuse``: run the fused copy. None (default) fuses when the network comes
    from a weights file and leaves a caller-supplied ``net`` (training, validation during
    training) as it is, so later training steps stay visible.
    """

    def __init__(self, *args, fuse: bool | None = None, **kw) -> None:
        from_weights = kw.get("net") is None
        super().__init__(*args, **kw)
        if fuse or (fuse is None and from_weights):
            self.net = self.net.fused_for_inference().to(self.device)
        self.backend_net()  # an onnx backend exports (or loads) its graph now, not on the first frame


def estimator_class(name: str) -> tuple[type[CropPoseEstimator], str]:
    """(estimator class, modality) of a registered learned crop estimator name (a ``.rgbd`` /
    ``.depth`` factory of a trainable :class:`CropPoseEstimator`); ConfigError lists them."""
    factory = registry.resolve("estimator", name)
    cls = registry.stage_class(factory)
    modality = getattr(factory, "__name__", "")
    if not (cls is not None and issubclass(cls, CropPoseEstimator) and cls.trainable and modality in MODALITIES
            and cls.network_cls is not None):
        trainable = [n for n in registry.ESTIMATORS
                     if getattr(registry.stage_class(registry.resolve("estimator", n)), "trainable", False)]
        raise ConfigError(f"estimator {name!r} is not a trainable learned crop estimator; expected one of "
                          f"{', '.join(trainable)}")
    return cls, modality
