"""Training loops: the crop estimator (eq. 6), then the learned refiner on the frozen estimator.

Both loops log per epoch to ``train.log`` (and stderr), show tqdm progress, checkpoint every
epoch (``*_last.pt`` with the optimizer state, for ``resume``) and keep the best validation
epoch in the final checkpoint. Epoch ``e`` draws its shuffling, model-point subsets,
dropout and augmentation from seeds derived from (seed, e), so a resumed run reproduces an
uninterrupted one.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from ..errors import ConfigError
from ..geometry.rotations import quat_to_matrix_torch
from ..geometry.symmetry import symmetry_transforms
from ..nn.losses import add_distances, refine_loss, symmetric_gt_poses, transform
from ..refine.learned import PoseRefineNet, refine_iterations
from ..weights import load_checkpoint, save_checkpoint
from .data import CropDataset


@dataclass
class TrainConfig:
    """epochs / refiner_epochs: passes over the training patches; lr: Adam, cosine-decayed to
    lr * lr_min_frac; conf_weight: w of eq. 6; loss_points: model points per sample in the
    loss; refine_iters: refiner iterations unrolled per training step; perturb_*: the
    random GT perturbations the refiner learns to undo; a ``refiner_est_frac`` share of each
    batch starts from the estimator's own poses instead, where those lie within
    ``refiner_max_init_frac`` * diameter (ADD) of the GT: poses outside the refiner's basin
    teach it nothing but noise. oversample {object name: factor}: the estimator draws those
    objects' samples factor times as often (hard parts; the refiner samples uniformly).
    discrete_sym_loss: "min-add" trains parts whose symmetries are all discrete with the ADD
    to the closest symmetric GT variant (see nn/losses.py), "adds" with ADD-S as the papers."""

    epochs: int = 40
    batch_size: int = 16
    lr: float = 1e-3
    lr_min_frac: float = 0.05
    conf_weight: float = 0.015
    loss_points: int = 128
    grad_clip: float = 5.0
    refiner_epochs: int = 15
    refiner_lr: float = 5e-4
    refine_iters: int = 2
    perturb_rot_deg: float = 20.0
    perturb_trans_frac: float = 0.1
    gain_lr_mult: float = 25.0
    refiner_est_frac: float = 0.5
    refiner_max_init_frac: float = 0.3
    seed: int = 0
    threads: int = 2
    device: str = "cpu"
    val_frac: float = 0.1
    max_steps_per_epoch: int = 0
    progress: bool = True
    oversample: dict[str, float] = field(default_factory=dict)
    discrete_sym_loss: str = "min-add"

    def __post_init__(self) -> None:
        if self.discrete_sym_loss not in ("min-add", "adds"):
            raise ConfigError(f"discrete_sym_loss must be 'min-add' or 'adds', got {self.discrete_sym_loss!r}")


class Logger:
    """Appends timestamped lines to ``path`` and echoes them to stderr (above tqdm bars)."""

    def __init__(self, path: Path | None, echo: bool = True) -> None:
        self.path, self.echo = path, echo
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, msg: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}"
        if self.path is not None:
            with open(self.path, "a") as f:
                f.write(line + "\n")
        if self.echo:
            tqdm.write(line, file=sys.stderr)


@dataclass
class ObjectTensors:
    """Per network object: model points (K, P, 3) float32 m, ADD-S flags (K,), diameters (K,) m,
    symmetry transforms (K, S, 4, 4) float32 (identity first, padded with identities),
    n_sym (K,) int64 the number of real (unpadded) transforms, discrete_only (K,) bool
    (symmetric, and every symmetry discrete), the
    library's surface keypoints (K, Kp, 3) float32 m (zeros for objects without; Kp = the most
    any object has, shorter lists padded by repeating their last keypoint)."""

    points: torch.Tensor
    symmetric: torch.Tensor
    diameters: torch.Tensor
    sym_T: torch.Tensor
    keypoints: torch.Tensor
    discrete_only: torch.Tensor
    n_sym: torch.Tensor

    @classmethod
    def from_models(cls, models: list, n_points: int = 1000) -> "ObjectTensors":
        pts = []
        for m in models:
            p = np.asarray(m.points, dtype=np.float32)
            if len(p) == 0:
                p = np.asarray(m.mesh.sample(n_points), dtype=np.float32)
            idx = np.resize(np.arange(len(p)), n_points) if len(p) < n_points else \
                np.linspace(0, len(p) - 1, n_points).round().astype(int)
            pts.append(p[idx])
        syms = [symmetry_transforms(m, n_continuous=36) for m in models]
        S = max(len(x) for x in syms)
        sym_T = np.tile(np.eye(4, dtype=np.float32), (len(models), S, 1, 1))
        for k, x in enumerate(syms):
            sym_T[k, :len(x)] = x
        n_kp = max([len(m.keypoints) for m in models] + [1])
        kps = np.zeros((len(models), n_kp, 3), dtype=np.float32)
        for k, m in enumerate(models):
            if len(m.keypoints):
                kps[k] = np.asarray(m.keypoints, dtype=np.float32)[np.minimum(np.arange(n_kp), len(m.keypoints) - 1)]
        return cls(torch.from_numpy(np.stack(pts)), torch.tensor([bool(m.adds_symmetric) for m in models]),
                   torch.tensor([float(m.diameter) for m in models]), torch.from_numpy(sym_T), torch.from_numpy(kps),
                   torch.tensor([bool(m.adds_symmetric) and not m.symmetries_continuous for m in models]),
                   torch.tensor([len(x) for x in syms], dtype=torch.long))

    def closest_symmetric(self, R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
                          obj_idx: torch.Tensor, n_points: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
        """The GT pose ``T_gt @ S`` (S a symmetry of the object) closest (ADD) to (R, t): a
        well-defined target for a refiner of symmetric parts. (B, 3, 3), (B, 3)."""
        S = self.sym_T[obj_idx].to(R.device)                                  # (B, S, 4, 4)
        if S.shape[1] == 1:
            return R_gt, t_gt
        Rc, tc = symmetric_gt_poses(R_gt, t_gt, S)
        x = self.points[obj_idx][:, :: max(1, self.points.shape[1] // n_points)].to(R.device)
        pc = torch.einsum("bsij,bmj->bsmi", Rc, x) + tc.unsqueeze(2)
        cur = transform(R, t, x).unsqueeze(1)
        k = (pc - cur).norm(dim=-1).mean(-1).argmin(1)
        ar = torch.arange(len(k), device=R.device)
        return Rc[ar, k], tc[ar, k]

    def sample(self, obj_idx: torch.Tensor, m: int, gen: torch.Generator | None) -> torch.Tensor:
        """(B, m, 3) model points of each sample's object (one random subset per batch)."""
        P = self.points.shape[1]
        sel = torch.randperm(P, generator=gen)[:m] if gen is not None else torch.linspace(0, P - 1, m).long()
        return self.points[obj_idx][:, sel]


