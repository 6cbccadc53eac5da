"""Learned iterative refiner (the pixel-wise fusion network's section 3.3, C/G-AF eq. 4; DenseFusion's refiner).

Each iteration moves the observed points by the inverse of the current pose (into the
current estimate's object frame: if the estimate were right they would lie on the model),
recomputes geometry features with a small PointNet, fuses them with the crop's per-point
features from the estimator network (computed once per crop), and predicts one residual
pose ``T_delta`` (no confidence; see PoseRefineNet for the two heads). The estimate becomes ``T <- T @ T_delta``; after M
iterations ``T = T_0 T_1 ... T_M`` (eq. 4). Output heads are per object, like the
estimator's.

The refiner is tied to the estimator checkpoint whose features it was trained on (its
fingerprint is in the refiner's meta); it recomputes those features itself when the
hypotheses came from another estimator (e.g. FPFH), so it is interchangeable with the ICP
refiners.

Two heads, two registry names: ``learned`` (the ``dense`` head: per-point displacements +
weighted Kabsch, a learned ICP step; weights ``{base}-refiner.pt``) and ``learned-global``
(the papers' head: one residual pose regressed from the pooled features of the re-embedded,
pose-corrected points and the colour embedding; weights ``{base}-refiner-global.pt``).
"""
from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import CheckpointError, ConfigError
from ..estimate.crops import CropPoseEstimator, collate, repo_weights_dir, resolve_device
from ..geometry.kabsch import kabsch_torch
from ..geometry.rotations import quat_to_matrix_torch
from ..nn.onnx_backend import OnnxRefineNet, check_backend, lazy_runner
from ..nn.pointnet import shared_mlp1d
from ..nn.threads import torch_threads
from ..objects.model import ObjectLibrary, ObjectModel
from ..types import Frame, Hypothesis, Instance, RefineFit
from ..verify.depth import DepthVerifier
from .base import Refiner
from .common import fit_stats


