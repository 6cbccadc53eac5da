"""Depth-verifier calibration per sensor model (cellpose6d.eval.verify_calibration), and the
calibrations checked on frames they were not fitted on.

Generated frames (built-in parts, ``SynthConfig(sensor=S)``, GT masks, ``fpfh`` + ``icp-p2l``
hypotheses): for each sensor model, calibrate on ``--frames`` frames of seed ``--seed`` and
check on as many frames of seed ``--test-seed`` (neither trained on). Real frames (the BOP
dataset at ``--data``, checking only): the default (0.75, default tolerances), the ``kinect``
model's calibration from generated frames, and a per-cell calibration fitted on one scene's
frames and checked on the other's (what a user does on their own cell, both ways round).

    python benchmarks/verify_calibration.py [--frames 15] [--sensors basic,kinect,stereo,tof]
        [--data ../shared/data/ycbv] [--max-fpr 0.01] [--json docs/figures/verify_calibration.json]

Writes the JSON, a PNG of the ROCs next to it and each sensor model's ``verify.yaml`` snippet
under ``--out``.

A pipeline configuration's own hypotheses at the frame counts a stated false-positive rate
needs (>= 299 wrong ones for 1 % at 95 %), in two steps so that the long part can be stopped
and resumed from what it saved:

    python benchmarks/verify_calibration.py --collect STORE --config product --masks auto --choose \
        --frames 240 --seed 8100 --test-seed 8200 --look both --sensor mixed
    python benchmarks/verify_calibration.py --report STORE [STORE ...] --json OUT.json

``--collect`` generates the calibration frames (seed, and seed + 1 for the held-out look of
``--look both``) and as many check frames (test seed, test seed + 1) alternately, runs the
config's segmenter (``--masks auto``) or the GT masks, estimator, refiner and with ``--choose``
its choice, and saves every 10 frames' labelled hypotheses under ``STORE/cal`` and
``STORE/check`` (a rerun skips the saved chunks). ``--report`` calibrates on the ``cal`` frames
and checks on the ``check`` frames: the default 0.75, the threshold alone calibrated (the
config's tolerances) and tolerances + threshold calibrated; JSON and one ROC panel per store.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from cellpose6d.config import VerifyTolerances
from cellpose6d.data.bop import BopDataset
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.eval import verify_calibration as V
from cellpose6d.eval.plots import _plt, _save
from cellpose6d.objects.library import load_library

from _data import YCBV as DEFAULT_DATA  # noqa: E402


def _strip(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.startswith("_")}


def _panel(ax, curves: dict, title: str) -> None:
    V.plot_roc(ax, curves, lw=1.2, ms=5, annotate=False)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6, loc="lower right")


CHUNK = 10  # frames per saved chunk


def collect_store(a: argparse.Namespace) -> int:
    """``--collect``: the calibration and check frames' records, saved chunk by chunk."""
    import torch

    torch.set_num_threads(1)
    store = a.collect
    lib = load_library("builtin", with_grasps=False)
    cfg = V.pipeline_config(a.config)
    pipe = V.hypothesis_pipeline(lib, cfg, a.masks, a.choose)
    meta = {"command": "python benchmarks/verify_calibration.py " + " ".join(sys.argv[1:]), "config": a.config,
            "masks": a.masks, "choose": a.choose, "look": a.look, "sensor": a.sensor, "frames": a.frames,
            "seeds": {"cal": a.seed, "check": a.test_seed}, "pipeline": pipe.config.model_dump(mode="json")}
    store.mkdir(parents=True, exist_ok=True)
    (store / "meta.json").write_text(json.dumps(meta, indent=1))
    roles = {"cal": a.seed, "check": a.test_seed}
    gens = {r: V.synth_frames(lib, a.frames, sd, a.look, a.sensor) for r, sd in roles.items()}
    c0, w0 = time.process_time(), time.perf_counter()
    for start in range(0, a.frames, CHUNK):
        for role in roles:  # alternately, so that a stopped run leaves both sets of similar size
            path = store / role / f"chunk-{start:05d}.pkl.gz"
            n = min(CHUNK, a.frames - start)
            frames = [next(gens[role]) for _ in range(n)]
            if path.exists():
                continue
            recs = list(V.iter_records(frames, lib, pipe, a.min_visib, a.masks, a.choose))
            V.save_records(recs, path)
            ok, ok_s = V.labels(recs)
            print(f"{role} frames {start}-{start + n - 1}: {len(ok)} hypotheses, {int((~ok_s).sum())} ADD-S-wrong "
                  f"({time.process_time() - c0:.0f} s CPU, {time.perf_counter() - w0:.0f} s wall)", flush=True)
    return 0