def _epoch_seed(seed: int, epoch: int, salt: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, salt]).generate_state(1)[0])


def _loader(ds: CropDataset, batch_size: int, shuffle_seed: int | None,
            obj_repeat: dict[int, float] | None = None) -> torch.utils.data.DataLoader:
    """Batches of ``ds``: in order (``shuffle_seed`` None), shuffled, or — with
    ``obj_repeat`` {object index: factor} — drawn with replacement, each sample of those
    objects ``factor`` times as likely (one epoch = len(ds) samples)."""
    gen = None
    if shuffle_seed is not None:
        gen = torch.Generator()
        gen.manual_seed(shuffle_seed)
    drop_last = shuffle_seed is not None and len(ds) > batch_size
    if obj_repeat and shuffle_seed is not None:
        w = torch.tensor([float(obj_repeat.get(p.obj_index, 1.0)) for p in ds.patches], dtype=torch.double)
        sampler = torch.utils.data.WeightedRandomSampler(w, len(ds), replacement=True, generator=gen)
        return torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=0,
                                           drop_last=drop_last)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=shuffle_seed is not None, generator=gen,
                                       num_workers=0, drop_last=drop_last)


def _lr(cfg_lr: float, frac: float, epoch: int, epochs: int) -> float:
    return cfg_lr * (frac + (1 - frac) * 0.5 * (1 + math.cos(math.pi * epoch / max(1, epochs))))


def add_errors(R: torch.Tensor, t: torch.Tensor, batch: dict[str, torch.Tensor], objs: ObjectTensors) -> torch.Tensor:
    """(B,) ADD / ADD-S (per object flag) in metres of poses in the centred frame vs the batch GT."""
    oi = batch["obj_idx"]
    pts = objs.points[oi]
    pred = transform(R.float(), t.float(), pts)
    tgt = transform(batch["R_gt"], batch["t_gt"], pts)
    return add_distances(pred, tgt, objs.symmetric[oi])


