"""Frame-level validation of a learned estimator (+ refiners) through the public stage API,
with GT masks: what the manifest's check figure and the accuracy benchmark measure.

``evaluate_frames`` runs ``estimate()`` on the GT instances of each frame (class known,
visib_fract >= min_visib), then each refiner from those same initial poses, and returns
per stage ADD(-S)@0.1d (also per object), ADD-S AUC and ADD(-S) AUC (YCB-V convention, 0..10 cm) and the
per-object latency. Missing / failed hypotheses count as failures (error = inf).
"""
from __future__ import annotations

import time
from typing import Any, Iterable

import numpy as np

from ..data.bop import gt_instances
from ..eval.metrics import add, adds, auc, recall_at

CHECK_SEED = 424242  # synthetic frames for the manifest check: never a training seed


def _summary(err_adds: list[float], err_add: list[float], sym: list[bool], diam: list[float],
             times: list[float], names: list[str]) -> dict[str, Any]:
    a_s, a, s, d = (np.asarray(x, dtype=float) for x in (err_adds, err_add, sym, diam))
    addss = np.where(s.astype(bool), a_s, a)
    obj = np.asarray(names)
    per_obj = {n: float(recall_at(addss[obj == n], d[obj == n], 0.1)) for n in sorted(set(names))}
    return {"n": int(len(a)), "add(s)_0.1d": float(recall_at(addss, d, 0.1)) if len(a) else float("nan"),
            "add(s)_0.1d_per_object": per_obj,
            "adds_auc": float(auc(a_s)) if len(a) else float("nan"),
            "add(s)_auc": float(auc(addss)) if len(a) else float("nan"),
            "median_add(s)_m": float(np.median(addss)) if len(a) else float("nan"),
            "ms_per_object_median": float(np.median(times)) if times else float("nan"),
            "ms_per_object_p95": float(np.percentile(times, 95)) if times else float("nan")}


def evaluate_frames(estimator, refiners: dict[str, Any], library, samples: Iterable[Any],
                    min_visib: float = 0.3) -> dict[str, dict[str, Any]]:
    """{"initial": summary, "<refiner name>": summary, ...} over the frames' GT instances."""
    stages = ["initial", *refiners]
    errs: dict[str, tuple[list, list]] = {k: ([], []) for k in stages}
    times: dict[str, list[float]] = {k: [] for k in stages}
    sym, diam, names = [], [], []
    for s in samples:
        insts, gts = gt_instances(s, library, min_visib)
        if not insts:
            continue
        t0 = time.perf_counter()
        hyps = estimator.estimate(s.frame, insts, library)
        times["initial"].append((time.perf_counter() - t0) * 1e3 / len(insts))
        per_stage = {"initial": hyps}
        for name, ref in refiners.items():
            t0 = time.perf_counter()
            per_stage[name] = ref.refine(s.frame, insts, hyps, library)
            times[name].append((time.perf_counter() - t0) * 1e3 / len(insts))
        for inst, g in zip(insts, gts):
            m = library[g.obj_id]
            sym.append(bool(m.adds_symmetric))
            diam.append(float(m.diameter))
            names.append(m.name)
            Rg, tg = g.T_cam_obj[:3, :3], g.T_cam_obj[:3, 3]
            for k in stages:
                h = next((h for h in per_stage[k] if h.instance_id == inst.instance_id and h.obj_id == m.name), None)
                if h is None or h.score <= 0:
                    errs[k][0].append(np.inf)
                    errs[k][1].append(np.inf)
                    continue
                Re, te = h.T_cam_obj[:3, :3], h.T_cam_obj[:3, 3]
                errs[k][0].append(adds(Re, te, Rg, tg, m.points))
                errs[k][1].append(add(Re, te, Rg, tg, m.points))
    return {k: _summary(errs[k][0], errs[k][1], sym, diam, times[k], names) for k in stages}
