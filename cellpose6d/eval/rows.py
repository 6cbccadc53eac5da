"""The profiler's instance records flattened to rows (one per frame, combination, GT instance
and sample), and the accessors every summary uses: ``values`` (errors as an array, misses as
failures) and ``visib`` (visible fraction)."""
from __future__ import annotations

from typing import Iterable

import numpy as np

INSTANCE_COLUMNS = [
    "frame", "scene_id", "im_id", "combo", "estimator", "refiner", "iterations", "gt_index", "obj_id", "sample",
    "visib_fract", "detected", "reason", "init_hash", "score", "diameter_m", "symmetric",
    "add_m", "adds_m", "add_s_m", "re_deg", "te_m", "re_sym_deg", "te_sym_m", "proj_px", "mssd_m", "mspd_px",
    "vsd_mean",
    "init_add_s_m", "init_mssd_m", "init_re_deg", "init_te_m",
    "estimate_ms", "refine_ms", "fit_fitness", "fit_rmse_m", "fit_iterations",
]


def instance_rows(records: Iterable[dict]) -> list[dict]:
    """One flat dict per instance record (columns INSTANCE_COLUMNS, plus ``vsd`` list)."""
    rows = []
    for r in records:
        if r.get("type") != "result":
            continue
        for i in r["instances"]:
            e = i.get("errors") or {}
            ie = i.get("init_errors") or {}
            fit = i.get("fit") or {}
            vsd = e.get("vsd")
            rows.append({
                "frame": r["frame"], "scene_id": r["scene_id"], "im_id": r["im_id"], "combo": r["combo"],
                "estimator": r["estimator"], "refiner": r["refiner"], "iterations": r["iterations"],
                "gt_index": i["gt_index"], "obj_id": i["obj_id"], "sample": i.get("sample", 0),
                "visib_fract": i.get("visib_fract"), "detected": bool(i["detected"]), "reason": i.get("reason"),
                "init_hash": i.get("init_hash"), "score": i.get("score"), "diameter_m": i.get("diameter_m"),
                "symmetric": i.get("symmetric"),
                **{k: e.get(k) for k in ("add_m", "adds_m", "add_s_m", "re_deg", "te_m", "proj_px", "mssd_m",
                                         "mspd_px")},
                "re_sym_deg": e.get("re_sym_deg", e.get("re_deg")), "te_sym_m": e.get("te_sym_m", e.get("te_m")),
                "vsd_mean": None if vsd is None else float(np.mean(vsd)), "vsd": vsd,
                "init_add_s_m": ie.get("add_s_m"), "init_mssd_m": ie.get("mssd_m"), "init_re_deg": ie.get("re_deg"),
                "init_te_m": ie.get("te_m"),
                "estimate_ms": i.get("estimate_ms"), "refine_ms": i.get("refine_ms"),
                "fit_fitness": fit.get("fitness"), "fit_rmse_m": fit.get("rmse_m"),
                "fit_iterations": fit.get("iterations"),
            })
    return rows



def values(rows: list[dict], key: str, missing: float = np.inf) -> np.ndarray:
    """Errors of ``rows`` as float array; undetected / absent -> ``missing`` (inf = failure)."""
    return np.array([missing if (not r["detected"] or r.get(key) is None) else float(r[key]) for r in rows],
                    dtype=np.float64)


def visib(r: dict) -> float:
    """Visible fraction of a row's GT instance (1 for datasets without scene_gt_info)."""
    v = r.get("visib_fract")
    return 1.0 if v is None else float(v)
