"""Colour-edge verification (cellpose6d/verify/edges.py) on generated frames with randomised looks.

Part 1, flips: for every GT instance (visib_fract >= --min-visib) of a built-in part that has
plausible half-turn flips (estimate/hypotheses.py), the GT pose and each flip of it are
refined by the product refiner (as the pipeline's second opinion does) and depth-verified
with the GT mask; a hypothesis is wrong when its ADD(-S) to GT exceeds 0.1 d or it is more
than 30 deg from every declared-symmetric equivalent of the GT pose (turned round). Counted: the
instances with a wrong hypothesis among them, and how often a wrong one is chosen by depth
only and by depth + colour edges (``DepthVerifier.choose_best``) for each edge weight and
margin.

Part 2, pipeline: the product default (GT masks, collision and grasps off) on the same
kind of frames, ADD(-S)@0.1d and the parts turned round with the edge term off and at
--weight / --margin (and the first of --variants). Then, offline, every chosen pose and its plausible flips (refined,
depth-verified) are offered as contenders, chosen by depth only and with the edge term:
what offering the flips for every part would change.

Part 3, flip challenge (``--challenge-frames``): the product default with
``flip_challenge`` off and on (the pipeline itself offers every chosen pose its flips),
frame by frame on the same frames (both Pipelines warmed up first): ADD(-S)@0.1d, turned
round, wrong, ms per frame and the flips stage's ms per frame. Then, offline on the
poses with the option off, cheaper variants: the flips refined at reduced ICP budgets
(``--challenge-iterations``: iterations per scale of ``icp-multiscale``), only the flip that
verifies best unrefined, and only flips whose unrefined depth score is within 0.3 of the
chosen pose's (wrong parts, flips refined, refine ms per frame).

    python benchmarks/edge_verify.py --frames 30 --seed 4242 --pipeline-frames 20 --pipeline-seed 4343
    python benchmarks/edge_verify.py --frames 0 --challenge-frames 20 --pipeline-seed 4343
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np


def _err(m, T, T_gt) -> float:
    from cellpose6d.eval.metrics import add_or_adds

    return add_or_adds(T[:3, :3], T[:3, 3], T_gt[:3, :3], T_gt[:3, 3], m.points, m.adds_symmetric)


def _flipped(m, T, T_gt) -> bool:
    """More than 30 deg from every declared-symmetric equivalent of the GT pose: turned round.
    ADD-S does not see this for the parts scored with it (a housing pocket-down lies close
    to its pocket-up surface)."""
    from cellpose6d.geometry.symmetry import symmetric_pose_distance

    return symmetric_pose_distance(T, T_gt, m)[0] > np.radians(30.0)


def _wrong(m, T, T_gt) -> bool:
    return bool(_flipped(m, T, T_gt) or _err(m, T, T_gt) > 0.1 * m.diameter)


def flips_part(args, lib) -> dict:
    from cellpose6d import registry
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.estimate.hypotheses import plausible_flips
    from cellpose6d.types import Hypothesis
    from cellpose6d.verify.depth import DepthVerifier
    from cellpose6d.verify.edges import pose_edge_score

    refiner = registry.create("refiner", args.refiner)
    depth_v = DepthVerifier()
    rows = []  # per instance: part, [(depth score, edge score, wrong)]
    edge_ms: dict[int, list[float]] = {}
    for s in iter_synth_frames(lib, args.frames, seed=args.seed, config=SynthConfig.randomised(), progress=True):
        insts, gts = gt_instances(s, lib, args.min_visib)
        hyps = []
        for inst, g in zip(insts, gts):
            m = lib[g.obj_id]
            flips = plausible_flips(m)
            if not flips:
                continue
            hyps.append(Hypothesis(m.name, g.T_cam_obj, 1.0, inst.instance_id, extras={"label": "gt"}))
            hyps += [Hypothesis(m.name, g.T_cam_obj @ F, 1.0, inst.instance_id, extras={"label": lab})
                     for lab, F in flips]
        if not hyps:
            continue
        hyps = refiner.refine(s.frame, insts, hyps, lib)
        scores = depth_v.verify(s.frame, insts, hyps, lib)
        masks = {i.instance_id: i.mask for i in insts}
        gt_by = {g.gt_index: g for g in gts}
        per: dict[int, dict] = {}
        for h, vs in zip(hyps, scores):
            m = lib[h.obj_id]
            e = []
            for v, kw in enumerate(args.variants):
                t0 = time.perf_counter()
                e.append(pose_edge_score(s.frame.rgb, s.frame.intrinsics, m.mesh, h.T_cam_obj, masks[h.instance_id],
                                         **kw))
                edge_ms.setdefault(v, []).append((time.perf_counter() - t0) * 1e3)
            wrong = _wrong(m, h.T_cam_obj, gt_by[h.instance_id].T_cam_obj)
            per.setdefault(h.instance_id, {"part": m.name, "frame": f"{s.scene_id}/{s.im_id}", "hyps": []})
            per[h.instance_id]["hyps"].append((float(vs.score), e, wrong, h.extras["label"]))
        rows += list(per.values())
    return {"rows": rows, "edge_ms": edge_ms}


def decide(hyps: list[tuple[float, list[float], bool, str]], weight: float, margin: float, variant: int) -> bool:
    """Whether the rule of DepthVerifier.choose_best picks a wrong hypothesis (first wins ties)."""
    best = max(h[0] for h in hyps)
    close = [h for h in hyps if h[0] >= best - margin]
    if weight <= 0 or len(close) < 2:
        return max(hyps, key=lambda h: h[0])[2]
    return max(close, key=lambda h: (1 - weight) * h[0] + weight * h[1][variant])[2]


def flip_table(rows: list[dict], weights: list[float], margins: list[float], n_variants: int) -> dict:
    contested = [r for r in rows if any(h[2] for h in r["hyps"]) and not all(h[2] for h in r["hyps"])]
    out = {"instances": len(rows), "with_wrong_and_right": len(contested), "rules": []}
    parts = sorted({r["part"] for r in contested})
    for v in range(n_variants):
        for w in [0.0] + weights:
            if w == 0 and v > 0:
                continue
            for mg in ([0.0] if w == 0 else margins):
                wins = {p: sum(decide(r["hyps"], w, mg, v) for r in contested if r["part"] == p) for p in parts}
                out["rules"].append({"variant": v, "weight": w, "margin": mg, "wrong_wins": sum(wins.values()),
                                     "per_part": wins})
    out["n_per_part"] = {p: sum(r["part"] == p for r in contested) for p in parts}
    return out


def _record(m, T, T_gt) -> dict:
    return {"part": m.name, "ok": bool(_err(m, T, T_gt) < 0.1 * m.diameter), "turned": bool(_flipped(m, T, T_gt))}


def _summary(recs: list[dict]) -> dict:
    parts = sorted({r["part"] for r in recs})
    return {"instances": len(recs), "add(s)_0.1d": sum(r["ok"] for r in recs) / max(len(recs), 1),
            "turned_round": sum(r["turned"] for r in recs),
            "wrong": sum(r["turned"] or not r["ok"] for r in recs),
            "turned_round_per_part": {p: sum(r["turned"] for r in recs if r["part"] == p) for p in parts}}


def _offer_flips(args, pipe, lib, frame, insts, results, gt_by) -> list[dict]:
    """Rows as in flips_part for each result's pose and its plausible flips (the flips refined by
    the pipeline's refiner), all depth-verified and edge-scored."""
    from cellpose6d.estimate.hypotheses import plausible_flips
    from cellpose6d.types import Hypothesis
    from cellpose6d.verify.edges import pose_edge_score

    hyps, flips = [], []
    for r in results:
        hyps.append(Hypothesis(r.obj_id, r.T_cam_obj, r.score, r.instance_id, extras={"label": "chosen"}))
        flips += [Hypothesis(r.obj_id, r.T_cam_obj @ F, r.score, r.instance_id, extras={"label": lab})
                  for lab, F in plausible_flips(lib[r.obj_id])]
    hyps += pipe.refiner.refine(frame, insts, flips, lib) if flips else []
    scores = pipe.verifier.verify(frame, insts, hyps, lib)
    masks = {i.instance_id: i.mask for i in insts}
    per: dict[int, dict] = {}
    for h, vs in zip(hyps, scores):
        m = lib[h.obj_id]
        e = [pose_edge_score(frame.rgb, frame.intrinsics, m.mesh, h.T_cam_obj, masks[h.instance_id], **kw)
             for kw in args.variants]
        per.setdefault(h.instance_id, {"part": m.name, "hyps": []})["hyps"].append(
            (float(vs.score), e, _wrong(m, h.T_cam_obj, gt_by[h.instance_id].T_cam_obj), h.extras["label"]))
    return list(per.values())


