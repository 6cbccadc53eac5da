"""The crop-network contract shared by the learned crop estimators (the pixel-wise fusion
network, C/G-AF, DMG6D, GFA-Net; see :mod:`cellpose6d.estimate.crops`).

``forward(img (B, C, S, S), points (B, N, 3), choose (B, N), obj_idx (B,))`` returns at
least per-point "R" (B, N, 3, 3), "trans" (B, N, 3) (centred frame, m), "conf" (B, N) and
features "emb" (B, N, D) for the learned refiner; ``select_poses(out, batch)`` gives each
crop's pose and ``training_loss(out, batch, objs, model_pts, conf_weight,
discrete_sym_loss)`` its loss. Networks whose pose is one of their per-point poses take both
from :class:`PerPointPoseNet`.

Split forward (the networks the onnx backend runs: the pixel-wise fusion network, C/G-AF,
DMG6D, GFA-Net):
``forward = finish(graph(*prepare(img, points, choose, obj_idx).values()))`` after the input
checks. ``prepare`` -> {name in ``graph_inputs``: tensor}: the contract's inputs plus index
searches that are no layers (FPS, k-NN); ``graph`` -> the tensors named by ``graph_outputs``:
the layers alone (what :mod:`cellpose6d.nn.onnx_backend` exports); ``finish(raw, points,
obj_idx)`` -> the contract's outputs (rotation matrices, least-squares fits, ``nonzero``).
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import torch

from ..errors import ConfigError, InputError
from ..geometry.rotations import quat_to_matrix_torch
from .losses import pose_confidence_loss


@runtime_checkable
class CropNetwork(Protocol):
    """What a crop estimator and the training loop call on a network."""

    num_objects: int
    crop_size: int
    in_channels: int
    emb_dim: int          # D of the per-point features "emb" (B, N, D)

    def __call__(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                 obj_idx: torch.Tensor) -> dict[str, torch.Tensor]: ...

    def select_poses(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(R (B, 3, 3), t (B, 3) centred frame, score (B,)) of each crop. ``batch``: the
        collated crop batch (img, points, choose, obj_idx, centroid, K_crop). May add
        ``out["pose_notes"]`` (B strings, "" = fine): why a pose failed."""
        ...

    def training_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], objs: Any,
                      model_pts: torch.Tensor, conf_weight: float, discrete_sym_loss: str = "min-add"
                      ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(loss, {"dis": per-sample or per-point ADD(-S) or proxy in m, for the log}). ``batch``
        adds R_gt (B, 3, 3), t_gt (B, 3) (centred frame) to the crop batch; ``objs``:
        ``train.loop.ObjectTensors``; model_pts (B, M, 3) m."""
        ...


def check_crop_inputs(img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor, obj_idx: torch.Tensor,
                      num_objects: int, crop_size: int, in_channels: int, who: str, min_points: int = 1,
                      min_points_why: str = "") -> None:
    """Shapes, dtypes and index ranges of the contract inputs; InputError (prefixed ``who``)
    says what was expected. ``min_points``: fewest points per crop the network handles."""
    S = int(crop_size)
    if img.ndim != 4 or img.shape[1] != in_channels or tuple(img.shape[2:]) != (S, S):
        raise InputError(f"{who}: img must be (B, {in_channels}, {S}, {S}) (crop_size {S}), got {tuple(img.shape)}")
    B = img.shape[0]
    if points.ndim != 3 or points.shape[0] != B or points.shape[2] != 3:
        raise InputError(f"{who}: points must be (B={B}, N, 3) metres, got {tuple(points.shape)}")
    N = points.shape[1]
    if N < min_points:
        raise InputError(f"{who}: need at least {min_points} points per crop{min_points_why}, got {N}")
    if tuple(choose.shape) != (B, N) or choose.dtype != torch.int64:
        raise InputError(f"{who}: choose must be (B={B}, N={N}) int64, got {tuple(choose.shape)} {choose.dtype}")
    if tuple(obj_idx.shape) != (B,) or obj_idx.dtype != torch.int64:
        raise InputError(f"{who}: obj_idx must be (B={B},) int64, got {tuple(obj_idx.shape)} {obj_idx.dtype}")
    if choose.numel() and (int(choose.min()) < 0 or int(choose.max()) >= S * S):
        raise InputError(f"{who}: choose indices must lie in [0, {S * S}) for a {S}x{S} crop, got "
                         f"[{int(choose.min())}, {int(choose.max())}]")
    if obj_idx.numel() and (int(obj_idx.min()) < 0 or int(obj_idx.max()) >= num_objects):
        raise InputError(f"{who}: obj_idx must lie in [0, {num_objects}), got {obj_idx.tolist()}")


def declared_settings(network_cls: type) -> dict[str, Any]:
    """A network's user-facing settings (the papers' ablation switches): ``{name: default}``
    for each name in its ``settings`` class attribute (``{name: what it switches}``), the
    default read from the constructor."""
    import inspect

    params = inspect.signature(network_cls.__init__).parameters
    return {k: params[k].default for k in getattr(network_cls, "settings", {})}


def parse_net_settings(network_cls: type, spec: str) -> dict[str, Any]:
    """``"key=value,key=value"`` -> constructor kwargs of ``network_cls``, each key one of its
    declared settings (:func:`declared_settings`), each value parsed as that setting's type
    (bool: true/false, yes/no, on/off, 1/0). ConfigError names the accepted keys or the
    expected value.

    >>> class Net:
    ...     settings = {"gff": "global feature fusion"}
    ...     def __init__(self, gff: bool = True): ...
    >>> parse_net_settings(Net, "gff=false")
    {'gff': False}
    """
    known = declared_settings(network_cls)
    who = network_cls.__name__
    accepted = ", ".join(f"{k} (default {v!r}: {network_cls.settings[k]})" for k, v in known.items()) or "none"
    out: dict[str, Any] = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        key, eq, raw = (x.strip() for x in item.partition("="))
        if not eq or not key:
            raise ConfigError(f"network setting {item!r}: expected KEY=VALUE; {who} accepts: {accepted}")
        if key not in known:
            raise ConfigError(f"network setting {key!r} is not one of {who}'s; it accepts: {accepted}")
        default = known[key]
        if isinstance(default, bool):
            words = {"true": True, "yes": True, "on": True, "1": True, "false": False, "no": False, "off": False,
                     "0": False}
            if raw.lower() not in words:
                raise ConfigError(f"network setting {key}={raw!r}: expected true or false")
            out[key] = words[raw.lower()]
        else:
            try:
                out[key] = type(default)(raw)
            except (TypeError, ValueError):
                raise ConfigError(f"network setting {key}={raw!r}: expected a {type(default).__name__}") from None
    return out


def gather_pixels(feat: torch.Tensor, choose: torch.Tensor) -> torch.Tensor:
    """Per-point image features: feat (B, C, S, S), choose (B, N) flat pixel indices -> (B, C, N).

    >>> f = torch.arange(8.0).reshape(1, 2, 2, 2)                       # 2 channels, 2x2 pixels
    >>> gather_pixels(f, torch.tensor([[3, 0]])).tolist()
    [[[3.0, 0.0], [7.0, 4.0]]]
    """
    B, C = feat.shape[:2]
    flat = feat.reshape(B, C, -1)
    return flat.gather(2, choose.unsqueeze(1).expand(B, C, choose.shape[1]))


def best_poses(out: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Most confident per-point pose: (R (B, 3, 3), t (B, 3) in the centred frame, conf (B,))."""
    conf, i = out["conf"].max(dim=1)
    ar = torch.arange(conf.shape[0], device=conf.device)
    R = out["R"][ar, i] if "R" in out else quat_to_matrix_torch(out["rot"][ar, i])
    return R, out["trans"][ar, i], conf


