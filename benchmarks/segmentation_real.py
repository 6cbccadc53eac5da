"""Scene segmentation on real frames of a BOP dataset, and what it does to the pose accuracy.

Part 1, segmentation (``cellpose6d.eval.segmentation``): per-part recall and precision at mask
IoU >= 0.5 (parts with visib_fract >= ``--min-visib`` required), class accuracy of the matched
parts (the classical segmenter is class-agnostic: no class figure), mean IoU, mask detection AP
(IoU 0.50:0.95; class-agnostic AP50 for every segmenter), wall and CPU
(``time.process_time``) ms per frame of ``segment()`` (median, p95), for the learned segmenter
(``--segmenter`` with ``--weights``) and the ``--baselines`` on the same frames. No cell is
given: a BOP dataset carries no bin, table or hand-eye calibration.

Part 2, pose accuracy (``--pose-rows``): the classical path of docs/real_sensor.md, ``Pipeline``
with the ``fpfh`` estimator (``--fpfh``), the ``--refiner``, the depth verifier choosing per
instance, collision and grasps off, run once per mask source: ``gt`` (the visible GT masks of
the required parts, as ``benchmarks/classical_ycbv.py``), the learned segmenter's own masks and
the baselines'. Each required GT part is scored with the unused result of its object that fits
it best (ADD-S for the library's ADD-S objects, ``adds_symmetric_obj_ids.json``, else ADD); a
part without a result of its object is a miss. ADD(-S)@0.1d, ADD(S) AUC (VOCap, 0.1 m), per
object, and the wall and CPU ms per frame of the whole call. Class-agnostic masks make the
estimator try every library object on every instance.

``--render-frames N``: the learned segmenter's figures on N fresh renders of the training
settings (``--render-config``, ``--render-cell``, a seed never trained on) beside the real ones,
to tell what it has not learned from what does not carry over to the sensor.

    python benchmarks/segmentation_real.py --data ../shared/data/ycbv \\
        --weights out/ycbv-seg/train/centervote-depth.pt --json out/segmentation_real.json
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from segmentation import _overlay, _score_results  # benchmarks/segmentation.py, beside this file

from _data import YCBV as DEFAULT_DATA  # noqa: E402


def _stats(v: list[float]) -> dict[str, float]:
    a = np.asarray(v, float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))} if a.size else {}


def _pose_summary(errs: list[float], diams: list[float], names: list[str], lib) -> dict:
    from cellpose6d.eval.metrics import auc, recall_at

    e, d, o = np.asarray(errs, float), np.asarray(diams, float), np.asarray(names)
    return {"parts": int(e.size), "add(s)_0.1d": 100 * recall_at(e, d, 0.1), "add(s)_auc": 100 * auc(e),
            "per_object": {n: {"n": int((o == n).sum()), "metric": "ADD-S" if lib[n].adds_symmetric else "ADD",
                               "add(s)_0.1d": 100 * recall_at(e[o == n], d[o == n], 0.1)}
                           for n in sorted(set(names))}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="BOP dataset dir (models/ and the split)")
    ap.add_argument("--split", default="test", help="split folder of --data with GT and visible masks")
    ap.add_argument("--objects", default=None, help="object library (default: DATA/models)")
    ap.add_argument("--segmenter", default="centervote-depth", help="learned segmenter ('' = baselines only)")
    ap.add_argument("--weights", default=None, help="weights of --segmenter (trained on the library's objects)")
    ap.add_argument("--params", default="{}", help="extra --segmenter parameters (JSON)")
    ap.add_argument("--baselines", default="classical", help="comma-separated segmenters beside it ('' = none)")
    ap.add_argument("--max-frames", type=int, default=40, help="0 = all")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--pose-rows", default="gt,learned,baselines",
                    help="mask sources of the pose part: gt, learned, baselines ('' = skip the pose part)")
    ap.add_argument("--fpfh", default="{}", help="fpfh estimator parameters (JSON)")
    ap.add_argument("--refiner", default="icp-p2l")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--overlay", type=Path, default=None,
                    help="PNG: GT | the first two segmenters' masks, one row per --overlay-frames index")
    ap.add_argument("--overlay-frames", default="0,10,20,30")
    ap.add_argument("--render-frames", type=int, default=0,
                    help="also score the learned segmenter on N fresh renders (--render-config, --render-cell)")
    ap.add_argument("--render-config", default=None, help="synth YAML read on top of SynthConfig.randomised()")
    ap.add_argument("--render-cell", default=None, help="cell YAML of the renders (default: the built-in cell)")
    ap.add_argument("--render-seed", type=int, default=9000, help="seed of the renders (never trained on)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    command = "python benchmarks/segmentation_real.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    print(f"command: {command}")
    torch.set_num_threads(a.threads)

    from tqdm import tqdm

    from cellpose6d import Pipeline
    from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
    from cellpose6d.data.bop import BopDataset, gt_instances
    from cellpose6d.errors import ConfigError
    from cellpose6d.eval.segmentation import SegCounts, match_frame
    from cellpose6d.objects.library import load_library
    from cellpose6d.registry import create
    from cellpose6d.train.segmenter import gt_masks

    lib = load_library(a.objects or str(a.data / "models"), with_grasps=False)
    idn = {int(m.obj_id): m.name for m in lib}
    ds = BopDataset(a.data / a.split)
    n = len(ds) if not a.max_frames else min(a.max_frames, len(ds))
    samples = [ds[i] for i in range(n)]
    learned = {"weights": a.weights} if a.weights else {}
    if a.segmenter.startswith("centervote") and not a.weights:
        raise ConfigError(f"--segmenter {a.segmenter} needs --weights trained on the objects of {a.data / 'models'}")
    seg_stages, roles = {}, {}
    if a.segmenter:
        seg_stages[a.segmenter] = StageConfig(a.segmenter, learned | json.loads(a.params) | {"threads": a.threads})
        roles[a.segmenter] = "learned"
    for b in (x for x in a.baselines.split(",") if x):
        seg_stages[b], roles[b] = StageConfig(b), "baselines"
    out: dict = {"command": command, "data": str(a.data / a.split), "frames": n, "min_visib": a.min_visib,
                 "segmentation": {}, "pose": {}}

    # -- part 1: segmentation ------------------------------------------------------------------
    preds: dict[str, list] = {}
    for name, st in seg_stages.items():
        seg = create("segmenter", st.name, **st.params)
        seg.segment(samples[0].frame, lib, None)  # warm-up (network load, first-call allocations)
        tot, cpu, preds[name] = SegCounts(), [], []
        for s in tqdm(samples, desc=f"segment {name}", unit="frame"):
            t0, c0 = time.perf_counter(), time.process_time()
            pred = seg.segment(s.frame, lib, None)
            ms, cms = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
            cpu.append(cms)
            preds[name].append(pred)
            tot.add(match_frame(pred, gt_masks(s, idn), min_visib=a.min_visib, ms=ms))
        r = tot.summary() | {"cpu_ms": _stats(cpu), "class_agnostic": all(not p.obj_ids for f in preds[name] for p in f)}
        r["per_object"] = {k: {"required": v[0], "matched": v[1], "class_correct": v[2]}
                           for k, v in sorted(tot.per_object.items())}
        out["segmentation"][name] = r

    if a.render_frames and a.segmenter:
        from cellpose6d.cell import Cell
        from cellpose6d.data.synth.cli import add_arguments, build_config
        from cellpose6d.data.synth.generator import iter_synth_frames

        sp = argparse.ArgumentParser()
        add_arguments(sp)
        rcfg = build_config(sp.parse_args(["--frames", "1", "--out", "-", "--randomised"]
                                          + (["--config", a.render_config] if a.render_config else [])))
        rcell = Cell.from_yaml(a.render_cell) if a.render_cell else None
        st = seg_stages[a.segmenter]
        seg, tot = create("segmenter", st.name, **st.params), SegCounts()
        for s in tqdm(iter_synth_frames(lib, a.render_frames, seed=a.render_seed, config=rcfg, cell=rcell),
                      total=a.render_frames, desc="renders", unit="frame"):
            tot.add(match_frame(seg.segment(s.frame, lib, None), gt_masks(s, idn), min_visib=a.min_visib))
        out["renders"] = tot.summary() | {"frames": a.render_frames, "seed": a.render_seed,
                                          "config": a.render_config, "cell": a.render_cell}
        r = out["renders"]
        print(f"{a.segmenter} on {a.render_frames} renders (seed {a.render_seed}): {r['n_required']} parts, recall "
              f"{r['recall']:.3f} precision {r['precision']:.3f} class {r['class_accuracy']:.3f} mIoU {r['mean_iou']:.3f}")

    print(f"\n{out['data']}: {n} frames, parts with visib_fract >= {a.min_visib} required, mask IoU >= 0.5")
    print(f"{'segmenter':<20} {'parts':>5} {'preds':>5} {'recall':>6} {'prec.':>6} {'class':>6} {'mIoU':>6} "
          f"{'AP':>6} {'AP50 a':>6} {'ms med':>7} {'p95':>6} {'CPU med':>7} {'p95':>6}")
    for k, r in out["segmentation"].items():
        cls, ap = ("-", "-") if r["class_agnostic"] else (f"{r['class_accuracy']:.3f}", f"{r['ap']:.3f}")
        print(f"{k:<20} {r['n_required']:5d} {r['n_pred']:5d} {r['recall']:6.3f} {r['precision']:6.3f} {cls:>6} "
              f"{r['mean_iou']:6.3f} {ap:>6} {r['ap50_agnostic']:6.3f} {r['ms_median']:7.1f} {r['ms_p95']:6.1f} "
              f"{r['cpu_ms']['median']:7.1f} {r['cpu_ms']['p95']:6.1f}")
    for k, r in out["segmentation"].items():
        print(f"matched / required per object, {k}: "
              + " ".join(f"{o} {v['matched']}/{v['required']}" for o, v in r["per_object"].items()))

    if a.overlay:
        import cv2

        names = list(seg_stages)[:2]
        rows = []
        for i in (int(x) for x in a.overlay_frames.split(",") if x and int(x) < n):
            s, g = samples[i], gt_masks(samples[i], idn)
            rgb = s.frame.rgb if s.frame.rgb is not None else np.zeros(s.frame.shape + (3,), np.uint8)
            tiles = [_overlay(rgb, [x.mask for x in g if x.visib_fract >= a.min_visib],
                              [x.obj_name for x in g if x.visib_fract >= a.min_visib])]
            for nm in names:
                tiles.append(_overlay(rgb, [p.mask for p in preds[nm][i]],
                                      [f"{p.obj_ids[0]} {p.obj_probs[0]:.2f}" if p.obj_ids else "" for p in preds[nm][i]]))
            rows.append(np.concatenate(tiles, axis=1))
        a.overlay.parent.mkdir(parents=True, exist_ok=True)
        small = [cv2.resize(r, (r.shape[1] // 2, r.shape[0] // 2), interpolation=cv2.INTER_AREA) for r in rows]
        cv2.imwrite(str(a.overlay), np.concatenate(small, axis=0)[..., ::-1])
        print(f"wrote {a.overlay}: GT (visib >= {a.min_visib}) | " + " | ".join(names))

    # -- part 2: pose accuracy with each mask source ------------------------------------------
    wanted = [x for x in a.pose_rows.split(",") if x]
    sources: dict[str, StageConfig] = {}
    if "gt" in wanted:
        sources["gt masks"] = StageConfig("gt")
    for name, st in seg_stages.items():
        if roles[name] in wanted:
            sources[f"{name} masks"] = st
    fpfh_kw = json.loads(a.fpfh)
    for label, st in sources.items():
        cfg = PipelineConfig(segmenter=st, estimator=StageConfig("fpfh", fpfh_kw), refiner=StageConfig(a.refiner),
                             fallback_estimator=None, fallback_max_violation=None,
                             collision=CollisionConfig(enabled=False), grasps=GraspConfig(enabled=False),
                             num_threads=a.threads)
        pipe = Pipeline(lib, None, cfg)
        errs, diams, onames, wall, cpu, n_res = [], [], [], [], [], 0
        for s in tqdm(samples, desc=f"pose {label}", unit="frame"):
            insts, _ = gt_instances(s, lib, a.min_visib)
            t0, c0 = time.perf_counter(), time.process_time()
            res = pipe(s.frame, instances=insts if st.name == "gt" else None)
            wall.append((time.perf_counter() - t0) * 1e3), cpu.append((time.process_time() - c0) * 1e3)
            n_res += len(res)
            e, d, o = _score_results(res, s.gt, lib, a.min_visib)
            errs += e; diams += d; onames += o
        out["pose"][label] = _pose_summary(errs, diams, onames, lib) | {
            "results": n_res, "frame_ms": _stats(wall), "frame_cpu_ms": _stats(cpu)}
    if out["pose"]:
        print(f"\npose: fpfh {fpfh_kw or '(defaults)'} + {a.refiner}, depth verifier picks per instance; "
              "collision, grasps off")
        print(f"{'masks':<24} {'parts':>5} {'results':>7} {'ADD(-S)@0.1d':>12} {'ADD(S) AUC':>10} "
              f"{'frame ms med':>12} {'CPU med':>8}")
        for k, r in out["pose"].items():
            print(f"{k:<24} {r['parts']:5d} {r['results']:7d} {r['add(s)_0.1d']:12.1f} {r['add(s)_auc']:10.1f} "
                  f"{r['frame_ms']['median']:12.0f} {r['frame_cpu_ms']['median']:8.0f}")
        for k, r in out["pose"].items():
            print(f"ADD(-S)@0.1d per object, {k}: "
                  + " ".join(f"{o} {v['add(s)_0.1d']:.0f}% (n={v['n']})" for o, v in r["per_object"].items()))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1, default=float) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
