"""The onnxruntime CPU backend of the learned stages: ONNX export of a network's layers, an
on-disk cache of the exported graphs, and runners that stand in for the torch networks.

A network that can run here splits its forward pass in three (see :mod:`cellpose6d.nn.crop_net`):
``prepare`` (index searches that are no layers: farthest point sampling, k-NN graphs, the
nearest model point, DMG6D's point and pixel-to-point neighbours), ``graph`` (the layers:
what the ONNX graph holds; no data-dependent checks, no ``cdist``, SVD or ``nonzero``) and
``finish`` (quaternions to matrices, the least-squares (Kabsch) pose fits, the selection of
correspondence-posed rows), run in torch around the onnxruntime session. Its torch
``forward`` is ``finish(graph(prepare(...)))``. DMG6D's keypoint voting (a fixed number of
mean-shift steps) is in its graph, the least-squares fit of the voted keypoints in
``finish``; GFA-Net's graph is its whole network (the weighted PnP is ``select_poses``).

Adaptive average pooling with bins that do not divide the map (PSPNet's 3 x 3 and 6 x 6
bins on an 8 x 8 map) has no ONNX operator; the exported copy pools the same bins by slicing
(:class:`FixedBinAvgPool2d`) at the fixed crop / input size. The torch networks are left as
they are: the torch backend's outputs do not change.

Exported graphs are written to :func:`onnx_dir` (``$CELLPOSE6D_ONNX_DIR``, else
``$CELLPOSE6D_CACHE/onnx``, else ``~/.cache/cellpose6d/onnx``) under a name keyed by a hash
of the weights, the network's code and settings, the input shapes, torch's version and the
export format: exported once (when the stage is built), reused by every later process,
never downloaded. ``cellpose6d export-onnx`` writes them ahead of time.

onnxruntime is an optional dependency (``pip install cellpose6d[onnx]``); choosing
``backend="onnx"`` without it raises :class:`~cellpose6d.errors.ConfigError` saying how to
install it. Sessions run on the CPU with a fixed thread count, deterministic compute and
no spinning worker threads (they would take CPU from the geometry stages between calls).
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import threading
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import fx, nn

from ..errors import CheckpointError, ConfigError, InputError
from ..weights import state_fingerprint
from .crop_net import check_crop_inputs

BACKENDS = ("torch", "onnx")
OPSET = 17                      # GridSample (C/G-AF's per-point colour features) needs >= 16
EXPORT_FORMAT = "cellpose6d-onnx/1"
INSTALL_HINT = "install it with `pip install cellpose6d[onnx]` (onnxruntime and onnx), or use backend='torch'"


def check_backend(backend: str, who: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`; ConfigError otherwise, and for "onnx"
    when onnxruntime is not installed."""
    if backend not in BACKENDS:
        raise ConfigError(f"{who}: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "onnx":
        onnxruntime()
    return backend


def onnxruntime() -> Any:
    """The onnxruntime module; ConfigError naming the install command when it is missing."""
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ConfigError(f"backend 'onnx' needs the onnxruntime package, which is not installed ({e}); "
                          f"{INSTALL_HINT}") from None
    return ort


def onnx_dir() -> Path:
    """Folder of the exported graphs (see the module doc)."""
    if os.environ.get("CELLPOSE6D_ONNX_DIR"):
        return Path(os.environ["CELLPOSE6D_ONNX_DIR"])
    cache = Path(os.environ.get("CELLPOSE6D_CACHE", Path.home() / ".cache" / "cellpose6d"))
    return cache / "onnx"


# ------------------------------------------------------------------------------ export

class FixedBinAvgPool2d(nn.Module):
    """``nn.AdaptiveAvgPool2d(bins)`` for the input size seen when traced, by slicing: the
    bins are torch's (row i spans ``floor(i H / b) .. ceil((i + 1) H / b)``), each bin the mean
    of its rows' means (equal-width rows). (B, C, H, W) -> (B, C, bh, bw)."""

    def __init__(self, output_size: int | tuple[int | None, int | None]) -> None:
        super().__init__()
        self.output_size = output_size if isinstance(output_size, tuple) else (output_size, output_size)

    @staticmethod
    def _pool(x: torch.Tensor, bins: int | None, dim: int) -> torch.Tensor:
        n = int(x.shape[dim])
        b = n if bins is None else int(bins)
        parts = [x.narrow(dim, (i * n) // b, -(-((i + 1) * n) // b) - (i * n) // b).mean(dim, keepdim=True)
                 for i in range(b)]
        return torch.cat(parts, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._pool(self._pool(x, self.output_size[0], -2), self.output_size[1], -1)


def export_copy(module: nn.Module) -> nn.Module:
    """An eval-mode copy of ``module`` with every adaptive average pooling replaced by
    :class:`FixedBinAvgPool2d` (same bins)."""
    m = copy.deepcopy(module).eval()
    for name, sub in list(m.named_modules()):
        if isinstance(sub, nn.AdaptiveAvgPool2d):
            parent, _, leaf = name.rpartition(".")
            setattr(m.get_submodule(parent) if parent else m, leaf, FixedBinAvgPool2d(sub.output_size))
    return m


def code_fingerprint(module: nn.Module) -> str:
    """sha256 (16 hex) of the code a module runs: the source files of its submodules' classes
    in this package and the generated code of torch.fx modules (BatchNorm-folded blocks), so
    that a changed layer never reuses a graph exported from the old code."""
    import sys

    h = hashlib.sha256()
    files = sorted({sys.modules[type(m).__module__].__file__ for m in module.modules()
                    if type(m).__module__.startswith(__name__.split(".")[0] + ".")})
    for f in files:
        h.update(Path(f).read_bytes())
    for m in module.modules():
        if isinstance(m, fx.GraphModule):
            h.update(m.code.encode())
    return h.hexdigest()[:16]


class _Method(nn.Module):
    """One method of a network as a module's forward (the unit torch.onnx.export traces)."""

    def __init__(self, net: nn.Module, method: str) -> None:
        super().__init__()
        self.net, self.method = net, method

    def forward(self, *args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = getattr(self.net, self.method)(*args)
        return tuple(out) if isinstance(out, (tuple, list)) else (out,)


_LOCK = threading.Lock()   # one export at a time per process (tracing is not re-entrant)


class OnnxGraph:
    """One exported method of a network, run by an onnxruntime CPU session.

    Args:
        net: the torch network (not modified; a copy is exported).
        method: the method whose tensors in -> tensors out form the graph ("graph", "embed", ...).
        example: {input name: example tensor}, in the method's argument order.
        outputs: output names, in the method's return order.
        batch_dim: inputs/outputs whose first axis is the batch (any size at run time); the
            other axes keep the example's sizes.
        name: file name stem (e.g. "pixelfusion-rgbd"); signature: settings baked into the
            graph that the weights do not show (network kwargs), JSON-able.
        threads: onnxruntime intra-op threads.
    """

    def __init__(self, net: nn.Module, method: str, example: dict[str, torch.Tensor], outputs: tuple[str, ...],
                 name: str, signature: Any, threads: int, batch_dim: bool = True) -> None:
        ort = onnxruntime()
        self.inputs, self.outputs = tuple(example), tuple(outputs)
        self.specs = {k: (tuple(v.shape[1:]) if batch_dim else tuple(v.shape), str(v.dtype))
                      for k, v in example.items()}
        self.batch_dim = batch_dim
        target = export_copy(net)
        key = hashlib.sha256(json.dumps({
            "format": EXPORT_FORMAT, "opset": OPSET, "torch": torch.__version__.split("+")[0],
            "class": f"{type(net).__module__}.{type(net).__qualname__}", "method": method,
            "signature": signature, "weights": state_fingerprint(target.state_dict()), "code": code_fingerprint(target),
            "inputs": self.specs, "outputs": self.outputs, "batch_dim": batch_dim,
        }, sort_keys=True, default=str).encode()).hexdigest()[:16]
        self.path = onnx_dir() / f"{name}-{method}-{key}.onnx"
        if not self.path.is_file():
            self._export(target, method, example)
        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.use_deterministic_compute = True
        so.log_severity_level = 3
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types
            raise CheckpointError(f"{self.path}: onnxruntime cannot load the exported graph ({type(e).__name__}: "
                                  f"{e}); delete the file to export it again") from e
        # an input the layers never read is not in the exported graph (e.g. DMG6D's angle image
        # in its ablation without that stream): it is not fed
        self.inputs = tuple(i.name for i in self.session.get_inputs())

    def _export(self, target: nn.Module, method: str, example: dict[str, torch.Tensor]) -> None:
        try:
            import onnx  # noqa: F401 - torch's exporter writes the graph with it
        except ImportError as e:
            raise ConfigError(f"exporting {self.path.name} needs the onnx package, which is not installed ({e}); "
                              f"{INSTALL_HINT}") from None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        axes = {n: {0: "batch"} for n in (*self.inputs, *self.outputs)} if self.batch_dim else None
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        with _LOCK, warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")   # tracer warnings: the shapes are fixed on purpose
            torch.onnx.export(_Method(target, method), tuple(example.values()), str(tmp), dynamo=False,
                              input_names=list(self.inputs), output_names=list(self.outputs),
                              dynamic_axes=axes, opset_version=OPSET, do_constant_folding=True)
        tmp.replace(self.path)   # atomic: another process sees the whole file or none

    def run(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """{output name: tensor} for {input name: tensor} (CPU; shapes as exported)."""
        feed = {}
        for k in self.inputs:
            v = inputs[k]
            shape = tuple(v.shape[1:]) if self.batch_dim else tuple(v.shape)
            if (shape, str(v.dtype)) != self.specs[k]:
                raise InputError(f"{self.path.name}: input {k!r} must be {self.specs[k]} (after the batch axis), "
                                 f"got {shape} {v.dtype}")
            feed[k] = v.detach().cpu().contiguous().numpy()
        res = self.session.run(list(self.outputs), feed)
        return {k: torch.from_numpy(np.asarray(r)) for k, r in zip(self.outputs, res)}


# ------------------------------------------------------------------------------ runners

def _threads(threads: int | None) -> int:
    return int(threads) if threads else torch.get_num_threads()


class OnnxCropNet:
    """A split crop network (``prepare`` / ``graph`` / ``finish``; the pixel-wise fusion
    network, C/G-AF, DMG6D, GFA-Net) called like the torch network: ``(img, points, choose, obj_idx) ->`` the
    contract's outputs (:mod:`cellpose6d.nn.crop_net`), the layers in onnxruntime."""

    def __init__(self, net: nn.Module, name: str, signature: Any, threads: int | None = None) -> None:
        for m in ("prepare", "graph", "finish"):
            if not callable(getattr(net, m, None)):
                raise ConfigError(f"{name}: backend 'onnx' needs a network with a split forward (prepare, graph, "
                                  f"finish; every shipped crop network has it); {type(net).__name__} has no "
                                  f"{m!r}; use backend='torch'")
        self.net = net
        S, N, C = net.crop_size, net.num_points, net.in_channels
        g = torch.Generator().manual_seed(0)
        ex = (torch.randn(2, C, S, S, generator=g), torch.randn(2, N, 3, generator=g) * 0.03,
              torch.randint(0, S * S, (2, N), generator=g), torch.zeros(2, dtype=torch.long))
        with torch.no_grad():
            example = net.prepare(*ex)
        self.graph = OnnxGraph(net, "graph", example, net.graph_outputs, name, signature, _threads(threads))

    def __call__(self, img: torch.Tensor, points: torch.Tensor, choose: torch.Tensor,
                 obj_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        net = self.net
        check_crop_inputs(img, points, choose, obj_idx, net.num_objects, net.crop_size, net.in_channels,
                          type(net).__name__, int(getattr(net, "min_points", getattr(net, "k", 1))))
        raw = self.graph.run(net.prepare(img, points, choose, obj_idx))
        return net.finish(raw, points, obj_idx)


class OnnxRefineNet:
    """The learned refiner's network (``embed``, ``prepare`` / ``graph`` / ``finish``) with its
    layers in onnxruntime; ``refine_iterations`` calls it like the torch network."""

    def __init__(self, net: nn.Module, num_points: int, name: str, signature: Any, threads: int | None = None) -> None:
        self.net = net
        g = torch.Generator().manual_seed(0)
        emb = torch.randn(2, num_points, net.emb_dim, generator=g)
        pts = torch.randn(2, num_points, 3, generator=g) * 0.03
        oi = torch.zeros(2, dtype=torch.long)
        with torch.no_grad():
            feat = net.embed(emb)
            step = net.prepare(pts, feat, oi)
        n = _threads(threads)
        self.embed_graph = OnnxGraph(net, "embed", {"emb": emb}, ("emb_feat",), name, signature, n)
        self.step_graph = OnnxGraph(net, "graph", step, net.graph_outputs, name, signature, n)

    def embed(self, emb: torch.Tensor) -> torch.Tensor:
        return self.embed_graph.run({"emb": emb})["emb_feat"]

    def __call__(self, points_obj: torch.Tensor, emb_feat: torch.Tensor, obj_idx: torch.Tensor
                 ) -> dict[str, torch.Tensor]:
        raw = self.step_graph.run(self.net.prepare(points_obj, emb_feat, obj_idx))
        return self.net.finish(raw, points_obj)


class OnnxImageNet:
    """A whole-image network (the centre-voting segmenter's) at one fixed input shape
    (1, C, H, W): ``(x) -> tuple of outputs``."""

    def __init__(self, net: nn.Module, input_shape: tuple[int, ...], outputs: tuple[str, ...], name: str,
                 signature: Any, threads: int | None = None) -> None:
        x = torch.rand(*input_shape, generator=torch.Generator().manual_seed(0))
        self.graph = OnnxGraph(net, "forward", {"x": x}, outputs, name, signature, _threads(threads),
                               batch_dim=False)

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.graph.run({"x": x}).values())


def lazy_runner(holder: Any, attr: str, net: nn.Module, make: Callable[[], Any]) -> Any:
    """``holder.<attr>``, (re)built by ``make()`` when missing or made for another ``net``
    (a stage whose network object was replaced)."""
    r = getattr(holder, attr, None)
    if r is None or r.net is not net:
        r = make()
        setattr(holder, attr, r)
    return r
