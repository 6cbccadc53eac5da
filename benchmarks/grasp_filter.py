"""Grasp filter vs ground truth on generated bin scenes.

Ground truth of a grasp: free when it passes width + approach cone and the gripper (same
boxes, same opening) touches nothing in the *full* ground-truth scene: bin + table boxes and
every dropped part's mesh at its true pose (hidden parts included), checked with exact fcl
queries (CollisionScene without an observation). The filter decides from the observation:
noisy depth (observed-surface BVH + camera-occluded space), the cell's static geometry and
the visible parts at their ground-truth poses (GT masks) - i.e. it is scored with perfect
poses, so the numbers isolate the collision model.

Reported:
- grasp level: precision / recall of "feasible" over all grasps of the evaluated parts;
- part level, grasp-ready decision (pose plausible + verification score >= min + >= 1
  feasible grasp): precision = among grasp-ready parts, the fraction whose *top-ranked*
  grasp, executed at the TCP the filter computed, touches nothing in the exact ground-truth
  scene (what the robot would do); also the looser "the part has some GT-free grasp"
  precision; recall = grasp-ready parts with a free top grasp / parts with a GT-free grasp;
- ``--pose-noise-*`` perturbs the observed poses (estimation error), ``--poses pipeline``
  judges the full pipeline's output: ``--config default|fast|classical`` and ``--masks gt|auto``
  (auto = the pipeline's own segmenter). A grasp-ready part succeeds when its top grasp at
  the returned TCP and opening touches nothing in the true scene *and* a true part of the
  reported class lies where it was reported (ADD(-S) < 0.1 d), i.e. the fingers close on it;
  ``--look randomised`` randomises the look (colours, lights, background; the cell's camera
  stays, since the pipeline checks frames against it); ``--flip-challenge on|off`` sets the
  config's ``flip_challenge``; grasp-ready parts more than 30 deg from every symmetric
  equivalent of their true part's pose (turned round, which ADD-S does not see) are counted;
- ``--distractors LOW HIGH`` drops that many objects outside the library into each pile
  (``SynthConfig.with_distractors``): they are obstacles of the true scene (a grasp touching one
  is not free) but no parts; pipeline mode counts the results whose part centre projects onto a
  seen distractor (reported on a foreign object) and the grasp-ready parts whose top grasp hits one;
- ms per part: verification and grasp filtering (scene build shared over the frame's parts),
  medians over the frames.

Usage::

    python benchmarks/grasp_filter.py --frames 100 --seed 7
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np
from tqdm import tqdm

from cellpose6d.config import VerifyConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=7, help="synth seed")
    ap.add_argument("--min-visib", type=float, default=0.1, help="parts less visible are not instances")
    ap.add_argument("--min-parts", type=int, default=3)
    ap.add_argument("--max-parts", type=int, default=8)
    ap.add_argument("--min-score", type=float, default=VerifyConfig().min_score,
                    help="verification score of grasp-ready (default: the product's)")
    ap.add_argument("--min-score-averaged", type=float, default=VerifyConfig().min_score_averaged,
                    help="pipeline mode: threshold of parts scored on averaged depth (default: the product's)")
    ap.add_argument("--scene-params", default="", help="JSON of CollisionScene keywords for the filter (GT-pose mode)")
    ap.add_argument("--pose-noise-mm", type=float, default=0.0,
                    help="perturb the observed poses (translation std per axis, mm) to mimic estimation error")
    ap.add_argument("--pose-noise-deg", type=float, default=0.0, help="rotation perturbation std (deg)")
    ap.add_argument("--safety-mm", type=float, default=2.0, help="filter's gripper safety margin (mm)")
    ap.add_argument("--poses", choices=["gt", "pipeline"], default="gt",
                    help="gt: the filter sees ground-truth poses; pipeline: the poses, scores and grasps of "
                         "cellpose6d.Pipeline (GT masks, default estimator/refiner) are judged")
    ap.add_argument("--config", choices=["default", "fast", "classical"], default="classical",
                    help="pipeline mode: the product default, PipelineConfig.fast or the network-free configuration")
    ap.add_argument("--masks", choices=["gt", "auto"], default="gt",
                    help="pipeline mode: ground-truth masks or the pipeline's own segmenter")
    ap.add_argument("--one-part", action="store_true", help="every pile of one library part (touching parts of "
                    "one class, SynthConfig.same_class_p = 1)")
    ap.add_argument("--seg-params", default="", help="--masks auto: centervote-rgbd with these parameters (JSON), "
                    "e.g. '{\"hole_bg\": 0}'")
    ap.add_argument("--seg-weights", default="", help="--masks auto: centervote-rgbd with these weights "
                    "instead of the product's segmenter")
    ap.add_argument("--look", choices=["default", "randomised", "heldout"], default="default",
                    help="the generator's default look, randomised looks, or the look "
                         "outside the training ranges (heldout_look_config() through the cell camera's intrinsics)")
    ap.add_argument("--verify-params", default="",
                    help="pipeline mode: JSON of DepthVerifier params set on top of the config's")
    ap.add_argument("--threads", type=int, default=1, help="pipeline mode: CPU threads")
    ap.add_argument("--flip-challenge", choices=["config", "on", "off"], default="config",
                    help="pipeline mode: the config's flip_challenge, or set it")
    ap.add_argument("--sweep", default="0.5,0.6,0.65,0.7,0.75,0.8,0.85",
                    help="pipeline mode: verification thresholds to report precision/recall at")
    ap.add_argument("--distractors", type=int, nargs=2, default=(0, 0), metavar=("LOW", "HIGH"),
                    help="objects outside the library per pile (obstacles of the true scene, not parts)")
    ap.add_argument("--json", default="", help="write the numbers here")
    args = ap.parse_args(argv)

    import torch  # noqa: F401  (keep thread use low on the shared machine)
    torch.set_num_threads(1)
    from cellpose6d.cell import default_cell
    from cellpose6d.collide.grasps import GraspFilter, grasp_ready_decision
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.objects.library import load_builtin
    from cellpose6d.types import Hypothesis
    from cellpose6d.verify.depth import DepthVerifier

    print("command:", " ".join([sys.executable, *sys.argv]))
    lib = load_builtin()
    by_id = {m.obj_id: m for m in lib}
    cell = default_cell()
    # GT poses need no pipeline, so no cell-camera intrinsics: the default look keeps the generator's camera
    cfg = (SynthConfig(min_parts=args.min_parts, max_parts=args.max_parts).with_distractors(tuple(args.distractors))
           if args.look == "default" else _synth_config(args))
    gf = GraspFilter(min_verify_score=args.min_score, safety_margin_m=args.safety_mm * 1e-3,
                     **(json.loads(args.scene_params) if args.scene_params else {}))
    gt_filter = GraspFilter(safety_margin_m=0.0)  # exact geometry for the ground truth
    ver = DepthVerifier()

    if args.poses == "pipeline":
        res = _pipeline_mode(args, lib, cell, cfg, gt_filter)
        print(json.dumps(res, indent=2))
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(res, fh, indent=2)
        return 0

    rng = np.random.default_rng(args.seed + 1000)
    tp = fp = fn = tn = 0
    ready = ready_top_ok = ready_any_ok = gt_pos = ready_and_gt = 0
    n_parts = 0
    ms_verify, ms_grasp = [], []
    reasons_fp: dict[str, int] = {}
    rejected: dict[str, int] = {}
    implausible = 0
    for s in tqdm(iter_synth_frames(lib, args.frames, seed=args.seed, config=cfg, cell=cell),
                  total=args.frames, desc="frames"):
        f = s.frame
        gt_scene = _true_scene(cell, s, by_id)
        insts, vis = gt_instances(s, lib, args.min_visib, min_px=1)
        if not vis:
            continue
        hyps = [Hypothesis(by_id[g.obj_id].name, _perturb(g.T_cam_obj, args, rng), 1.0, g.gt_index) for g in vis]
        t0 = time.perf_counter()
        scores = ver.verify(f, insts, hyps, lib)
        ms_verify.append((time.perf_counter() - t0) * 1e3 / len(hyps))
        t0 = time.perf_counter()
        reps = gf.check(f, hyps, lib, cell, insts)
        ms_grasp.append((time.perf_counter() - t0) * 1e3 / len(hyps))
        for h, r, v in zip(hyps, reps, scores):
            n_parts += 1
            implausible += not r.plausible
            for k, c in r.rejected.items():
                rejected[k] = rejected.get(k, 0) + c
            g = gt_filter.evaluate(gt_scene, f"{h.obj_id}#{h.instance_id}")
            obs, true = r.feasible, g.feasible
            tp += int((obs & true).sum()); fp += int((obs & ~true).sum())
            fn += int((~obs & true).sum()); tn += int((~obs & ~true).sum())
            ok, _ = grasp_ready_decision(r.plausible, r.n_feasible, v.score, args.min_score)
            has_free = bool(true.any())
            gt_pos += has_free
            free = False
            if ok:
                ready += 1
                ready_any_ok += has_free
                # the executed grasp: the TCP the filter computed from the (possibly perturbed) pose,
                # checked against the exact ground-truth scene
                top = r.grasps[0]
                free = not gt_filter.gripper_collides(gt_scene, top.T_cam_tcp, top.width)
                ready_top_ok += free
                if not free:
                    key = _gt_reason(gt_filter, gt_scene, f"{h.obj_id}#{h.instance_id}", top)
                    reasons_fp[key] = reasons_fp.get(key, 0) + 1
            ready_and_gt += int(free and has_free)

    res = {
        "frames": args.frames, "seed": args.seed, "parts": n_parts, "distractors": list(args.distractors),
        "pose_noise": {"mm": args.pose_noise_mm, "deg": args.pose_noise_deg}, "safety_mm": args.safety_mm,
        "grasp_precision": tp / max(tp + fp, 1), "grasp_recall": tp / max(tp + fn, 1),
        "grasps": {"tp": tp, "fp": fp, "fn": fn, "tn": tn},
        "ready_parts": ready, "gt_graspable_parts": gt_pos,
        "ready_precision_top_grasp": ready_top_ok / max(ready, 1),
        "ready_precision_any_grasp": ready_any_ok / max(ready, 1),
        "ready_recall": ready_and_gt / max(gt_pos, 1),
        "top_grasp_false_positive_causes": reasons_fp,
        "implausible_parts": implausible, "filter_rejections_by_reason": rejected,
        "ms_per_part_verify_median": float(np.median(ms_verify)) if ms_verify else 0.0,
        "ms_per_part_grasp_filter_median": float(np.median(ms_grasp)) if ms_grasp else 0.0,
        "ms_per_part_grasp_filter_p95": float(np.percentile(ms_grasp, 95)) if ms_grasp else 0.0,
    }
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


def _pipeline_mode(args, lib, cell, cfg, gt_filter) -> dict:
    """Grasp-ready precision/recall of the full pipeline's output (estimated poses)."""
    from cellpose6d.config import GraspConfig, PipelineConfig, StageConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.eval.metrics import add_or_adds
    from cellpose6d.geometry.symmetry import symmetric_pose_distance
    from cellpose6d.pipeline import Pipeline

    by_id = {m.obj_id: m for m in lib}
    by_name = {m.name: m for m in lib}
    base = PipelineConfig.named("product" if args.config == "default" else args.config)
    pcfg = base.replace(num_threads=args.threads,
                        grasps=GraspConfig(params={"safety_margin_m": args.safety_mm * 1e-3}))
    if args.masks == "gt":
        pcfg = pcfg.replace(segmenter=StageConfig("gt"))
    elif args.seg_weights or args.seg_params:
        params = ({"weights": args.seg_weights} if args.seg_weights else {}) | json.loads(args.seg_params or "{}")
        pcfg = pcfg.replace(segmenter=StageConfig("centervote-rgbd", params))
    if args.flip_challenge != "config":
        pcfg = pcfg.replace(flip_challenge=args.flip_challenge == "on")
    # the pipeline refuses frames whose intrinsics are > 5 % off the cell's camera (fx 600 px)
    cfg = _synth_config(args)
    # the pipeline runs with no score threshold; grasp-ready at threshold t = ready at 0 and score >= t,
    # so one run gives the whole precision/recall curve of the verification threshold
    vparams = {**pcfg.verify.params, **(json.loads(args.verify_params) if args.verify_params else {})}
    pcfg = pcfg.replace(verify=pcfg.verify.model_copy(update={"min_score": 0.0, "min_score_averaged": 0.0,
                                                              "params": vparams}))
    # (score, collision-free, where reported, true part, turned round, top grasp hits a distractor,
    #  reported where a distractor is seen, scored on averaged depth, reported class)
    cands: list[tuple[float, bool, bool, str, bool, bool, bool, bool, str]] = []
    gt_pos = n_reported = n_on_dis = 0
    ms_frame: list[float] = []
    with Pipeline(lib, cell, pcfg) as pipe:
        for s in tqdm(iter_synth_frames(lib, args.frames, seed=args.seed, config=cfg, cell=cell),
                      total=args.frames, desc="frames"):
            f = s.frame
            names = {g.gt_index: f"{by_id[g.obj_id].name}#{g.gt_index}" for g in s.gt}
            gt_scene = _true_scene(cell, s, by_id)
            vis = [g for g in s.gt if g.mask_visib is not None and g.visib_fract >= args.min_visib]
            if not vis:
                continue
            gt_pos += sum(gt_filter.evaluate(gt_scene, names[g.gt_index]).n_feasible > 0 for g in vis)
            t0 = time.perf_counter()
            results = pipe.run(f, vis if args.masks == "gt" else None)
            ms_frame.append((time.perf_counter() - t0) * 1e3)
            n_reported += len(results)
            for r in results:
                on_dis_px = _centre_on_distractor(r.T_cam_obj, by_name[r.obj_id], s)
                n_on_dis += on_dis_px
                if not (r.grasp_ready and r.grasps):
                    continue
                top = r.grasps[0]
                free = not gt_filter.gripper_collides(gt_scene, top.T_cam_tcp, top.width)
                # the true part this result stands for: one of the reported class within 0.1 d
                m = by_name[r.obj_id]
                err = {g.gt_index: add_or_adds(r.T_cam_obj[:3, :3], r.T_cam_obj[:3, 3], g.T_cam_obj[:3, :3],
                                               g.T_cam_obj[:3, 3], m.points, m.adds_symmetric)
                       for g in s.gt if g.obj_id == m.obj_id}
                hit = min(err, key=err.get) if err else None
                placed = hit is not None and err[hit] < 0.1 * m.diameter
                turned = hit is not None and bool(symmetric_pose_distance(
                    r.T_cam_obj, next(g.T_cam_obj for g in s.gt if g.gt_index == hit), m)[0] > np.radians(30.0))
                score = r.verification.score if r.verification is not None else r.score
                on_dis = not free and "distractor" in _gt_reason(gt_filter, gt_scene, "", top)
                averaged = r.verification is not None and r.verification.averaged
                cands.append((float(score), free, placed, f"{s.scene_id}/{s.im_id}/{hit}", turned, on_dis, on_dis_px,
                              averaged, r.obj_id))

    def at(t: float) -> dict:
        rule = VerifyConfig(min_score=t, min_score_averaged=args.min_score_averaged)  # the pipeline's, at t
        ready = [c for c in cands if c[0] >= rule.ready_threshold(c[7])]
        good = [c for c in ready if c[1] and c[2]]
        return {"min_score": t, "ready_parts": len(ready), "ready_precision": len(good) / max(len(ready), 1),
                "ready_collision_free": sum(c[1] for c in ready) / max(len(ready), 1),
                "ready_not_where_reported": sum(not c[2] for c in ready),
                "ready_turned_round": sum(c[4] for c in ready),
                "ready_top_grasp_hits_distractor": sum(c[5] for c in ready),
                "ready_on_distractor": sum(c[6] for c in ready),
                "ready_recall": len({c[3] for c in good}) / max(gt_pos, 1),
                "ready_failures": [{"scene/image/true part": c[3], "reported": c[8], "score": round(c[0], 3),
                                    "collision_free": c[1], "where_reported": c[2], "turned_round": c[4]}
                                   for c in ready if not (c[1] and c[2])]}

    sweep = sorted({float(x) for x in args.sweep.split(",")} | {args.min_score})
    return {
        "mode": "pipeline", "config": args.config, "masks": args.masks, "look": args.look, "verify_params": vparams,
        "distractors": list(args.distractors),
        "frames": args.frames, "seed": args.seed, "safety_mm": args.safety_mm,
        "min_score_averaged": args.min_score_averaged, "averaged_ready_candidates": sum(c[7] for c in cands),
        "reported_parts": n_reported, "reported_on_distractor": n_on_dis, "gt_graspable_parts": gt_pos, **at(args.min_score),
        "sweep": [at(t) for t in sweep],
        "flip_challenge": pcfg.flip_challenge,
        "ms_per_frame_median": float(np.median(ms_frame)) if ms_frame else 0.0,
        "ms_per_frame_p95": float(np.percentile(ms_frame, 95)) if ms_frame else 0.0,
    }