def pipeline_part(args, lib) -> dict:
    import torch

    from cellpose6d import Pipeline
    from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig, VerifyConfig
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames

    torch.set_num_threads(args.threads)
    samples = list(iter_synth_frames(lib, args.pipeline_frames, seed=args.pipeline_seed,
                                     config=SynthConfig.randomised(), progress=True))
    out, recs, offered = {}, {}, []
    for w in (0.0, args.weight):
        base = PipelineConfig.classical() if args.config == "classical" else PipelineConfig()
        cfg = base.replace(segmenter=StageConfig("gt"), collision=CollisionConfig(enabled=False),
                           grasps=GraspConfig(enabled=False), num_threads=args.threads,
                           verify=VerifyConfig(params={"edge_weight": w, "edge_margin": args.margin,
                                                       "edge_tau_px": float(args.variants[0]["tau_px"]),
                                                       "edge_search_px": int(args.variants[0]["search_px"])}))
        name = f"edge_weight {w:g}"
        recs[name], ms, n_edge = [], [], 0
        with Pipeline(lib, None, cfg) as pipe:
            for s in samples:
                insts, gts = gt_instances(s, lib, args.min_visib)
                if not insts:
                    continue
                t0 = time.perf_counter()
                results = pipe(s.frame, instances=insts)
                ms.append((time.perf_counter() - t0) * 1e3)
                res = {r.instance_id: r for r in results}
                for g in gts:
                    r = res[g.gt_index]
                    recs[name].append(_record(lib[g.obj_id], r.T_cam_obj, g.T_cam_obj))
                    n_edge += r.verification is not None and r.verification.edge is not None
                if w == 0.0:
                    offered += _offer_flips(args, pipe, lib, s.frame, insts, results, {g.gt_index: g for g in gts})
        out[name] = {**_summary(recs[name]), "edge_scored_chosen": n_edge,
                     "ms_per_frame_median": float(np.median(ms)), "ms_per_frame_p95": float(np.percentile(ms, 95))}
    # offline: the product default's poses with their flips offered, decided by each rule
    out["flips_offered"] = flip_table(offered, args.weights, args.margins, len(args.variants))
    out["flips_offered"]["wrong_chosen"] = [
        {**rule, "wrong_chosen": sum(decide(r["hyps"], rule["weight"], rule["margin"], rule["variant"])
                                     for r in offered)}
        for rule in out["flips_offered"]["rules"]]
    a, b = (recs[f"edge_weight {w:g}"] for w in (0.0, args.weight))
    out["instances_changed"] = sum(x != y for x, y in zip(a, b))
    return out