class PoseRefineNet(nn.Module):
    """Residual-pose network.

    The observed points, already moved into the current estimate's object frame, go through
    a per-point MLP (PointNet), are fused with the crop's per-point features and pooled
    (max + average + mean point) to a global feature. Two heads turn this into the
    residual pose ``T_delta`` (the true object pose in the current estimate's frame):

    - ``head="dense"`` (default): per point, the displacement to its position in the true
      object frame and a weight; ``T_delta`` is the weighted least-squares (Kabsch) fit of
      the displaced points onto the observed ones. Dense per-point supervision makes this
      learn in far fewer steps than a single regressed pose. The recomputed geometry
      features include, per point, the offset to the nearest model point (the model points
      of each object are a buffer of the network); the displacement is
      ``gain * offset + learned correction`` with a learned gain starting at 0.
    - ``head="global"``: DenseFusion's head, one quaternion + translation regressed from the
      global feature.

    Args:
        num_objects: output groups; emb_dim: D of the estimator's per-point ``emb``.
        point_widths: PointNet MLP on the transformed points.
        emb_widths: projection of the (fixed) crop features, computed once per crop.
        fuse_widths: MLP on the concatenation of point and crop features.
        head_widths: hidden widths of the head.
        point_scale: points are multiplied by this inside the network (m -> dm) and predicted
            translations / displacements divided by it (O(1) numbers inside the layers).
        n_model_points: model points per object in the ``model_points`` buffer (K, P, 3),
            filled with :meth:`set_model_points` before training (saved in the state_dict).
    ``embed(emb (B, N, D)) -> (B, E, N)``; ``forward(points_obj (B, N, 3), emb_feat, obj_idx (B,))
    -> {"R" (B, 3, 3), "t" (B, 3) m, and for the dense head "disp" (B, N, 3) m, "w" (B, N)}``.
    Both heads start at the identity residual (the untrained refiner changes nothing).
    """

    def __init__(self, num_objects: int, emb_dim: int, point_widths: Sequence[int] = (32, 64),
                 emb_widths: Sequence[int] = (64,), fuse_widths: Sequence[int] = (128, 128),
                 head_widths: Sequence[int] = (128, 64), point_scale: float = 10.0, head: str = "dense",
                 n_model_points: int = 500) -> None:
        super().__init__()
        if head not in ("dense", "global"):
            raise ConfigError(f"PoseRefineNet head must be 'dense' or 'global', got {head!r}")
        self.num_objects, self.emb_dim, self.head_type = int(num_objects), int(emb_dim), head
        self.point_scale = float(point_scale)
        self.register_buffer("model_points", torch.zeros(num_objects, int(n_model_points), 3))
        self.icp_gain = nn.Parameter(torch.zeros(()))
        c_in = 7 if head == "dense" else 3   # point, offset to the nearest model point, its length
        self.point_mlp = shared_mlp1d((c_in, *point_widths))
        self.emb_mlp = shared_mlp1d((emb_dim, *emb_widths))
        self.fuse = shared_mlp1d((int(point_widths[-1]) + int(emb_widths[-1]), *fuse_widths))
        cf = int(fuse_widths[-1])
        c_glob = 2 * cf + 3                      # max- and average-pooled fused features + mean point
        if head == "dense":
            self.head = shared_mlp1d((cf + c_glob + 3, *head_widths))
            self.out = nn.Conv1d(int(head_widths[-1]), 4 * num_objects, 1)
        else:
            layers: list[nn.Module] = []
            c = c_glob
            for w in head_widths:
                layers += [nn.Linear(c, int(w)), nn.ReLU(inplace=True)]
                c = int(w)
            self.head = nn.Sequential(*layers)
            self.out = nn.Linear(c, 7 * num_objects)
        nn.init.zeros_(self.out.weight)
        with torch.no_grad():
            self.out.bias.zero_()
            if head == "global":
                self.out.bias.view(num_objects, 7)[:, 0] = 1.0   # identity quaternion

    def set_model_points(self, points: torch.Tensor) -> None:
        """(K, P, 3) object-frame model points (m), one set per network object."""
        if points.shape != self.model_points.shape:
            raise ConfigError(f"model points must be {tuple(self.model_points.shape)}, got {tuple(points.shape)}")
        with torch.no_grad():
            self.model_points.copy_(points)

    def diameters(self) -> torch.Tensor:
        """(K,) approximate model diameters (m) from the model-point buffer (2 x max radius)."""
        c = self.model_points.mean(1, keepdim=True)
        return 2.0 * (self.model_points - c).norm(dim=-1).max(dim=1).values

    def embed(self, emb: torch.Tensor) -> torch.Tensor:
        return self.emb_mlp(emb.transpose(1, 2))

    def nearest_model_offsets(self, points_obj: torch.Tensor, obj_idx: torch.Tensor) -> torch.Tensor:
        """(B, N, 3): from each point to its nearest model point of its object."""
        mp = self.model_points[obj_idx]                                         # (B, P, 3)
        with torch.no_grad():
            nn_idx = torch.cdist(points_obj, mp).argmin(-1)                    # (B, N)
        near = mp.gather(1, nn_idx.unsqueeze(-1).expand(-1, -1, 3))
        return near - points_obj

    # The forward pass in three parts (as the crop networks'): the nearest-model-point search
    # before the layers, the layers (what an ONNX graph holds), the Kabsch fit after them.
    @property
    def graph_inputs(self) -> tuple[str, ...]:
        return ("points_obj", "offsets", "emb_feat", "obj_idx") if self.head_type == "dense" else \
            ("points_obj", "emb_feat", "obj_idx")

    @property
    def graph_outputs(self) -> tuple[str, ...]:
        return ("disp", "w") if self.head_type == "dense" else ("pose",)

    def prepare(self, points_obj: torch.Tensor, emb_feat: torch.Tensor, obj_idx: torch.Tensor
                ) -> dict[str, torch.Tensor]:
        """The graph's inputs; the dense head's add the offsets (B, N, 3) m from each point to
        its nearest model point."""
        if self.head_type != "dense":
            return {"points_obj": points_obj, "emb_feat": emb_feat, "obj_idx": obj_idx}
        return {"points_obj": points_obj, "offsets": self.nearest_model_offsets(points_obj, obj_idx),
                "emb_feat": emb_feat, "obj_idx": obj_idx}

    def graph(self, points_obj: torch.Tensor, *rest: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The layers: dense head (disp (B, N, 3) m, w (B, N)); global head (pose (B, 7):
        quaternion, translation in point-scaled units)."""
        dense = self.head_type == "dense"
        offsets, emb_feat, obj_idx = rest if dense else (None, *rest)
        p = points_obj.transpose(1, 2) * self.point_scale                  # (B, 3, N)
        if dense:
            off = offsets.transpose(1, 2) * self.point_scale
            x = torch.cat([p, off, off.norm(dim=1, keepdim=True)], dim=1)
        else:
            x = p
        f = self.fuse(torch.cat([self.point_mlp(x), emb_feat], dim=1))      # (B, C, N)
        g = torch.cat([f.max(dim=-1).values, f.mean(dim=-1), p.mean(dim=-1)], dim=1)
        ar = torch.arange(p.shape[0], device=p.device)
        if not dense:
            return (self.out(self.head(g)).reshape(-1, self.num_objects, 7)[ar, obj_idx],)
        N = p.shape[-1]
        h = self.head(torch.cat([f, g.unsqueeze(-1).expand(-1, -1, N), p], dim=1))
        o = self.out(h).reshape(p.shape[0], self.num_objects, 4, N)[ar, obj_idx]   # (B, 4, N)
        disp = ((self.icp_gain * off + o[:, :3]) / self.point_scale).transpose(1, 2)   # (B, N, 3)
        # Learned weight times a robust prior: points far from the model (background pixels of a
        # bleeding mask, flying pixels) start with little say in the fit.
        scale = self.point_scale * 0.1 * self.diameters()[obj_idx].unsqueeze(-1)
        w = torch.sigmoid(o[:, 3] + 2.0) / (1.0 + (off.norm(dim=1) / scale.clamp_min(1e-6)) ** 2)
        return disp, w

    def finish(self, raw: dict[str, torch.Tensor], points_obj: torch.Tensor) -> dict[str, torch.Tensor]:
        """{"R" (B, 3, 3), "t" (B, 3) m (+ "disp", "w")} from the graph's outputs."""
        if "pose" in raw:
            o = raw["pose"]
            return {"R": quat_to_matrix_torch(o[:, :4]), "t": o[:, 4:] / self.point_scale}
        R, t = kabsch_torch(points_obj + raw["disp"], points_obj, raw["w"])
        return {"R": R, "t": t, "disp": raw["disp"], "w": raw["w"]}

    def forward(self, points_obj: torch.Tensor, emb_feat: torch.Tensor, obj_idx: torch.Tensor
                ) -> dict[str, torch.Tensor]:
        raw = self.graph(*self.prepare(points_obj, emb_feat, obj_idx).values())
        return self.finish(dict(zip(self.graph_outputs, raw)), points_obj)


def refine_iterations(net: PoseRefineNet, points_cam: torch.Tensor, emb: torch.Tensor, obj_idx: torch.Tensor,
                      R: torch.Tensor, t: torch.Tensor, iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Run M refinement iterations (no grad bookkeeping of its own).

    points_cam (B, N, 3) observed camera-frame points (m, any origin consistent with t);
    emb (B, N, D) crop features; R (B, 3, 3), t (B, 3) current T_cam_obj in that frame.
    Returns the refined (R, t): ``T <- T @ T_delta`` per iteration.
    """
    feat = net.embed(emb)
    for _ in range(int(iterations)):
        pts_obj = torch.einsum("bji,bnj->bni", R, points_cam - t.unsqueeze(1))   # R^T (p - t)
        d = net(pts_obj, feat, obj_idx)
        t = t + torch.einsum("bij,bj->bi", R, d["t"])
        R = R @ d["R"]
    return R, t


HEAD_NAMES = {"dense": "learned", "global": "learned-global"}   # head -> registry name
HEAD_SUFFIX = {"dense": "refiner", "global": "refiner-global"}   # head -> default weights {base}-{suffix}.pt


class LearnedRefiner(Refiner):
    """Registry ``learned`` (dense head) and ``learned-global`` (the papers' global head).

    Args:
        weights: refiner checkpoint; None = ``objects/weights/{base}-refiner.pt`` (dense) or
            ``{base}-refiner-global.pt`` (global).
        head: "dense" or "global": which head the weights must hold (CheckpointError otherwise)
            and which default weights file is meant.
        base: estimator name used only to find the default weights (default "pixelfusion-rgbd").
        estimator_weights: the estimator checkpoint the refiner was trained on; None = the file
            named in the refiner's meta, next to the refiner checkpoint.
        iterations: M (default 2).
        device, num_threads: as for the estimators.
        inlier_dist: distance (m) for the reported fit (fitness / inlier RMSE).
        keep_better_fit: keep the incoming pose when the refined one fits the observed points
            worse (lower fitness, or equal fitness and higher inlier RMSE); the hypothesis says
            so in its notes. A refiner should never make a pose fit the data worse, and the
            learned one sometimes turns a housing that was right.
        verify_guard: after each iteration, keep the new pose only if it explains the frame's
            depth at least as well as the pose the iteration started from, scored by
            render-and-compare (:class:`~cellpose6d.verify.depth.DepthVerifier` with its
            defaults, against the instance mask); otherwise stop at the previous pose, with a
            note. The fit guard above only sees the crop's points, which a pose can fit while
            putting model surface where the camera saw through (free space) or leaving the
            mask unexplained. Needs the instance (mask) and depth, which refine() has anyway.
        net, estimator, meta: in-memory construction (training, tests).
        backend: "torch" or "onnx" (the network's layers in onnxruntime, CPU; the estimator the
            weights name runs on it too: :mod:`cellpose6d.nn.onnx_backend`).
    """

    name = "learned"
    uses_device = True
    trainable = True

    def __init__(self, weights: str | Path | None = None, base: str = "pixelfusion-rgbd",
                 estimator_weights: str | Path | None = None, iterations: int = 2, device: str = "cpu",
                 num_threads: int | None = 2, inlier_dist: float = 0.005, net: PoseRefineNet | None = None,
                 estimator: CropPoseEstimator | None = None, meta: dict | None = None,
                 keep_better_fit: bool = True, head: str = "dense", backend: str = "torch",
                 verify_guard: bool = True) -> None:
        if int(iterations) < 0:
            raise ConfigError(f"iterations must be >= 0, got {iterations}")
        if head not in HEAD_NAMES:
            raise ConfigError(f"refiner head must be one of {sorted(HEAD_NAMES)}, got {head!r}")
        self.name = HEAD_NAMES[head]
        self.iterations = int(iterations)
        self.device = resolve_device(device)
        self.backend = check_backend(backend, "learned refiner")
        if backend == "onnx" and self.device.type != "cpu":
            raise ConfigError("learned refiner: backend 'onnx' runs on the CPU; use device='cpu' or backend='torch'")
        self.num_threads = num_threads  # applied within refine() (torch) or to the onnxruntime sessions
        self.inlier_dist = float(inlier_dist)
        self.keep_better_fit = bool(keep_better_fit)
        self.verifier = DepthVerifier() if verify_guard else None
        if net is None:
            path = Path(weights) if weights is not None else repo_weights_dir() / f"{base}-{HEAD_SUFFIX[head]}.pt"
            net, estimator, meta = self._load(path, estimator_weights, device, backend, num_threads)
            if net.head_type != head:
                raise CheckpointError(f"{path} holds a {net.head_type!r}-head refiner; {self.name!r} needs a "
                                      f"{head!r}-head one (registry name {HEAD_NAMES[net.head_type]!r})")
        elif estimator is None or meta is None:
            raise ConfigError("an in-memory refiner needs its estimator and meta")
        elif net.head_type != head:
            raise ConfigError(f"in-memory refiner has a {net.head_type!r} head; pass head={net.head_type!r}")
        self.net, self.estimator, self.meta = net.to(self.device).eval(), estimator, meta
        self.objects = list(meta["objects"])
        if self.objects != list(estimator.objects):
            raise CheckpointError(f"refiner objects {self.objects} differ from its estimator's {estimator.objects}")
        self.obj_index = {n: i for i, n in enumerate(self.objects)}
        self.min_points = estimator.crop_cfg.min_points
        self.backend_net()  # an onnx backend exports (or loads) its graphs now, not on the first frame

    def backend_net(self) -> Any:
        """What runs the network: ``self.net`` (torch) or its onnxruntime runner."""
        if self.backend == "torch":
            return self.net
        return lazy_runner(self, "_onnx", self.net, lambda: OnnxRefineNet(
            self.net, self.estimator.crop_cfg.num_points, f"{self.estimator.name}-{self.name}",
            self.meta.get("net_kwargs"), self.num_threads))

    @classmethod
    def global_head(cls, **kw: Any) -> "LearnedRefiner":
        """Registry ``learned-global``: the papers' global-head refiner."""
        return cls(head="global", **kw)

    @staticmethod
    def _load(path: Path, estimator_weights, device, backend: str = "torch", num_threads: int | None = None
              ) -> tuple[PoseRefineNet, CropPoseEstimator, dict]:
        from .. import registry
        from ..weights import FORMAT_REFINER, load_checkpoint, load_state_strict

        blob = load_checkpoint(path, fmt=FORMAT_REFINER, architecture="pose-refine-net")
        meta = blob["meta"]
        est_path = Path(estimator_weights) if estimator_weights is not None else path.parent / meta["base_weights"]
        # the estimator takes the refiner's thread count
        est = registry.create("estimator", meta["base_estimator"], weights=est_path, device=device,
                              num_threads=num_threads, backend=backend)
        if est.key != meta["base_key"]:
            raise CheckpointError(f"{path}: refiner was trained on estimator weights {meta['base_key']} but "
                                  f"{est_path} is {est.key}; use the estimator checkpoint it was trained with")
        try:
            net = PoseRefineNet(**meta["net_kwargs"])
        except TypeError as e:
            raise CheckpointError(f"{path}: cannot build PoseRefineNet from net_kwargs: {e}") from e
        load_state_strict(net, blob["state_dict"], str(path))
        return net, est, meta

    # -- core ------------------------------------------------------------------------------
    def refine_tensors(self, points: torch.Tensor, centroid: torch.Tensor, emb: torch.Tensor, obj_idx: torch.Tensor,
                       T_init: np.ndarray, iterations: int | None = None) -> np.ndarray:
        """Refine a batch: points (B, N, 3) centred camera-frame points, centroid (B, 3), emb
        (B, N, D), obj_idx (B,), T_init (B, 4, 4) T_cam_obj -> (B, 4, 4) float64."""
        M = self.iterations if iterations is None else int(iterations)
        T_init = np.asarray(T_init, dtype=np.float64)
        c = centroid.double().cpu().numpy()
        R0 = torch.from_numpy(T_init[:, :3, :3].astype(np.float32)).to(self.device)
        t0 = torch.from_numpy((T_init[:, :3, 3] - c).astype(np.float32)).to(self.device)
        with torch.inference_mode():
            R, t = refine_iterations(self.backend_net(), points.to(self.device), emb.to(self.device),
                                     obj_idx.to(self.device), R0, t0, M)
        T = np.tile(np.eye(4), (len(T_init), 1, 1))
        Rn = R.double().cpu().numpy()
        # Re-orthonormalise: float32 products drift by ~1e-7 per iteration.
        U, _, Vt = np.linalg.svd(Rn)
        T[:, :3, :3] = U @ Vt
        T[:, :3, 3] = t.double().cpu().numpy() + c
        return T

    def _verified_iterations(self, frame: Frame, masks: list[np.ndarray], models: list[ObjectModel],
                             points: torch.Tensor, centroid: torch.Tensor, emb: torch.Tensor, obj_idx: torch.Tensor,
                             T_init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One iteration at a time; a crop's new pose is kept only if its depth-verification
        score is >= that of the pose it started from, else the crop stops there (the next
        iteration from the same pose would propose the same step). Returns (T (B, 4, 4),
        accepted iterations (B,) int)."""
        def score(b: int, T: np.ndarray) -> float:
            return self.verifier.score_pose(frame.depth, frame.intrinsics, models[b], T, masks[b]).score

        T = np.array(T_init, dtype=np.float64, copy=True)
        best = np.array([score(b, T[b]) for b in range(len(T))])
        steps = np.zeros(len(T), dtype=np.int64)
        active = np.arange(len(T))
        for _ in range(self.iterations):
            if not active.size:
                break
            sel = torch.from_numpy(active)
            T_try = self.refine_tensors(points[sel], centroid[sel], emb[sel], obj_idx[sel], T[active], iterations=1)
            keep = []
            for j, b in enumerate(active):
                s = score(b, T_try[j])
                if s >= best[b]:
                    T[b], best[b], steps[b] = T_try[j], s, steps[b] + 1
                    keep.append(b)
            active = np.asarray(keep, dtype=np.int64)
        return T, steps

    def _fit(self, model, pts_cam: np.ndarray, T: np.ndarray) -> RefineFit:
        f, rmse = fit_stats(pts_cam, model, T, self.inlier_dist, dense=False)
        return RefineFit(fitness=f, inlier_rmse=rmse, iterations=self.iterations, refiner=self.name)

    def refine(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
               library: ObjectLibrary) -> list[Hypothesis]:
        """Refined copies of the hypotheses (batched over the frame). A hypothesis the refiner
        cannot handle (unknown object, too few points, no instance) is returned unchanged
        with a note. A torch network runs on ``num_threads`` torch threads, restored after."""
        with torch_threads(self.num_threads if self.backend == "torch" else None):
            return self._refine(frame, instances, hypotheses, library)

    def _refine(self, frame: Frame, instances: list[Instance], hypotheses: list[Hypothesis],
                library: ObjectLibrary) -> list[Hypothesis]:
        t0 = time.perf_counter()
        by_id = {inst.instance_id: inst for inst in instances}
        out: list[Hypothesis] = []
        ready: list[tuple[int, np.ndarray, np.ndarray, torch.Tensor]] = []   # (slot, points, centroid, emb)
        need_emb: list[tuple[int, Any]] = []
        for h in hypotheses:
            h = copy.copy(h)
            h.notes, h.extras = list(h.notes), dict(h.extras)
            out.append(h)
            k = len(out) - 1
            inst = by_id.get(h.instance_id)
            if h.obj_id not in self.obj_index:
                h.notes.append(f"{self.name}: object {h.obj_id!r} not in the refiner's objects; pose not refined")
                continue
            if inst is None or frame.depth is None:
                h.notes.append(f"{self.name}: no instance mask / depth for this hypothesis; pose not refined")
                continue
            if h.crop is not None and h.crop.key == self.estimator.key:
                ready.append((k, h.crop.points, h.crop.centroid, h.crop.emb))
                continue
            crop = self.estimator.crop_instance(frame, inst)
            if isinstance(crop, str):
                h.notes.append(f"{self.name}: {crop}; pose not refined")
                continue
            need_emb.append((k, crop))
        if need_emb:
            batch = collate([c for _, c in need_emb], [self.obj_index[out[k].obj_id] for k, _ in need_emb],
                            self.estimator.device)
            emb = self.estimator.run_network(batch)["emb"].cpu()
            for b, (k, crop) in enumerate(need_emb):
                ready.append((k, crop.points, crop.centroid, emb[b]))
        if ready:
            pts = torch.from_numpy(np.stack([r[1] for r in ready]))
            cen = torch.from_numpy(np.stack([r[2] for r in ready]))
            emb = torch.stack([r[3] for r in ready])
            oi = torch.as_tensor([self.obj_index[out[r[0]].obj_id] for r in ready], dtype=torch.long)
            T_init = np.stack([out[r[0]].T_cam_obj for r in ready])
            if self.verifier is None:
                T_new, steps = self.refine_tensors(pts, cen, emb, oi, T_init), np.full(len(ready), self.iterations)
            else:
                hyps = [out[r[0]] for r in ready]
                T_new, steps = self._verified_iterations(frame, [by_id[h.instance_id].mask for h in hyps],
                                                         [library[h.obj_id] for h in hyps], pts, cen, emb, oi, T_init)
                for h, n in zip(hyps, steps):
                    if n < self.iterations:
                        h.notes.append(f"{self.name}: iteration {n + 1} explained the depth worse (verify score); "
                                       f"kept the pose after {n} iteration(s)")
            for b, (k, p, c, _) in enumerate(ready):
                h = out[k]
                obs = p.astype(np.float64) + c
                fit = self._fit(library[h.obj_id], obs, T_new[b])
                fit.iterations = int(steps[b])
                if self.keep_better_fit:
                    before = self._fit(library[h.obj_id], obs, T_init[b])
                    if (before.fitness, -before.inlier_rmse) > (fit.fitness, -fit.inlier_rmse):
                        h.notes.append(f"{self.name}: refined pose fit worse (fitness {fit.fitness:.2f} < "
                                       f"{before.fitness:.2f}); kept the incoming pose")
                        before.iterations = 0
                        h.fit = before
                        continue
                h.T_cam_obj = T_new[b]
                h.fit = fit
        dt = (time.perf_counter() - t0) * 1e3 / max(1, len(out))
        for h in out:
            if h.fit is None or h.fit.refiner != self.name:
                h.fit = RefineFit(refiner=self.name, iterations=0)
            h.fit.time_ms = dt
        return out
