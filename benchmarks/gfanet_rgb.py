"""GFA-Net (``gfanet-rgbd``) from RGB only: ADD(-S)@0.1d, 2-D projection error and latency.

Every frame is given to the estimator without depth (``Frame.depth = None``), with the GT
masks of the instances with visib_fract >= --min-visib. Frames: generated bin frames with a
seed never used in training (``--frames N --seed S``, ``--look randomised`` by default), or
a BOP dataset's real RGB images (``--dataset DIR --objects DIR/models``; its depth is not
read). Reported: ADD(-S) < 0.1 d (ADD-S for the parts scored with ADD-S), mean 2-D
projection error of the model points < 5 px (minimum over the symmetric GT poses), per
object; and ms per part of ``estimate()`` (network + PnP) on calls of exactly --parts parts
(the first --parts instances of the frames that have as many), median and p95 of the wall
time, and the median of the process's CPU time (a loaded machine inflates the wall time),
and the median wall time of the weighted PnP alone (``select_poses``).

    python benchmarks/gfanet_rgb.py --frames 60 --seed 777 --json out.json
    python benchmarks/gfanet_rgb.py --dataset ../shared/data/lmo --objects ../shared/data/lmo/models \\
        --weights out/train/gfa-lmo/gfanet-rgbd.pt --render-masks

Several ``--weights`` and several ``--pnp`` settings (weighted-PnP overrides, e.g.
``top_k=64,refine_passes=1,ransac_iters=30``; ``default`` = the checkpoint's own) are scored
on the same frames, each pair in turn (one record each, a list in the JSON):

    python benchmarks/gfanet_rgb.py --frames 60 --seed 777 --threads 1 --weights old.pt new.pt \
        --pnp default top_k=64,refine_passes=1

``--frames-cache F.npz`` renders the generated frames once and reads them back in later runs
(the same figures; a latency run on an idle machine then spends no time rendering).

``--render-masks``, for a dataset without ``mask_visib/``: each GT instance's visible mask is
ray-cast from the annotated models at their GT poses (one id image per frame), so it is
occluded by the other annotated objects only, not by unannotated clutter.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm


def render_visible_masks(sample, lib) -> None:
    """Fill each GT instance's ``mask_visib`` ((H, W) bool) of ``sample`` in place: the pixels
    where its model, at its GT pose, is the nearest of the frame's annotated models in
    ``lib`` (instances of other objects keep None)."""
    from cellpose6d.render.raycast import Renderer

    gts = [g for g in sample.gt if g.obj_id in lib]
    if not gts:
        return
    ids = Renderer([lib[g.obj_id].mesh for g in gts], nthreads=1).render(
        [g.T_cam_obj for g in gts], sample.frame.intrinsics).ids
    for k, g in enumerate(gts):
        g.mask_visib = ids == k


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", nargs="+", default=[None], help="gfanet-rgbd checkpoints (default: the shipped one)")
    ap.add_argument("--pnp", nargs="+", default=["default"],
                    help="weighted-PnP overrides KEY=VALUE[,KEY=VALUE] (top_k, refine_passes, ransac_iters, "
                         "ransac_px, refine_iters), or 'default'")
    ap.add_argument("--objects", default="builtin", help="object library: 'builtin' or a BOP models dir")
    ap.add_argument("--dataset", default=None, help="BOP dataset folder (real RGB; default: generated frames)")
    ap.add_argument("--frames", type=int, default=60, help="generated frames, or at most this many dataset frames")
    ap.add_argument("--seed", type=int, default=777, help="seed of the generated frames (never a training seed)")
    ap.add_argument("--look", choices=["default", "randomised"], default="randomised")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--parts", type=int, default=5, help="parts per estimate() call in the latency figure")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--render-masks", action="store_true",
                    help="dataset without mask_visib/: ray-cast the visible masks of the annotated models at "
                         "their GT poses (occluded by each other only)")
    ap.add_argument("--frames-cache", default=None, metavar="NPZ",
                    help="generated frames: load them from this file if it exists, else render and save them there "
                         "(RGB, intrinsics and GT only)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from cellpose6d.data.bop import BopDataset, gt_instances
    from cellpose6d.estimate.gfanet import GFANetEstimator
    from cellpose6d.eval.metrics import add_or_adds, proj_2d
    from cellpose6d.geometry.symmetry import symmetry_transforms
    from cellpose6d.objects.library import load_library

    lib = load_library(args.objects, with_grasps=False)
    pnp_over = [parse_pnp(x) for x in args.pnp]
    if args.dataset:
        ds = BopDataset(args.dataset, load_depth=False)
        samples = [ds[i] for i in range(min(len(ds), args.frames))]
        if args.render_masks:
            for s in samples:
                render_visible_masks(s, lib)
        elif any(g.mask_visib is None for s in samples for g in s.gt):
            raise SystemExit(f"{args.dataset}: GT instances without a visible mask (no mask_visib/); "
                             "--render-masks ray-casts them from the models at the GT poses")
        source = f"BOP dataset {args.dataset} (real RGB, {len(samples)} frames)"
    else:
        from cellpose6d.data.synth.config import SynthConfig
        from cellpose6d.data.synth.generator import iter_synth_frames

        cfg = SynthConfig.randomised() if args.look == "randomised" else None
        if args.frames_cache and Path(args.frames_cache).is_file():
            samples = load_frames(args.frames_cache, (args.frames, args.seed, args.look))
        else:
            samples = list(iter_synth_frames(lib, args.frames, seed=args.seed, config=cfg, progress=True))
            if args.frames_cache:
                save_frames(args.frames_cache, samples, (args.frames, args.seed, args.look))
        source = f"{args.frames} generated frames (seed {args.seed}, {args.look} look)"
    syms = {m.name: symmetry_transforms(m) for m in lib}
    results = []
    for w in args.weights:
        est = GFANetEstimator.rgbd(weights=w, num_threads=args.threads)
        base = dict(est.net.pnp)
        for over in pnp_over:
            est.net.pnp = {**base, **over}
            res = score(est, samples, lib, syms, args, add_or_adds, proj_2d, gt_instances)
            results.append({"command": "python " + " ".join(sys.argv), "source": source,
                            "weights": str(est.weights_path), "pnp": est.net.pnp, **res})
            print(json.dumps(results[-1], indent=2), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results[0] if len(results) == 1 else results, f, indent=2)
    return 0


def save_frames(path: str, samples: list, key: tuple) -> None:
    """The RGB images, intrinsics and GT (poses, visible masks, visib_fract) of ``samples``."""
    g = [(i, x) for i, s in enumerate(samples) for x in s.gt if x.mask_visib is not None]
    K = [s.frame.intrinsics for s in samples]
    if any(k.dist is not None for k in K):
        raise SystemExit("--frames-cache: frames with lens distortion are not cached")
    np.savez_compressed(path, key=np.array([str(k) for k in key]), rgb=np.stack([s.frame.rgb for s in samples]),
                        K=np.array([[k.fx, k.fy, k.cx, k.cy, k.width, k.height] for k in K]),
                        ids=np.array([[s.scene_id, s.im_id] for s in samples]),
                        g_frame=np.array([i for i, _ in g]), g_obj=np.array([x.obj_id for _, x in g]),
                        g_T=np.array([x.T_cam_obj for _, x in g]), g_vf=np.array([x.visib_fract for _, x in g]),
                        g_index=np.array([x.gt_index for _, x in g]),
                        g_mask=np.packbits(np.array([x.mask_visib for _, x in g]), axis=-1))


def load_frames(path: str, key: tuple) -> list:
    """The samples :func:`save_frames` wrote (RGB only: no depth), checked against (frames, seed, look)."""
    from cellpose6d.data.bop import BopSample, GTInstance
    from cellpose6d.types import CameraIntrinsics, Frame

    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    if list(a["key"]) != [str(k) for k in key]:
        raise SystemExit(f"--frames-cache {path} holds frames {list(a['key'])}, not {[str(k) for k in key]}")
    out = []
    for i, (k, ids) in enumerate(zip(a["K"], a["ids"])):
        W, H = int(k[4]), int(k[5])
        intr = CameraIntrinsics(fx=float(k[0]), fy=float(k[1]), cx=float(k[2]), cy=float(k[3]), width=W, height=H)
        gts = [GTInstance(int(a["g_obj"][j]), a["g_T"][j], np.unpackbits(a["g_mask"][j], axis=-1, count=W).astype(bool),
                          float(a["g_vf"][j]), int(a["g_index"][j])) for j in np.nonzero(a["g_frame"] == i)[0]]
        out.append(BopSample(int(ids[0]), int(ids[1]), Frame(depth=None, intrinsics=intr, rgb=a["rgb"][i]), gts))
    return out


def parse_pnp(spec: str) -> dict:
    """'default' -> {}; 'top_k=64,refine_passes=1' -> {'top_k': 64, 'refine_passes': 1}."""
    if spec == "default":
        return {}
    out = {}
    for item in filter(None, spec.split(",")):
        k, _, v = item.partition("=")
        if k not in ("top_k", "refine_passes", "ransac_iters", "ransac_px", "refine_iters"):
            raise SystemExit(f"--pnp: unknown key {k!r}")
        out[k] = float(v) if k == "ransac_px" else int(v)
    return out


def score(est, samples, lib, syms, args, add_or_adds, proj_2d, gt_instances) -> dict:
    """ADD(-S), projection and latency figures of ``est`` on ``samples`` (RGB only)."""
    rows, ms_part, cpu_part, pnp_part = [], [], [], []
    pnp = est.net.select_poses

    def timed_pnp(out, batch):   # the PnP share of the latency call
        t = time.perf_counter()
        r = pnp(out, batch)
        pnp_part.append((time.perf_counter() - t) * 1e3 / args.parts)
        return r

    for s in tqdm(samples, desc="frames", disable=True):
        insts, gts = gt_instances(s, lib, args.min_visib)
        if not insts:
            continue
        frame = dataclasses.replace(s.frame, depth=None)  # RGB only
        hyps = est.estimate(frame, insts, lib)
        if len(insts) >= args.parts:
            t0, c0 = time.perf_counter(), time.process_time()
            est.net.select_poses = timed_pnp
            est.estimate(frame, insts[:args.parts], lib)
            del est.net.select_poses
            ms_part.append((time.perf_counter() - t0) * 1e3 / args.parts)
            cpu_part.append((time.process_time() - c0) * 1e3 / args.parts)
        K = frame.intrinsics.K
        for inst, g in zip(insts, gts):
            m = lib[g.obj_id]
            h = next((h for h in hyps if h.instance_id == inst.instance_id and h.obj_id == m.name), None)
            Rg, tg = g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3]
            if h is None or h.score <= 0:
                e_add, e_px = np.inf, np.inf
            else:
                Re, te = h.T_cam_obj[:3, :3], h.T_cam_obj[:3, 3]
                e_add = add_or_adds(Re, te, Rg, tg, m.points, m.adds_symmetric)
                e_px = proj_2d(Re, te, Rg, tg, m.points, K, syms[m.name])
            rows.append((m.name, e_add / m.diameter, e_px))
    names = sorted({r[0] for r in rows})
    rel = np.array([r[1] for r in rows])
    px = np.array([r[2] for r in rows])
    obj = np.array([r[0] for r in rows])
    return {
        "n": len(rows), "add(s)_0.1d": float(np.mean(rel < 0.1)), "proj_5px": float(np.mean(px < 5.0)),
        "median_add(s)_rel_d": float(np.median(rel)), "median_proj_px": float(np.median(px)),
        "per_object": {n: {"n": int((obj == n).sum()), "add(s)_0.1d": float(np.mean(rel[obj == n] < 0.1)),
                           "proj_5px": float(np.mean(px[obj == n] < 5.0))} for n in names},
        "parts_per_call": args.parts, "latency_calls": len(ms_part),
        "ms_per_part_median": float(np.median(ms_part)) if ms_part else None,
        "ms_per_part_p95": float(np.percentile(ms_part, 95)) if ms_part else None,
        "cpu_ms_per_part_median": float(np.median(cpu_part)) if cpu_part else None,
        "pnp_ms_per_part_median": float(np.median(pnp_part)) if pnp_part else None,
        "threads": args.threads,
    }


if __name__ == "__main__":
    raise SystemExit(main())