def summarise(errors: np.ndarray, obj_idx: np.ndarray, diameters: np.ndarray, names: list[str]) -> dict[str, Any]:
    """Mean ADD(-S) (m), recall at 0.1 d overall and per object."""
    if len(errors) == 0:
        return {"n": 0}
    ok = errors < 0.1 * diameters[obj_idx]
    per = {names[k]: float(ok[obj_idx == k].mean()) for k in np.unique(obj_idx)}
    return {"n": int(len(errors)), "mean_add_m": float(errors.mean()), "median_add_m": float(np.median(errors)),
            "recall_0.1d": float(ok.mean()), "recall_0.1d_per_object": per}


# ------------------------------------------------------------------------------ estimator

@torch.no_grad()
def evaluate_estimator(net: torch.nn.Module, ds: CropDataset, objs: ObjectTensors, names: list[str],
                       batch_size: int = 32, device: str = "cpu") -> dict[str, Any]:
    """ADD(-S) of the most confident point's pose on a (non-augmented) dataset."""
    net.eval()
    errs, oidx, te = [], [], []
    for b in _loader(ds, batch_size, None):
        out = net(b["img"].to(device), b["points"].to(device), b["choose"].to(device), b["obj_idx"].to(device))
        R, t, _ = net.select_poses({k: v.cpu() for k, v in out.items()}, b)
        errs.append(add_errors(R, t, b, objs).numpy())
        te.append((t.float() - b["t_gt"]).norm(dim=-1).numpy())
        oidx.append(b["obj_idx"].numpy())
    e, o = np.concatenate(errs), np.concatenate(oidx)
    return summarise(e, o, objs.diameters.numpy(), names) | {"mean_te_m": float(np.concatenate(te).mean())}


def _resume_state(last: Path, net: torch.nn.Module, opt: torch.optim.Optimizer, resume: bool
                  ) -> tuple[int, list, float]:
    """(first epoch to run, history, best val) — restored from ``last`` into net/opt on resume."""
    if not (resume and last.is_file()):
        return 0, [], float("inf")
    blob = load_checkpoint(last)
    net.load_state_dict(blob["state_dict"])
    opt.load_state_dict(blob["optim"])
    return int(blob["epoch"]) + 1, list(blob["history"]), float(blob["best"])