def _challenge_rows(pipe, refiners: dict, lib, frame, insts, results, gt_by, ms: dict) -> list[dict]:
    """Per chosen pose: its depth score and whether it is wrong; with plausible flips, their
    unrefined depth scores and (depth score, wrong) after each of ``refiners`` (refine time
    added to ``ms`` under the refiner's key)."""
    from cellpose6d.estimate.hypotheses import plausible_flips
    from cellpose6d.types import Hypothesis

    rows = []
    for r in results:
        m, T_gt = lib[r.obj_id], gt_by[r.instance_id].T_cam_obj
        row = {"s0": r.score, "w0": _wrong(m, r.T_cam_obj, T_gt)}
        flips = [Hypothesis(r.obj_id, r.T_cam_obj @ F, r.score, r.instance_id) for _, F in plausible_flips(m)]
        if flips:
            row["raw"] = [v.score for v in pipe.verifier.verify(frame, insts, flips, lib)]
            for key, ref in refiners.items():
                t0 = time.perf_counter()
                hs = ref.refine(frame, insts, flips, lib)
                ms[key] = ms.get(key, 0.0) + (time.perf_counter() - t0) * 1e3
                row[key] = [(v.score, _wrong(m, h.T_cam_obj, T_gt))
                            for h, v in zip(hs, pipe.verifier.verify(frame, insts, hs, lib))]
        rows.append(row)
    return rows