def _synth_config(args):
    """The frames' SynthConfig: ``--look`` through the cell camera's intrinsics (the pipeline
    refuses frames whose intrinsics are > 5 % off the cell's, fx 600 px)."""
    from cellpose6d.data.synth.config import CameraConfig, LookConfig, SynthConfig, heldout_look_config

    cam = CameraConfig(fx_range=(580.0, 620.0))
    if args.look == "heldout":
        held = heldout_look_config()
        cfg = dataclasses.replace(held, min_parts=args.min_parts, max_parts=args.max_parts,
                                  camera=dataclasses.replace(held.camera, fx_range=cam.fx_range,
                                                             pp_jitter_px=cam.pp_jitter_px)).validate()
    else:
        cfg = SynthConfig(min_parts=args.min_parts, max_parts=args.max_parts, camera=cam,
                          look=LookConfig(enabled=args.look == "randomised"))
    if args.one_part:
        cfg = dataclasses.replace(cfg, same_class_p=1.0).validate()
    return cfg.with_distractors(tuple(args.distractors))


def _true_scene(cell, s, by_id):
    """The exact ground-truth scene of sample ``s``: the cell's static geometry, every part at
    its true pose (``<name>#<gt_index>``, hidden ones included) and every distractor
    (``distractor_<j>_<kind>#d``)."""
    from cellpose6d.collide.scene import CollisionScene, ScenePart

    parts = [ScenePart(f"{by_id[g.obj_id].name}#{g.gt_index}", by_id[g.obj_id], g.T_cam_obj) for g in s.gt]
    parts += [ScenePart(f"{d.name}#d", d, T) for d, T in zip(s.extras.get("distractors", []),
                                                            s.extras.get("distractor_poses", []))]
    return CollisionScene(cell, parts, None, T_base_cam=s.frame.T_base_cam)


