"""GFA-Net (``gfanet-rgbd``) capacity check: can the network fit a few fixed crops?

The first --crops un-augmented crops of a patch cache (``cellpose6d train`` writes
``patches.npz`` into its output folder), batches of 16, Adam at --lr, the network's own
training loss; every 50 steps the mean L1 coordinate error of the training-mode steps and the
median L1 coordinate error of the same crops in eval mode (m, object frame). A network whose
targets were in the wrong frame, or misaligned with the sampled pixels, would not get near 0.

    python benchmarks/gfanet_overfit.py --patches out/train/gfa/patches.npz --steps 300
    python benchmarks/gfanet_overfit.py --patches ... --net '{"mask_input": false, "coord_input": false}' --no-boxes
    python benchmarks/gfanet_overfit.py --patches ... --net '{"dense_head": true}'

The dense head trains on every mask pixel of its map; both columns are measured at the
sampled pixels, so the figures compare with the sampled head's.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--patches", required=True, help="patches.npz of a training run (built-in parts, with RGB)")
    ap.add_argument("--crops", type=int, default=64)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--net", default="{}", help="GFANet keyword arguments as JSON")
    ap.add_argument("--no-boxes", action="store_true", help="no per-object coordinate boxes (coord_scale outputs)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from cellpose6d.estimate.crops import CropConfig
    from cellpose6d.estimate.gfanet import GFANet
    from cellpose6d.objects.library import load_builtin
    from cellpose6d.train.data import CropDataset, load_patches
    from cellpose6d.train.loop import ObjectTensors
    from cellpose6d.train.run import default_net_kwargs

    models = list(load_builtin(with_grasps=False))
    crop = CropConfig(depth_window_m=float(max(m.diameter for m in models)))
    net_kw = json.loads(args.net)
    # the dense head's loss needs the crops' depth and mask maps
    ds = CropDataset(load_patches(args.patches)[:args.crops], crop, "rgbd", None,
                     dense_targets=bool(net_kw.get("dense_head", False)))
    objs = ObjectTensors.from_models(models)
    kw = {} if args.no_boxes else default_net_kwargs(GFANet, models)
    torch.manual_seed(args.seed)
    net = GFANet(len(models), crop.num_points, crop.crop_size, **kw, **net_kw)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    batches = []
    for i in range(0, len(ds) - 15, 16):
        items = [ds[j] for j in range(i, i + 16)]
        batches.append({k: torch.stack([it[k] for it in items]) for k in items[0]})
    t0, hist, rows = time.perf_counter(), [], []
    for s in range(args.steps):
        b = batches[s % len(batches)]
        net.train()
        loss, info = net.training_loss(net(b["img"], b["points"], b["choose"], b["obj_idx"]), b, objs, None, 0.015)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        hist.append(float(info["dis"].mean()))
        if (s + 1) % 50 == 0:
            net.eval()
            with torch.no_grad():
                med = np.median(np.concatenate([net.training_loss(net(f["img"], f["points"], f["choose"], f["obj_idx"]),
                                                                  f, objs, None, 0.015)[1]["dis"].numpy().ravel()
                                                for f in batches]))
            rows.append({"step": s + 1, "train_mean_l1_m": float(np.mean(hist[-50:])), "eval_median_l1_m": float(med)})
            print(f"step {s + 1}: train-mode mean L1 {rows[-1]['train_mean_l1_m'] * 1e3:.1f} mm, eval-mode median L1 "
                  f"{med * 1e3:.1f} mm ({(time.perf_counter() - t0) / (s + 1) * 1e3:.0f} ms/step)", flush=True)
    print(json.dumps({"crops": len(batches) * 16, "net": json.loads(args.net), "boxes": not args.no_boxes, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