def train_estimator(net: torch.nn.Module, meta: dict, train_ds: CropDataset, val_ds: CropDataset | None,
                    objs: ObjectTensors, cfg: TrainConfig, out_path: Path, resume: bool = False,
                    log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train with eq. 6; saves the best-validation weights to ``out_path`` (meta + metrics)
    and per-epoch resume state to ``<out_path stem>_last.pt``. Returns the final meta."""
    dev = torch.device(cfg.device)
    net.to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    last = out_path.with_name(out_path.stem + "_last.pt")
    start, history, best = _resume_state(last, net, opt, resume)
    if start:
        log(f"estimator: resumed after epoch {start} (best val mean ADD {best:.4f} m)")
    names = list(meta["objects"])
    repeat = {names.index(k): float(v) for k, v in cfg.oversample.items() if k in names}
    for epoch in range(start, cfg.epochs):
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr(cfg.lr, cfg.lr_min_frac, epoch, cfg.epochs)
        torch.manual_seed(_epoch_seed(cfg.seed, epoch, 1))
        gen = torch.Generator()
        gen.manual_seed(_epoch_seed(cfg.seed, epoch, 2))
        train_ds.set_epoch(epoch)
        net.train()
        loader = _loader(train_ds, cfg.batch_size, _epoch_seed(cfg.seed, epoch, 3), repeat)
        n_steps = len(loader) if not cfg.max_steps_per_epoch else min(len(loader), cfg.max_steps_per_epoch)
        losses, dis, skipped = [], [], 0
        bar = tqdm(loader, total=n_steps, desc=f"estimator {epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=not cfg.progress, leave=False)
        for step, b in enumerate(bar):
            if step >= n_steps:
                break
            out = net(b["img"].to(dev), b["points"].to(dev), b["choose"].to(dev), b["obj_idx"].to(dev))
            mp = objs.sample(b["obj_idx"], cfg.loss_points, gen).to(dev)
            loss, info = net.training_loss(out, {k: v.to(dev) for k, v in b.items()}, objs, mp, cfg.conf_weight,
                                           cfg.discrete_sym_loss)
            opt.zero_grad(set_to_none=True)
            if not torch.isfinite(loss):  # a degenerate Kabsch fit (coincident singular values)
                skipped += 1
                continue
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            if not all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None):
                skipped += 1
                continue
            opt.step()
            losses.append(float(loss.detach()))
            dis.append(float(info["dis"].mean()))
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", add=f"{np.mean(dis[-20:]) * 1000:.1f}mm")
        bar.close()
        rec: dict[str, Any] = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "train_add_m": float(np.mean(dis)),
                               "skipped_steps": skipped,
                               "lr": opt.param_groups[0]["lr"], "time_s": time.perf_counter() - t0}
        if val_ds is not None:
            rec["val"] = evaluate_estimator(net, val_ds, objs, names, cfg.batch_size, cfg.device)
        history.append(rec)
        score = rec["val"]["mean_add_m"] if val_ds is not None else rec["train_add_m"]
        msg = (f"estimator epoch {epoch + 1}/{cfg.epochs} loss {rec['loss']:.4f} train ADD {rec['train_add_m'] * 1e3:.1f} mm"
               f" ({rec['time_s']:.0f} s{f', {skipped} non-finite steps skipped' if skipped else ''})")
        if val_ds is not None:
            msg += f" | val ADD(-S) {rec['val']['mean_add_m'] * 1e3:.1f} mm, <0.1d {rec['val']['recall_0.1d']:.3f}"
        log(msg)
        if score < best:
            best = score
            save_checkpoint(out_path, net.state_dict(), {**meta, "metrics": rec, "train": asdict(cfg)})
        save_checkpoint(last, net.state_dict(), meta, optim=opt.state_dict(), epoch=epoch, history=history, best=best)
    if not out_path.is_file():  # zero epochs requested on a fresh run
        save_checkpoint(out_path, net.state_dict(), {**meta, "train": asdict(cfg)})
    return load_checkpoint(out_path)["meta"] | {"history": history}


# ------------------------------------------------------------------------------ refiner

def random_rotations_torch(n: int, max_angle: float, gen: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations about random axes by angles uniform in [0, max_angle] rad."""
    axis = torch.randn(n, 3, generator=gen)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    ang = torch.rand(n, generator=gen) * max_angle
    q = torch.cat([torch.cos(ang / 2).unsqueeze(-1), axis * torch.sin(ang / 2).unsqueeze(-1)], -1)
    return quat_to_matrix_torch(q)


def perturb_gt(batch: dict[str, torch.Tensor], objs: ObjectTensors, rot_rad: float, trans_frac: float,
               gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """GT poses (centred frame) rotated about the object origin by up to ``rot_rad`` and shifted by
    N(0, trans_frac * diameter) per axis."""
    B = batch["R_gt"].shape[0]
    dR = random_rotations_torch(B, rot_rad, gen)
    d = objs.diameters[batch["obj_idx"]].unsqueeze(-1)
    dt = torch.randn(B, 3, generator=gen) * trans_frac * d
    return batch["R_gt"] @ dR, batch["t_gt"] + dt


def refine_step_losses(refnet: PoseRefineNet, emb: torch.Tensor, points: torch.Tensor, obj_idx: torch.Tensor,
                       R: torch.Tensor, t: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor,
                       model_pts: torch.Tensor, objs: ObjectTensors, iters: int, dense_weight: float = 1.0,
                       sym_loss: str = "min-add") -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
    """Unrolled iterations; each loss is on one residual with the incoming pose detached
    (DenseFusion's scheme): ADD (ADD-S for symmetric parts) of T_delta against the target
    residual T_cur^-1 T_gt, plus for the dense head the mean error of the per-point
    displacements (target from the symmetric GT closest to T_cur). Returns (per-iteration
    mean losses, final R, final t). ``sym_loss="min-add"``: parts with only discrete
    symmetries use plain ADD, the target being already the closest symmetric GT (ADD-S would
    again accept surface overlays that are no symmetry)."""
    losses = []
    feat = refnet.embed(emb)
    oi = obj_idx.cpu()
    sym = objs.symmetric[oi] & ~objs.discrete_only[oi] if sym_loss == "min-add" else objs.symmetric[oi]
    sym = sym.to(R.device)
    for _ in range(iters):
        R, t = R.detach(), t.detach()
        Rg, tg = objs.closest_symmetric(R, t, R_gt, t_gt, oi)
        pts_obj = torch.einsum("bji,bnj->bni", R, points - t.unsqueeze(1))
        d = refnet(pts_obj, feat, obj_idx)
        R_tg = R.transpose(1, 2) @ Rg
        t_tg = torch.einsum("bji,bj->bi", R, tg - t)
        loss = refine_loss(d["R"], d["t"], model_pts, R_tg, t_tg, sym).mean()
        if "disp" in d:
            # where each observed point lies in the true object frame: T_tg^-1 applied to it
            target = torch.einsum("bji,bnj->bni", R_tg, pts_obj - t_tg.unsqueeze(1)) - pts_obj
            loss = loss + dense_weight * (d["disp"] - target).norm(dim=-1).mean()
        losses.append(loss)
        t = t + torch.einsum("bij,bj->bi", R, d["t"])
        R = R @ d["R"]
    return losses, R, t


@torch.no_grad()
def evaluate_refiner(refnet: PoseRefineNet, est_net: torch.nn.Module, ds: CropDataset, objs: ObjectTensors,
                     names: list[str], iterations: tuple[int, ...] = (0, 1, 2, 4), perturb: tuple[float, float] | None = None,
                     batch_size: int = 32, device: str = "cpu", seed: int = 0) -> dict[str, Any]:
    """ADD(-S) after 0..M refiner iterations, starting from the estimator's poses or (``perturb``
    = (rot_rad, trans_frac)) from perturbed GT poses."""
    refnet.eval()
    est_net.eval()
    gen = torch.Generator()
    gen.manual_seed(seed)
    errs: dict[int, list[np.ndarray]] = {m: [] for m in iterations}
    oidx = []
    for b in _loader(ds, batch_size, None):
        out = est_net(b["img"].to(device), b["points"].to(device), b["choose"].to(device), b["obj_idx"].to(device))
        out = {k: v.cpu() for k, v in out.items()}
        if perturb is None:
            R0, t0, _ = est_net.select_poses(out, b)
        else:
            R0, t0 = perturb_gt(b, objs, perturb[0], perturb[1], gen)
        R, t, done = R0, t0, 0
        for m in sorted(iterations):
            R, t = refine_iterations(refnet, b["points"].to(device), out["emb"].to(device), b["obj_idx"].to(device),
                                     R.to(device), t.to(device), m - done)
            R, t = R.cpu(), t.cpu()
            done = m
            errs[m].append(add_errors(R, t, b, objs).numpy())
        oidx.append(b["obj_idx"].numpy())
    o = np.concatenate(oidx)
    d = objs.diameters.numpy()
    return {f"iters_{m}": summarise(np.concatenate(errs[m]), o, d, names) for m in iterations}


def train_refiner(refnet: PoseRefineNet, est_net: torch.nn.Module, meta: dict, train_ds: CropDataset,
                  val_ds: CropDataset | None, objs: ObjectTensors, cfg: TrainConfig, out_path: Path,
                  resume: bool = False, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train the refiner on the frozen estimator's features; best-validation weights to
    ``out_path``, resume state to ``<stem>_last.pt``. Returns the final meta."""
    dev = torch.device(cfg.device)
    if refnet.model_points.abs().sum() == 0:
        mp = objs.points[:, np.linspace(0, objs.points.shape[1] - 1, refnet.model_points.shape[1]).round().astype(int)]
        refnet.set_model_points(mp)
    refnet.to(dev)
    est_net.to(dev).eval()
    for p in est_net.parameters():
        p.requires_grad_(False)
    # The scalar ICP gain of the dense head would take ~1/lr steps to reach 1 at the
    # network's learning rate: it gets its own, larger one.
    gain = [p for n, p in refnet.named_parameters() if n == "icp_gain"]
    rest = [p for n, p in refnet.named_parameters() if n != "icp_gain"]
    opt = torch.optim.Adam([{"params": rest, "lr_mult": 1.0}, {"params": gain, "lr_mult": cfg.gain_lr_mult}],
                           lr=cfg.refiner_lr)
    last = out_path.with_name(out_path.stem + "_last.pt")
    start, history, best = _resume_state(last, refnet, opt, resume)
    if start:
        log(f"refiner: resumed after epoch {start}")
    names = list(meta["objects"])
    rot = math.radians(cfg.perturb_rot_deg)
    for epoch in range(start, cfg.refiner_epochs):
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr(cfg.refiner_lr, cfg.lr_min_frac, epoch, cfg.refiner_epochs) * g["lr_mult"]
        torch.manual_seed(_epoch_seed(cfg.seed, epoch, 11))
        gen = torch.Generator()
        gen.manual_seed(_epoch_seed(cfg.seed, epoch, 12))
        train_ds.set_epoch(1000 + epoch)  # other augmentations than the estimator's epochs
        refnet.train()
        loader = _loader(train_ds, cfg.batch_size, _epoch_seed(cfg.seed, epoch, 13))
        n_steps = len(loader) if not cfg.max_steps_per_epoch else min(len(loader), cfg.max_steps_per_epoch)
        first, final = [], []
        bar = tqdm(loader, total=n_steps, desc=f"refiner {epoch + 1}/{cfg.refiner_epochs}", unit="batch",
                   disable=not cfg.progress, leave=False)
        for step, b in enumerate(bar):
            if step >= n_steps:
                break
            oi = b["obj_idx"].to(dev)
            with torch.no_grad():
                out = est_net(b["img"].to(dev), b["points"].to(dev), b["choose"].to(dev), oi)
                R_e, t_e, _ = est_net.select_poses(out, b)
            R_p, t_p = perturb_gt(b, objs, rot, cfg.perturb_trans_frac, gen)
            use_est = torch.rand(len(oi), generator=gen) < cfg.refiner_est_frac
            if bool(use_est.any()):
                err = add_errors(R_e.cpu(), t_e.cpu(), b, objs)
                use_est &= err < cfg.refiner_max_init_frac * objs.diameters[b["obj_idx"]]
            R0 = torch.where(use_est.view(-1, 1, 1).to(dev), R_e, R_p.to(dev))
            t0_ = torch.where(use_est.view(-1, 1).to(dev), t_e, t_p.to(dev))
            mp = objs.sample(b["obj_idx"], cfg.loss_points, gen).to(dev)
            losses, _, _ = refine_step_losses(refnet, out["emb"], b["points"].to(dev), oi, R0, t0_,
                                              b["R_gt"].to(dev), b["t_gt"].to(dev), mp, objs, cfg.refine_iters,
                                              sym_loss=cfg.discrete_sym_loss)
            loss = torch.stack(losses).sum()
            opt.zero_grad(set_to_none=True)
            if not torch.isfinite(loss):   # a degenerate SVD in the Kabsch fit; skip the batch
                continue
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(refnet.parameters(), cfg.grad_clip)
            opt.step()
            first.append(float(losses[0].detach()))
            final.append(float(losses[-1].detach()))
            bar.set_postfix(it1=f"{np.mean(first[-20:]) * 1e3:.1f}mm", last=f"{np.mean(final[-20:]) * 1e3:.1f}mm")
        bar.close()
        rec: dict[str, Any] = {"epoch": epoch + 1, "train_add_first_m": float(np.mean(first)),
                               "train_add_last_m": float(np.mean(final)), "time_s": time.perf_counter() - t0}
        if val_ds is not None:
            rec["val"] = evaluate_refiner(refnet, est_net, val_ds, objs, names, (0, cfg.refine_iters),
                                          batch_size=cfg.batch_size, device=cfg.device, seed=cfg.seed)
            score = rec["val"][f"iters_{cfg.refine_iters}"]["mean_add_m"]
        else:
            score = rec["train_add_last_m"]
        history.append(rec)
        msg = (f"refiner epoch {epoch + 1}/{cfg.refiner_epochs} train ADD after it1 {rec['train_add_first_m'] * 1e3:.1f} mm, "
               f"after it{cfg.refine_iters} {rec['train_add_last_m'] * 1e3:.1f} mm ({rec['time_s']:.0f} s)")
        if val_ds is not None:
            v0, vm = rec["val"]["iters_0"], rec["val"][f"iters_{cfg.refine_iters}"]
            msg += (f" | val <0.1d {v0['recall_0.1d']:.3f} -> {vm['recall_0.1d']:.3f}, "
                    f"ADD {v0['mean_add_m'] * 1e3:.1f} -> {vm['mean_add_m'] * 1e3:.1f} mm")
        log(msg)
        if score < best:
            best = score
            save_checkpoint(out_path, refnet.state_dict(), {**meta, "metrics": rec, "train": asdict(cfg)})
        save_checkpoint(last, refnet.state_dict(), meta, optim=opt.state_dict(), epoch=epoch, history=history, best=best)
    if not out_path.is_file():
        save_checkpoint(out_path, refnet.state_dict(), {**meta, "train": asdict(cfg)})
    return load_checkpoint(out_path)["meta"] | {"history": history}