def _centre_on_distractor(T_cam_obj: np.ndarray, model, s) -> bool:
    """Whether the reported part's centre projects onto a pixel where a distractor is seen."""
    lab = s.extras.get("distractor_labels")
    if lab is None:
        return False
    K = s.frame.intrinsics
    c = T_cam_obj[:3, :3] @ model.keypoint_centre + T_cam_obj[:3, 3]
    if c[2] <= 0:
        return False
    u, v = int(round(K.fx * c[0] / c[2] + K.cx)), int(round(K.fy * c[1] / c[2] + K.cy))
    return bool(0 <= v < lab.shape[0] and 0 <= u < lab.shape[1] and lab[v, u] >= 0)


def _perturb(T: np.ndarray, args, rng: np.random.Generator) -> np.ndarray:
    """T with a random rotation about its origin and a random translation (camera frame)."""
    if args.pose_noise_mm <= 0 and args.pose_noise_deg <= 0:
        return T
    from scipy.spatial.transform import Rotation

    out = T.copy()
    rv = rng.normal(0, np.deg2rad(args.pose_noise_deg), 3)
    out[:3, :3] = Rotation.from_rotvec(rv).as_matrix() @ T[:3, :3]
    out[:3, 3] += rng.normal(0, args.pose_noise_mm * 1e-3, 3)
    return out


def _gt_reason(gf, gt_scene, name: str, grasp) -> str:
    """What the executed grasp hits in the ground-truth scene (for the false-positive table)."""
    import fcl

    from cellpose6d.collide.grasps import _gripper_fcl_batch

    g = gf._gripper(gt_scene.cell)
    T = gt_scene.T_world_cam @ grasp.T_cam_tcp
    hit = []
    req = fcl.CollisionRequest()
    for _, o in _gripper_fcl_batch(g, T[None], np.array([grasp.width]))[0]:
        if any(fcl.collide(o, so, req, fcl.CollisionResult()) for so in gt_scene.static_objs):
            hit.append("static")
        for n, po in gt_scene.part_objs.items():
            if fcl.collide(o, po, req, fcl.CollisionResult()):
                hit.append("target" if n == name else "distractor" if n.startswith("distractor_") else "other part")
    return "+".join(sorted(set(hit))) or "box inside a part"


if __name__ == "__main__":
    raise SystemExit(main())