def _look_of(rec) -> str:
    """The generated look of a record of ``--look both``: the held-out look's focal lengths
    are 740-800 px, the randomised look's 480-720 px."""
    return "heldout" if rec.frame.intrinsics.fx >= 740.0 else "randomised"


def _accepted_wrong(records, scores, chosen, t: float) -> list[dict]:
    """The ADD-S-wrong hypotheses scoring >= ``t``: frame, segment (index in the frame's
    segments or GT instances), object, kind, look, chosen, score, ADD-S / d."""
    _, ok_s = V.labels(records)
    rows, i = [], 0
    for r in records:
        for o, kd, es, d, k in zip(r.models(), r.kinds(), r.err_s, r.diam, r.inst_index):
            if not ok_s[i] and scores[i] >= t:
                rows.append({"frame": r.frame.frame_id, "segment": int(k), "object": str(o), "kind": str(kd),
                             "look": _look_of(r),
                             "chosen": bool(chosen[i]), "score": round(float(scores[i]), 3),
                             "adds_d": None if not np.isfinite(es) else round(float(es / d), 3)})
            i += 1
    return rows


def _counts_line(name: str, ev: dict) -> str:
    a = ev["adds"]
    return (f"{name}: t {ev['threshold']:.3f} ADD-S TPR {a['tpr']} FPR {a['fpr']} (95 % bound {a['fpr_upper_95']}); "
            f"ADD(-S) TPR {ev['add(s)']['tpr']} FPR {ev['add(s)']['fpr']}; chosen {ev.get('chosen_counts')}")