def _challenge_wrong(rows: list[dict], key: str, pick) -> tuple[int, int]:
    """(wrong parts, flips refined) when ``pick(row)`` gives the indices of the flips refined
    (by refiner ``key``) and the best depth score wins (the chosen pose on ties)."""
    wrong = n = 0
    for r in rows:
        best = (r["s0"], r["w0"])
        for i in (pick(r) if "raw" in r else []):
            n += 1
            if r[key][i][0] > best[0]:
                best = r[key][i]
        wrong += best[1]
    return wrong, n


def challenge_part(args, lib) -> dict:
    import torch

    from cellpose6d import Pipeline
    from cellpose6d.config import CollisionConfig, GraspConfig, PipelineConfig, StageConfig
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames

    torch.set_num_threads(args.threads)
    samples = list(iter_synth_frames(lib, args.challenge_frames, seed=args.pipeline_seed,
                                     config=SynthConfig.randomised(), progress=True))
    base = PipelineConfig.classical() if args.config == "classical" else PipelineConfig()
    base = base.replace(segmenter=StageConfig("gt"), collision=CollisionConfig(enabled=False),
                        grasps=GraspConfig(enabled=False), num_threads=args.threads)
    names = {False: "flip_challenge off", True: "flip_challenge on"}
    pipes = {on: Pipeline(lib, None, base.replace(flip_challenge=on), warmup=True) for on in names}
    recs: dict[bool, list] = {on: [] for on in names}
    ms: dict[bool, list] = {on: [] for on in names}
    flips_ms: list[float] = []
    refiners = {"full": pipes[False].refiner}
    for n in args.challenge_iterations:  # icp-multiscale's budget per scale, reduced
        ref = copy.copy(pipes[False].refiner)
        ref.iterations_per_scale = [n] * len(ref.scales)
        refiners[f"{n} per scale"] = ref
    rows, refine_ms = [], {}
    for s in samples:
        insts, gts = gt_instances(s, lib, args.min_visib)
        if not insts:
            continue
        for on, pipe in pipes.items():  # interleaved: both see the same machine load
            t0 = time.perf_counter()
            res = {r.instance_id: r for r in pipe(s.frame, instances=insts)}
            ms[on].append((time.perf_counter() - t0) * 1e3)
            recs[on] += [_record(lib[g.obj_id], res[g.gt_index].T_cam_obj, g.T_cam_obj) for g in gts]
            if on:
                flips_ms.append(pipe.last_timings_ms.get("flips", 0.0))
            else:
                rows += _challenge_rows(pipe, refiners, lib, s.frame, insts, list(res.values()),
                                        {g.gt_index: g for g in gts}, refine_ms)
    out = {names[on]: {**_summary(recs[on]), "ms_per_frame_median": float(np.median(ms[on])),
                       "ms_per_frame_p95": float(np.percentile(ms[on], 95))} for on in names}
    out[names[True]]["flips_ms_per_frame_median"] = float(np.median(flips_ms))
    out["frame_time_ratio_median"] = float(np.median(np.array(ms[True]) / np.array(ms[False])))
    out["instances_changed"] = sum(a != b for a, b in zip(recs[False], recs[True]))
    every = lambda r: range(len(r["raw"]))  # noqa: E731
    variants = {f"every flip, {k}": (k, every) for k in refiners}
    variants["best unrefined flip, full"] = ("full", lambda r: [int(np.argmax(r["raw"]))])
    variants["unrefined within 0.3, full"] = ("full", lambda r: [i for i, a in enumerate(r["raw"])
                                                                 if a >= r["s0"] - 0.3])
    out["offline_variants"] = {name: dict(zip(("wrong", "flips_refined"), _challenge_wrong(rows, k, pick)),
                                          refine_ms_per_frame_all_flips=refine_ms[k] / len(ms[False]))
                               for name, (k, pick) in variants.items()}
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--min-visib", type=float, default=0.5)
    ap.add_argument("--refiner", default="icp-multiscale")
    ap.add_argument("--weights", type=float, nargs="*", default=[0.25, 0.5, 0.75])
    ap.add_argument("--margins", type=float, nargs="*", default=[0.02, 0.05, 0.1, 0.2])
    ap.add_argument("--variants", type=json.loads, default=[{"tau_px": 4.0, "search_px": 6}],
                    help='JSON list of pose_edge_score settings to compare, e.g. \'[{"tau_px": 4, "search_px": 0}]\'')
    ap.add_argument("--pipeline-frames", type=int, default=0)
    ap.add_argument("--pipeline-seed", type=int, default=4343)
    ap.add_argument("--challenge-frames", type=int, default=0,
                    help="part 3: frames (seed --pipeline-seed) for flip_challenge off vs on")
    ap.add_argument("--challenge-iterations", type=int, nargs="*", default=[5, 3],
                    help="part 3: reduced icp-multiscale iterations per scale to compare offline")
    ap.add_argument("--weight", type=float, default=0.5, help="edge_weight of the pipeline comparison")
    ap.add_argument("--margin", type=float, default=0.1, help="edge_margin of the pipeline comparison")
    ap.add_argument("--config", choices=["default", "classical"], default="default",
                    help="the product default or the network-free pipeline (FPFH offers flips itself)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from cellpose6d.objects.library import load_library

    lib = load_library("builtin", with_grasps=False)
    print(f"command: python {' '.join(sys.argv)}")
    res: dict = {"args": vars(args)}
    if args.frames > 0:
        fp = flips_part(args, lib)
        tab = flip_table(fp["rows"], args.weights, args.margins, len(args.variants))
        res["flips"] = tab
        print(f"\nflips: {tab['instances']} instances with flips, {tab['with_wrong_and_right']} with both a right and "
              f"a wrong refined hypothesis")
        tab["edge_ms"] = {}
        for v, t in fp["edge_ms"].items():
            tab["edge_ms"][json.dumps(args.variants[v])] = {"median": float(np.median(t)),
                                                            "p95": float(np.percentile(t, 95))}
            print(f"edge score {json.dumps(args.variants[v])}: {np.median(t):.1f} ms median, "
                  f"p95 {np.percentile(t, 95):.1f} ms per hypothesis")
        print("per part: " + ", ".join(f"{p} {k}" for p, k in tab["n_per_part"].items()))
        print(f"{'edge settings':28s} {'weight':>6s} {'margin':>6s} {'wrong wins':>10s}  per part")
        for r in tab["rules"]:
            kw = json.dumps(args.variants[r["variant"]]) if r["weight"] > 0 else "depth only"
            print(f"{kw:28s} {r['weight']:6.2f} {r['margin']:6.2f} {r['wrong_wins']:10d}  "
                  + ", ".join(f"{p} {k}" for p, k in r["per_part"].items()))
        res["flip_rows"] = fp["rows"]
    if args.pipeline_frames > 0:
        pp = pipeline_part(args, lib)
        res["pipeline"] = pp
        print(f"\npipeline ({args.config}, GT masks, seed {args.pipeline_seed}, {args.pipeline_frames} frames):")
        for k, v in pp.items():
            if k != "flips_offered":
                print(f"  {k}: {v}")
        fo = pp["flips_offered"]
        print(f"  flips offered to its {fo['instances']} poses ({fo['with_wrong_and_right']} with a right and a wrong "
              f"contender): wrong chosen of all / of the contested")
        for r in fo["wrong_chosen"]:
            kw = json.dumps(args.variants[r["variant"]]) if r["weight"] > 0 else "depth only"
            print(f"  {kw:28s} w {r['weight']:.2f} margin {r['margin']:.2f}: {r['wrong_chosen']} / {r['wrong_wins']}  "
                  + ", ".join(f"{p} {k}" for p, k in r["per_part"].items()))
    if args.challenge_frames > 0:
        cp_ = challenge_part(args, lib)
        res["challenge"] = cp_
        print(f"\nflip challenge ({args.config}, GT masks, seed {args.pipeline_seed}, {args.challenge_frames} frames):")
        for k, v in cp_.items():
            print(f"  {k}: {v}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