class PerPointPoseNet:
    """Mixin of the networks that predict a pose per point (the pixel-wise fusion network,
    C/G-AF): the crop's pose is the most confident point's, the loss eq. 6 of
    :func:`cellpose6d.nn.losses.pose_confidence_loss`."""

    def select_poses(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor] | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return best_poses(out)

    def training_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], objs: Any,
                      model_pts: torch.Tensor, conf_weight: float, discrete_sym_loss: str = "min-add"
                      ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Eq. 6; ``discrete_sym_loss`` "min-add": parts with only discrete symmetries use the
        ADD to the closest symmetric GT, "adds": ADD-S as the papers."""
        oi = batch["obj_idx"].cpu()
        dev = model_pts.device
        min_sym = objs.discrete_only[oi] if discrete_sym_loss == "min-add" else None
        # only as many transforms as the batch's discrete parts have (the padding is up to 72
        # for a part with a continuous axis and a flip; the cost grows with it)
        n_s = int(objs.n_sym[oi][min_sym].max()) if min_sym is not None and bool(min_sym.any()) else 1
        return pose_confidence_loss(
            out, model_pts, batch["R_gt"], batch["t_gt"], objs.symmetric[oi].to(dev), conf_weight,
            points=batch["points"], sym_T=objs.sym_T[oi, :n_s].to(dev),
            min_sym=None if min_sym is None else min_sym.to(dev))
