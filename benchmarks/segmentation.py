"""Scene segmentation on held-out generated frames, and what it does to the whole pipeline.

Part 1, segmentation (``cellpose6d.eval.segmentation``): per-part recall and precision at mask
IoU >= 0.5 (parts with visib_fract >= 0.3 required), class accuracy of matched parts, mean IoU,
mask detection AP (COCO / BOP style: AP over IoU 0.50:0.95, AP50, class-agnostic AP50), ms per frame (median, p95) of ``segment()`` on 640x480 frames, on frame sets whose
seeds were never trained on: the randomised training look (``SynthConfig.randomised()``),
a look outside its ranges (``train.segmenter.heldout_look_config()``), the generator's
default look, and (``--looks distractors``) the randomised look with 1-4 objects outside the
library in each pile (``SynthConfig.distractor_look()``): for it also the predicted instances
lying mostly (> 50 % of their pixels) on distractors, i.e. foreign objects reported as parts;
``--looks onekind``: the randomised look with every pile of one library part (touching parts
of one class, ``SynthConfig.same_class_p`` = 1).

Part 2, end to end (``--pipeline-frames N``): ADD(-S)@0.1d of the product pipeline
(pixelfusion-rgbd + multiscale ICP + the gated FPFH fallback; collision and grasps off) with
the segmenter's instances vs with the GT masks, on N frames of ``--pipeline-look`` (default:
the generator's default look; with ``--cell`` and a look of random cameras each frame gets the
cell calibrated for its camera, and its first-call time). Each required GT part is scored with the unused result of its
object that fits it best (ADD(-S)); a part without one counts as a miss. Also the frame time
(median) of both. ``--known-parts``: each frame's pipeline is given the library of that
frame's parts only, as a cell that knows what its bin holds would be configured.

``--cell`` gives the segmenters (and the pipeline) the generator's cell, as a calibrated grasp
cell would: its bin, table and hand-eye calibration.

``--causes`` also puts every required part not matched with its class, and every unmatched
prediction, down to one cause per class (``_causes``: wrong class, merged, split, mask too
small or spilling, no instance, no foreground; fragments, spans, off the parts).

    python benchmarks/segmentation.py --segmenter centervote-rgbd --frames 40 --pipeline-frames 30 --threads 2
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


LOOKS = ("randomised", "heldout", "default", "distractors", "onekind")  # the frame sets, built in main()


def _score_results(results, gts, lib, min_visib):
    """ADD(-S) errors (m) and diameters of the required GT parts, each against the best unused
    result of its object."""
    from cellpose6d.eval.metrics import add, adds

    errs, diams, names = [], [], []
    used: set[int] = set()
    for g in gts:
        if g.visib_fract < min_visib:
            continue
        m = lib[int(g.obj_id)]
        best, bi = np.inf, -1
        for i, r in enumerate(results):
            if i in used or r.obj_id != m.name:
                continue
            Re, te, Rg, tg = r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3]
            e = adds(Re, te, Rg, tg, m.points) if m.adds_symmetric else add(Re, te, Rg, tg, m.points)
            if e < best:
                best, bi = e, i
        if bi >= 0 and best < 0.1 * m.diameter:
            used.add(bi)
        errs.append(best)
        diams.append(m.diameter)
        names.append(m.name)
    return errs, diams, names


def _on_distractors(pred, labels, frac: float = 0.5) -> int:
    """Predicted instances whose mask lies more than ``frac`` on distractor pixels."""
    if labels is None:
        return 0
    on = labels >= 0
    return sum(int(np.count_nonzero(p.mask & on) > frac * max(np.count_nonzero(p.mask), 1)) for p in pred)


def _overlay(rgb, masks, labels):
    """RGB with each mask tinted in its own colour, outlined in white and labelled."""
    import cv2

    img = rgb.astype(np.float32)
    rng = np.random.default_rng(0)
    for m in masks:
        img[m] = 0.45 * img[m] + 0.55 * rng.integers(60, 256, 3)
    out = np.ascontiguousarray(np.clip(img, 0, 255).astype(np.uint8))
    for m, lab in zip(masks, labels):
        cnt, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cnt, -1, (255, 255, 255), 1)
        vs, us = np.nonzero(m)
        if us.size:
            cv2.putText(out, lab, (int(us.mean()) - 20, int(vs.mean())), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    return out


CAUSES_MISS = ("no foreground", "foreground, no instance", "merged with a neighbour", "split into fragments",
               "mask too small (thin / occluded part)", "mask spills off the part", "wrong class, right mask")
CAUSES_FP = ("fragment of a found part", "fragment of a missed part", "spans several parts", "off the parts (bin, floor)",
             "on a barely visible part")


def _fg_full(maps, roi, shape):
    """(H, W) bool: the network's foreground (p(background) < 0.5) at the frame's resolution."""
    import cv2

    H, W = shape
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, W, H)
    out = np.zeros((H, W), bool)
    out[v0:v1, u0:u1] = cv2.resize(np.ascontiguousarray(maps["probs"][0]), (u1 - u0, v1 - v0),
                                   interpolation=cv2.INTER_LINEAR) < 0.5
    return out


def _causes(pred, gts, fg, min_visib, iou_thr=0.5):
    """Why each required part is not matched with its class, and why each unmatched prediction is there.

    A required part g: matched with the right class, else the first that holds of
    - wrong class, right mask: matched (IoU >= iou_thr), top class wrong;
    - split into fragments: two or more predictions each cover >= 15 % of g;
    - merged with a neighbour: the prediction covering most of g (>= 10 %) also covers >= 30 % of
      another part, or has more of its pixels on other parts than on g;
    - mask too small: that prediction lies mostly (>= 70 %) on g but covers too little of it;
    - mask spills off the part: that prediction's pixels are mostly off every part;
    - foreground, no instance / no foreground: no prediction covers 10 % of g; the network's
      foreground covers >= 30 % of g or not (the clustering or the checks dropped it).
    An unmatched prediction p (not on an unrequired part): fragment of a found / a missed part
    (>= 50 % of its pixels on one part), spans several parts (>= 20 % on each of two), off the
    parts (>= 50 % of its pixels on no part), on a barely visible part.
    Returns (list of (class, cause or "ok"), list of (top class, cause))."""
    from cellpose6d.eval.segmentation import greedy_match, mask_iou_matrix

    iou = mask_iou_matrix([p.mask for p in pred], [g.mask for g in gts])
    match = greedy_match(iou, iou_thr)
    if pred and gts:
        P = np.stack([p.mask.reshape(-1) for p in pred]).astype(np.float32)
        G = np.stack([g.mask.reshape(-1) for g in gts]).astype(np.float32)
        inter = P @ G.T  # (P, G) pixels
        psize, gsize = P.sum(1), G.sum(1)
        anyg = G.max(0)
        on_parts = P @ anyg
    else:
        inter = np.zeros((len(pred), len(gts))); psize = np.array([p.mask.sum() for p in pred], float)
        gsize = np.array([g.mask.sum() for g in gts], float); on_parts = np.zeros(len(pred))
    miss = []
    for j, g in enumerate(gts):
        if g.visib_fract < min_visib:
            continue
        i = match.get(j)
        if i is not None:
            miss.append((g.obj_name, "ok" if pred[i].obj_ids[0] == g.obj_name else "wrong class, right mask"))
            continue
        cover = inter[:, j] / max(gsize[j], 1) if len(pred) else np.zeros(0)
        if (cover >= 0.15).sum() >= 2:
            cause = "split into fragments"
        elif cover.size and cover.max() >= 0.10:
            i = int(np.argmax(cover))
            others = np.delete(inter[i] / np.maximum(gsize, 1), j)
            other_px = on_parts[i] - inter[i, j]
            if (others.size and others.max() >= 0.3) or other_px > inter[i, j]:
                cause = "merged with a neighbour"
            elif inter[i, j] >= 0.7 * psize[i]:
                cause = "mask too small (thin / occluded part)"
            else:
                cause = "mask spills off the part"
        else:
            cause = "foreground, no instance" if (fg & g.mask).sum() >= 0.3 * gsize[j] else "no foreground"
        miss.append((g.obj_name, cause))
    fp = []
    used_p = set(match.values())
    for i, p in enumerate(pred):
        if i in used_p:
            continue
        frac = inter[i] / max(psize[i], 1) if len(gts) else np.zeros(0)
        jb = int(np.argmax(frac)) if frac.size else -1
        # a prediction matching an unrequired part is not counted by the metric
        if jb >= 0 and iou[i, jb] >= iou_thr and gts[jb].visib_fract < min_visib:
            continue
        if jb >= 0 and (frac >= 0.2).sum() >= 2:
            cause = "spans several parts"
        elif jb >= 0 and frac[jb] >= 0.5:
            cause = ("on a barely visible part" if gts[jb].visib_fract < min_visib else
                     "fragment of a found part" if jb in match else "fragment of a missed part")
        else:
            cause = "off the parts (bin, floor)"
        fp.append((p.obj_ids[0], cause))
    return miss, fp


def _print_causes(look, miss, fp, names):
    short = {n: n[:9] for n in names}
    print(f"\ncauses, {look}: {len(miss)} required parts, {sum(c == 'ok' for _, c in miss)} matched with the right class")
    print(f"{'cause':42s} {'all':>4s} " + " ".join(f"{short[n]:>9s}" for n in names))
    for cause in ("ok",) + CAUSES_MISS:
        row = [sum(1 for o, c in miss if c == cause and o == n) for n in names]
        print(f"{cause:42s} {sum(row):4d} " + " ".join(f"{v:9d}" for v in row))
    print(f"false positives, {look}: {len(fp)} (by the top class reported)")
    for cause in CAUSES_FP:
        row = [sum(1 for o, c in fp if c == cause and o == n) for n in names]
        print(f"{cause:42s} {sum(row):4d} " + " ".join(f"{v:9d}" for v in row))


def _stage(spec):
    return {"name": spec} if isinstance(spec, str) else spec


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--segmenter", default="centervote-rgbd")
    ap.add_argument("--weights", default=None, help="segmenter weights (default: the shipped ones)")
    ap.add_argument("--frames", type=int, default=40, help="frames per look for the segmentation figures")
    ap.add_argument("--pipeline-frames", type=int, default=0, help="default-look frames for the end-to-end part")
    ap.add_argument("--seed", type=int, default=7500, help="first seed (never trained on)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--classical", action="store_true", help="also score the classical segmenter (class-agnostic)")
    ap.add_argument("--params", default="{}", help='segmenter parameters as JSON, e.g. \'{"min_area_frac": 0}\'')
    ap.add_argument("--cell", action="store_true",
                    help="give the segmenters the generator's cell (bin, table, hand-eye) as the pipeline does")
    ap.add_argument("--looks", nargs="+", default=["randomised", "heldout", "default"],
                    choices=LOOKS, help="frame sets of the segmentation figures")
    ap.add_argument("--pipeline-look", default="default", choices=LOOKS, help="look of the end-to-end frames")
    ap.add_argument("--known-parts", action="store_true",
                    help="end-to-end part: each frame's pipeline gets the library of the parts in that frame only "
                         "(a cell that knows what its bin holds; with --pipeline-look onekind: one part)")
    ap.add_argument("--refiner", default='"icp-multiscale"',
                    help='end-to-end part: the refiner as JSON, a name or {"name": ..., "params": {...}}, '
                         'e.g. \'{"name": "icp-p2l", "params": {"max_iterations": 8}}\'')
    ap.add_argument("--causes", action="store_true",
                    help="also break the misses and false positives down by cause and class (_causes)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--overlay", default=None, help="PNG: ground truth | prediction, the first frame of each look")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    import cv2
    from tqdm import tqdm

    from cellpose6d.cell import default_cell
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.eval.segmentation import SegCounts, match_frame
    from cellpose6d.objects.library import load_library
    from cellpose6d.registry import create
    from cellpose6d.train.segmenter import gt_masks, heldout_look_config

    print(f"command: python {' '.join(sys.argv)}")
    lib = load_library("builtin", with_grasps=False)
    cell = default_cell() if args.cell else None  # the generator renders its bin from default_cell()
    idn = {int(m.obj_id): m.name for m in lib}
    seg_params = ({"weights": args.weights} if args.weights else {}) | json.loads(args.params) | {"threads": args.threads}
    seg = create("segmenter", args.segmenter, **seg_params)
    segs = {args.segmenter: seg}
    if args.classical:
        segs["classical"] = create("segmenter", "classical")
    configs = {"randomised": SynthConfig.randomised(), "heldout": heldout_look_config(), "default": SynthConfig(),
               "distractors": SynthConfig.distractor_look(), "onekind": SynthConfig.randomised(same_class_p=1.0)}
    looks = {title: (args.seed + k, configs[key]) for k, (key, title) in enumerate(
        (("randomised", "randomised (training ranges)"), ("heldout", "held-out look (outside the ranges)"),
         ("default", "default look"), ("distractors", "randomised + 1-4 distractors"),
         ("onekind", "randomised, bins of one part"))) if key in args.looks}
    out: dict = {"args": vars(args), "segmentation": {}}
    rows_img = []
    for look, (seed, cfg) in looks.items():
        samples = list(iter_synth_frames(lib, args.frames, seed=seed, config=cfg, progress=True))
        for name, sg in segs.items():
            tot = SegCounts()
            on_dis = n_dis = 0
            sg.segment(samples[0].frame, lib, cell)  # warm-up
            miss_all, fp_all, seen = [], [], {}
            if args.causes and hasattr(sg, "predict_maps"):
                inner = sg.predict_maps

                def _keep(frame, roi=None, _inner=inner):
                    seen["maps"], seen["roi"] = _inner(frame, roi), roi
                    return seen["maps"]
                sg.predict_maps = _keep
            for s in tqdm(samples, desc=f"{name} / {look}"[:40], unit="frame"):
                t0 = time.perf_counter()
                pred = sg.segment(s.frame, lib, cell)
                ms = (time.perf_counter() - t0) * 1e3
                tot.add(match_frame(pred, gt_masks(s, idn), min_visib=args.min_visib, ms=ms))
                on_dis += _on_distractors(pred, s.extras.get("distractor_labels"))
                if args.causes and "maps" in seen:
                    m, f = _causes(pred, gt_masks(s, idn), _fg_full(seen["maps"], seen["roi"], s.frame.shape),
                                   args.min_visib)
                    miss_all += m; fp_all += f
                n_dis += len(s.extras.get("distractors", []))
                if args.overlay and name == args.segmenter and s is samples[0]:
                    g = gt_masks(s, idn)
                    rows_img.append(np.concatenate([
                        _overlay(s.frame.rgb, [x.mask for x in g], [x.obj_name for x in g]),
                        _overlay(s.frame.rgb, [p.mask for p in pred],
                                 [f"{p.obj_ids[0]} {p.obj_probs[0]:.2f}" for p in pred])], axis=1))
            if miss_all or fp_all:
                _print_causes(f"{name} / {look}", miss_all, fp_all, [m.name for m in lib])
            r = tot.summary()
            r["per_object_recall"] = {k: v[1] / v[0] for k, v in sorted(tot.per_object.items()) if v[0]}
            r["per_object_class_accuracy"] = {k: v[2] / v[1] for k, v in sorted(tot.per_object.items()) if v[1]}
            if n_dis:
                r |= {"distractors": n_dis, "pred_on_distractors": on_dis}
            out["segmentation"][f"{name} / {look}"] = r | {"seed": seed}
    if args.overlay and rows_img:
        cv2.imwrite(args.overlay, np.concatenate(rows_img, axis=0)[..., ::-1])
    print(f"\n{'segmenter / frames':62s} {'parts':>5s} {'recall':>6s} {'prec.':>6s} {'class':>6s} {'mIoU':>6s} "
          f"{'AP':>6s} {'AP50':>6s} {'AP50 a':>6s} {'ms med':>6s} {'p95':>6s}")
    for k, r in out["segmentation"].items():
        print(f"{k:62s} {r['n_required']:5d} {r['recall']:6.3f} {r['precision']:6.3f} {r['class_accuracy']:6.3f} "
              f"{r['mean_iou']:6.3f} {r['ap']:6.3f} {r['ap50']:6.3f} {r['ap50_agnostic']:6.3f} "
              f"{r['ms_median']:6.1f} {r['ms_p95']:6.1f}")
    for k, r in out["segmentation"].items():
        if "distractors" in r:
            print(f"{k}: {r['pred_on_distractors']} of {r['n_pred']} predicted instances lie mostly on distractors "
                  f"({r['distractors']} distractors in the frames)")
    for k, r in out["segmentation"].items():
        print(f"recall / class accuracy per object, {k}: " + ", ".join(
            f"{o} {v:.2f} / {r['per_object_class_accuracy'].get(o, float('nan')):.2f}"
            for o, v in r["per_object_recall"].items()))

    if args.pipeline_frames > 0:
        from cellpose6d import Pipeline
        from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
        from cellpose6d.eval.metrics import recall_at
        from cellpose6d.data.bop import gt_instances

        samples = list(iter_synth_frames(lib, args.pipeline_frames, seed=args.seed + 3, config=configs[args.pipeline_look],
                                         progress=True))
        common = dict(estimator=StageConfig("pixelfusion-rgbd", {"num_threads": args.threads}),
                      refiner=StageConfig.model_validate(_stage(json.loads(args.refiner))),
                      collision=CollisionConfig(enabled=False),
                      grasps=GraspConfig(enabled=False), num_threads=args.threads)
        rows = {}
        modes = ["gt masks", f"{args.segmenter} masks"] + (["classical masks"] if args.classical else [])
        for mode in modes:
            segc = {"gt masks": StageConfig("gt"), "classical masks": StageConfig("classical")}.get(
                mode, StageConfig(args.segmenter, seg_params))
            pcfg = PipelineConfig(segmenter=segc, **common)
            pipe = Pipeline(lib, cell, pcfg)
            errs, diams, names, ms, n_res = [], [], [], [], 0
            for s in tqdm(samples, desc=mode, unit="frame"):
                insts, _ = gt_instances(s, lib, 0.0)
                own_cam = cell is not None and s.frame.intrinsics != cell.intrinsics
                if own_cam or args.known_parts:
                    # randomised cameras: the cell as calibrated for this frame's camera; known parts: their library
                    cell_f = dataclasses.replace(cell, intrinsics=s.frame.intrinsics,
                                                 T_base_cam=s.frame.T_base_cam) if own_cam else cell
                    lib_f = lib.subset(sorted({lib[int(g.obj_id)].name for g in s.gt})) if args.known_parts else lib
                    pipe = Pipeline(lib_f, cell_f, pcfg)
                t0 = time.perf_counter()
                res = pipe(s.frame, instances=insts if mode == "gt masks" else None)
                ms.append((time.perf_counter() - t0) * 1e3)
                n_res += len(res)
                e, d, n = _score_results(res, s.gt, lib, args.min_visib)
                errs += e; diams += d; names += n
            e, d, o = np.asarray(errs), np.asarray(diams), np.asarray(names)
            rows[mode] = {"parts": int(len(e)), "results": n_res, "add(s)_0.1d": float(recall_at(e, d, 0.1)),
                          "frame_ms_median": float(np.median(ms)),
                          "per_object": {k: float(recall_at(e[o == k], d[o == k], 0.1)) for k in sorted(set(names))}}
        out["pipeline"] = rows | {"seed": args.seed + 3, "look": args.pipeline_look}
        print(f"\n{'pipeline (product default, collision/grasps off)':50s} {'parts':>5s} {'results':>7s} "
              f"{'ADD(-S)@0.1d':>12s} {'frame ms':>8s}")
        for k, r in rows.items():
            print(f"{k:50s} {r['parts']:5d} {r['results']:7d} {r['add(s)_0.1d']:12.3f} {r['frame_ms_median']:8.0f}")
            print("   per object: " + " ".join(f"{o} {v:.2f}" for o, v in r["per_object"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