def report_stores(a: argparse.Namespace) -> int:
    """``--report``: calibrate on each store's ``cal`` records, check on its ``check`` records."""
    c0, w0 = time.process_time(), time.perf_counter()
    lib = load_library("builtin", with_grasps=False)
    out: dict = {"command": "python benchmarks/verify_calibration.py " + " ".join(sys.argv[1:]),
                 "max_fpr": a.max_fpr, "stores": {}}
    panels = []
    for store in a.report:
        meta = json.loads((store / "meta.json").read_text())
        cal = V.load_records(sorted((store / "cal").glob("chunk-*.pkl.gz")))
        chk = V.load_records(sorted((store / "check").glob("chunk-*.pkl.gz")))
        base = VerifyTolerances(**meta["pipeline"]["verify"]["tolerances"])
        res = V.calibrate(cal, lib, a.max_fpr, base)
        tol = VerifyTolerances(**res["tolerances"])
        sb = V.score_all(chk, lib, V._verifier(base))  # scored once per tolerances, thresholds applied below
        sc = V.score_all(chk, lib, V._verifier(tol))
        default = V.evaluate(chk, lib, base, V.DEFAULT_MIN_SCORE, sb)
        thr = V.evaluate(chk, lib, base, res["min_score_base_tolerances"], sb)
        bnd = V.evaluate(chk, lib, base, res["min_score_bound_base_tolerances"], sb)
        both = V.evaluate(chk, lib, tol, res["min_score"], sc)
        looks = np.concatenate([np.full(len(r.inst_index), _look_of(r)) for r in chk])
        by_look = {lk: {"frames": sum(_look_of(r) == lk for r in chk),
                        **{k: _strip(V.evaluate(chk, lib, base, t, sb, looks == lk))
                           for k, t in (("default", V.DEFAULT_MIN_SCORE),
                                        ("threshold_bound", res["min_score_bound_base_tolerances"]))}}
                   for lk in ("randomised", "heldout")}
        name = f"{meta['config']}, {meta['masks']} masks"
        out["stores"][str(store.name)] = {"meta": {k: v for k, v in meta.items() if k != "pipeline"},
                                          "pipeline": {k: meta["pipeline"][k] for k in
                                                       ("segmenter", "estimator", "refiner", "fallback_estimator",
                                                        "fallback_max_violation", "flip_challenge", "verify")},
                                          "check_frames": len(chk), "calibration": _strip(res),
                                          "check_default": _strip(default), "check_threshold_only": _strip(thr),
                                          "check_threshold_bound": _strip(bnd), "check_calibrated": _strip(both),
                                          "check_by_look": by_look,
                                          "check_default_accepted_wrong": _accepted_wrong(chk, sb[0], sb[1],
                                                                                          V.DEFAULT_MIN_SCORE)}
        for k, ev in (("default", default), ("threshold only", thr), ("threshold, bound", bnd),
                      ("calibrated", both)):
            print(f"{name} check, {_counts_line(k, ev)}")
        panels.append(({"calibration frames, 0.75": res["_curves"]["before"],
                        "check frames, 0.75": default["_curve"],
                        f"check frames, threshold (bound) {bnd['threshold']:.3f}": bnd["_curve"],
                        f"check frames, calibrated, {both['threshold']:.3f}": both["_curve"]},
                       f"{name}: {len(cal)} + {len(chk)} frames"))
    out["cpu_s"], out["wall_s"] = time.process_time() - c0, time.perf_counter() - w0
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 4.0), squeeze=False)
    for ax, (curves, title) in zip(axes[0], panels):
        _panel(ax, curves, title)
        ax.set_xlabel("FPR (ADD-S-wrong accepted, symlog)", fontsize=7)
    axes[0, 0].set_ylabel("TPR (ADD-S-correct accepted)", fontsize=7)
    png = _save(fig, a.json.with_suffix(".png"))
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {a.json}, {png} ({out['cpu_s']:.0f} s CPU, {out['wall_s']:.0f} s wall)")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--collect", type=Path, default=None, help="STORE: collect a config's records (doc)")
    ap.add_argument("--report", type=Path, nargs="+", default=None, help="STOREs to calibrate and check (doc)")
    ap.add_argument("--config", default="product", help="--collect: pipeline config name or YAML")
    ap.add_argument("--masks", default="auto", choices=V.MASKS)
    ap.add_argument("--choose", action="store_true")
    ap.add_argument("--look", default="both", choices=V.LOOKS)
    ap.add_argument("--sensor", default=None, help="--collect: mixed (default); else the per-sensor list below")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--seed", type=int, default=6100)
    ap.add_argument("--test-seed", type=int, default=6200)
    ap.add_argument("--sensors", default="basic,kinect,stereo,tof")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--max-real-frames", type=int, default=40)
    ap.add_argument("--max-fpr", type=float, default=V.DEFAULT_MAX_FPR)
    ap.add_argument("--json", type=Path, default=Path("out/verify_calibration.json"))
    ap.add_argument("--out", type=Path, default=Path("out/verify_calibration"))
    a = ap.parse_args(argv)
    if a.collect is not None:
        a.sensor = a.sensor or "mixed"
        return collect_store(a)
    if a.report is not None:
        return report_stores(a)
    cmd = "python benchmarks/verify_calibration.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print("command:", cmd)
    c0, w0 = time.process_time(), time.perf_counter()
    out: dict = {"command": cmd, "max_fpr": a.max_fpr, "sensors": {}, "real": {}}
    panels: list[tuple[dict, str]] = []

    lib = load_library("builtin", with_grasps=False)
    pipe = V.hypothesis_pipeline(lib)
    kinect = None
    for sensor in [s for s in a.sensors.split(",") if s]:
        cfg = SynthConfig(sensor=sensor)
        frames = lambda seed: iter_synth_frames(lib, a.frames, seed=seed, config=cfg)  # noqa: E731
        cal = V.calibrate(V.collect(frames(a.seed), lib, pipe), lib, a.max_fpr)
        V.write_outputs(cal, a.out / sensor, f"generated frames, sensor {sensor}, seed {a.seed}")
        tol = VerifyTolerances(**cal["tolerances"])
        test = V.collect(frames(a.test_seed), lib, pipe)
        before = V.evaluate(test, lib, VerifyTolerances(), V.DEFAULT_MIN_SCORE)
        after = V.evaluate(test, lib, tol, cal["min_score"])
        out["sensors"][sensor] = {"calibration": _strip(cal), "test_default": _strip(before),
                                  "test_calibrated": _strip(after)}
        panels.append(({"default, 0.75": before["_curve"],
                        f"{sensor} calibration, {cal['min_score']:.3f}": after["_curve"]},
                       f"generated {sensor}, held-out seed {a.test_seed}"))
        if sensor == "kinect":
            kinect = (tol, cal["min_score"])
        print(f"{sensor}: {json.dumps({k: out['sensors'][sensor][k] for k in ('test_default', 'test_calibrated')})}")

    if (a.data / "models").is_dir():
        rlib = load_library(str(a.data / "models"), with_grasps=False)
        ds = BopDataset(a.data / "test", load_rgb=False)
        n = min(a.max_real_frames, len(ds)) if a.max_real_frames else len(ds)
        recs = V.collect((ds[i] for i in range(n)), rlib, V.hypothesis_pipeline(rlib))
        ev = V.evaluate(recs, rlib, VerifyTolerances(), V.DEFAULT_MIN_SCORE)
        real = {"frames": len(recs), "default": _strip(ev)}
        curves = {"default, 0.75": ev["_curve"]}
        if kinect is not None:
            ev = V.evaluate(recs, rlib, *kinect)
            real["kinect_model_calibration"] = _strip(ev)
            curves[f"generated-kinect calibration, {kinect[1]:.3f}"] = ev["_curve"]
        scenes = sorted({r.scene_id for r in recs})
        real["per_cell"] = {}
        for sc in scenes:  # fit on the other scenes, check on this one
            fit = [r for r in recs if r.scene_id != sc]
            chk = [r for r in recs if r.scene_id == sc]
            if not fit or not chk:
                continue
            cal = V.calibrate(fit, rlib, a.max_fpr)
            tol = VerifyTolerances(**cal["tolerances"])
            real["per_cell"][f"check scene {sc}"] = {
                "calibration": _strip(cal),
                "check_default": _strip(V.evaluate(chk, rlib, VerifyTolerances(), V.DEFAULT_MIN_SCORE)),
                "check_calibrated": _strip(V.evaluate(chk, rlib, tol, cal["min_score"]))}
        full = V.calibrate(recs, rlib, a.max_fpr)  # all real frames: the snippet a user of this cell would get
        V.write_outputs(full, a.out / "real", f"{a.data.name} test")
        real["all_frames_calibration"] = _strip(full)
        curves[f"per-cell (all frames), {full['min_score']:.3f}"] = full["_curves"]["after"]
        panels.append((curves, f"real {a.data.name} frames ({len(recs)}), in-sample per-cell curve"))
        out["real"] = real
        print(f"real: {json.dumps({k: v for k, v in real.items() if k != 'per_cell'})[:2000]}")
        print(f"real per cell: {json.dumps(real['per_cell'])[:3000]}")

    out["cpu_s"], out["wall_s"] = time.process_time() - c0, time.perf_counter() - w0
    plt = _plt()
    cols = 3
    rows = int(np.ceil(len(panels) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 3.6 * rows), squeeze=False)
    for ax, (curves, title) in zip(axes.ravel(), panels):
        _panel(ax, curves, title)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("TPR (ADD-S-correct accepted)", fontsize=7)
    for ax in axes[-1, :]:
        ax.set_xlabel("FPR (ADD-S-wrong accepted, symlog)", fontsize=7)
    png = _save(fig, a.json.with_suffix(".png"))
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {a.json}, {png}, snippets under {a.out} ({out['cpu_s']:.0f} s CPU, {out['wall_s']:.0f} s wall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
