"""Refinement-basin study: every refiner on the *same* controlled initial errors.

The ground-truth pose of each instance is perturbed (``gt-perturb`` oracle estimator in
``cellpose6d.eval.profiling.stages``) by exactly ``rot_deg`` about a random axis (rotation sweep, no
translation error) or by exactly ``trans_m`` in a random direction (translation sweep, no
rotation error), ``samples`` random draws per instance and level, seeded. Each level is one
"estimator" of the paired profiler, so all refiners x iteration budgets see identical
perturbed poses. Outputs:

- success rate (error < ``SUCCESS_FRAC`` x diameter after refinement; the error is MSSD by
  default, the symmetry-aware *maximum* surface distance: ADD-S would call a 40 degree
  rotation of a compact symmetric part a success) vs initial error, per refiner at its
  largest iteration budget (the basin of convergence); ``success_add_s`` is kept too;
- final error (median / diameter) vs iterations and refine time vs iterations at one
  perturbation level (``iterations_level``, default the rotation level closest to 15 degrees).

``summarize_basin`` output (summary.json ``study``)::

    {name: "refine-basin", success: "MSSD < 0.1 d", metric: "mssd" | "add_s", iterations_level,
     levels: [{label, kind: "rot"|"trans", value}],
     curves: {refiner: {rot: [Point], trans: [Point]}},      # largest iteration budget
     vs_iterations: {refiner: [{iterations, final_err_rel_median, refine_ms_median, success, n}]},
     table: [{refiner, iterations, label, kind, value} + Point]}
    Point = {level, n, success, success_add_s, success_mssd, final_err_rel_median,
             init_err_rel_median, refine_ms_median}
"""
from __future__ import annotations

import dataclasses
import html
from collections import defaultdict
from typing import Any

import numpy as np

from ..errors import ConfigError
from .profiling.spec import ProfileConfig, StageSpec
from .rows import values, visib

DEFAULT_ROT_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0)
DEFAULT_TRANS_M = (0.005, 0.01, 0.02, 0.03, 0.05, 0.08)
SUCCESS_FRAC = 0.1


def level_label(kind: str, value: float) -> str:
    return f"rot{value:g}" if kind == "rot" else f"trans{1000 * value:g}mm"


def basin_config(base: ProfileConfig, rot_deg=DEFAULT_ROT_DEG, trans_m=DEFAULT_TRANS_M, samples: int = 3
                 ) -> ProfileConfig:
    """``base`` with its estimators replaced by the perturbation levels (VSD off: the study
    scores MSSD / ADD(-S)). Translation level 0 is the rotation level 0."""
    if int(samples) < 1:
        raise ConfigError(f"samples must be >= 1, got {samples}")
    rot = sorted({float(r) for r in rot_deg})
    trans = sorted({float(t) for t in trans_m if float(t) > 0})
    if any(r < 0 for r in rot) or any(t < 0 for t in trans):
        raise ConfigError("perturbation levels must be >= 0")
    if not rot and not trans:
        raise ConfigError("refine-basin needs at least one rotation or translation level")
    specs = [StageSpec("gt-perturb", {"rot_deg": r, "trans_m": 0.0, "samples": int(samples)}, level_label("rot", r))
             for r in rot]
    specs += [StageSpec("gt-perturb", {"rot_deg": 0.0, "trans_m": t, "samples": int(samples)},
                        level_label("trans", t)) for t in trans]
    return dataclasses.replace(base, estimators=specs, bop_metrics=False)


def _levels(cfg: ProfileConfig) -> dict[str, tuple[str, float]]:
    out = {}
    for s in cfg.estimators:
        if s.name != "gt-perturb":
            continue
        r, t = float(s.params.get("rot_deg", 0.0)), float(s.params.get("trans_m", 0.0))
        out[s.label] = ("trans", t) if (t > 0 and r == 0) else ("rot", r)
    return out


METRICS = {"mssd": "MSSD", "add_s": "ADD(-S)"}


def _point(rows: list[dict], level: float, metric: str) -> dict[str, Any]:
    """Success rate, median final / initial error (fraction of the diameter) and median refine
    time of instance rows at one level. ``metric``: "mssd" (symmetry-aware maximum surface
    distance, strict) or "add_s" (ADD(-S), lenient for symmetric parts)."""
    if not rows:
        return {"level": level, "n": 0, "success": None, "success_add_s": None, "success_mssd": None,
                "final_err_rel_median": None, "init_err_rel_median": None, "refine_ms_median": None}
    d = np.array([float(r.get("diameter_m") or 1.0) for r in rows])
    rel = {m: values(rows, f"{m}_m") / d for m in METRICS}
    e0 = np.array([np.inf if r.get(f"init_{metric}_m") is None else r[f"init_{metric}_m"] for r in rows]) / d
    t = [r["refine_ms"] for r in rows if r["detected"] and r.get("refine_ms") is not None]
    med = float(np.median(rel[metric]))
    return {"level": level, "n": len(rows),
            "success": float(np.mean(rel[metric] < SUCCESS_FRAC)),
            "success_add_s": float(np.mean(rel["add_s"] < SUCCESS_FRAC)),
            "success_mssd": float(np.mean(rel["mssd"] < SUCCESS_FRAC)),
            "final_err_rel_median": med if np.isfinite(med) else None,
            "init_err_rel_median": float(np.median(e0)) if np.isfinite(np.median(e0)) else None,
            "refine_ms_median": float(np.median(t)) if t else None}


def summarize_basin(rows: list[dict], cfg: ProfileConfig, iterations_level: str | None = None,
                    metric: str = "mssd") -> dict[str, Any]:
    """Aggregate the study's instance rows (``report.instance_rows``); see module doc."""
    if metric not in METRICS:
        raise ConfigError(f"basin success metric {metric!r}; expected one of {sorted(METRICS)}")
    levels = _levels(cfg)
    if not levels:
        raise ConfigError("refine-basin summary needs gt-perturb estimators (use basin_config)")
    if iterations_level is None:  # the rotation level closest to 15 degrees (else any level)
        rots = [(abs(v - 15.0), lab) for lab, (kind, v) in levels.items() if kind == "rot"]
        iterations_level = min(rots)[1] if rots else next(iter(levels))
    groups: dict[tuple[str, Any, str], list[dict]] = defaultdict(list)
    for r in rows:
        if r["estimator"] in levels and visib(r) >= cfg.visib_min:
            groups[(r["refiner"], r["iterations"], r["estimator"])].append(r)
    table = []
    for (ref, it, lab), sel in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0, levels[kv[0][2]])):
        kind, val = levels[lab]
        table.append({"refiner": ref, "iterations": it, "label": lab, "kind": kind, "value": val,
                      **_point(sel, val, metric)})
    refs = list(dict.fromkeys(s.label for s in cfg.refiners))
    curves, vs_it = {}, {}
    for ref in refs:
        its = sorted({t["iterations"] for t in table if t["refiner"] == ref}, key=lambda x: (x is None, x or 0))
        if not its:
            continue
        top = its[-1] if None not in its else None
        sel = [t for t in table if t["refiner"] == ref and t["iterations"] == top]
        rot = sorted((t for t in sel if t["kind"] == "rot"), key=lambda t: t["value"])
        zero = [t for t in rot if t["value"] == 0]
        trans = zero + sorted((t for t in sel if t["kind"] == "trans"), key=lambda t: t["value"])
        curves[ref] = {"rot": rot, "trans": trans, "iterations": top}
        pts = [t for t in table if t["refiner"] == ref and t["label"] == iterations_level and t["iterations"]]
        if pts:
            vs_it[ref] = [{"iterations": t["iterations"], "final_err_rel_median": t["final_err_rel_median"],
                           "refine_ms_median": t["refine_ms_median"], "success": t["success"], "n": t["n"]}
                          for t in sorted(pts, key=lambda t: t["iterations"])]
    return {"name": "refine-basin", "success": f"{METRICS[metric]} < {SUCCESS_FRAC:g} d", "metric": metric,
            "iterations_level": iterations_level,
            "levels": [{"label": k, "kind": v[0], "value": v[1]} for k, v in levels.items()],
            "curves": curves, "vs_iterations": vs_it, "table": table}


def basin_table(study: dict) -> list[list[str]]:
    """Success (%) per refiner (largest budget) x level, header first."""
    labels = [lv["label"] for lv in sorted(study["levels"], key=lambda lv: (lv["kind"] != "rot", lv["value"]))]
    out = [["refiner (iterations)"] + labels]
    for ref, cv in study["curves"].items():
        by = {t["label"]: t for t in cv["rot"] + cv["trans"]}
        it = cv["iterations"]
        out.append([f"{ref} ({'default' if it is None else it})"] +
                   [("–" if by.get(lb, {}).get("success") is None else f"{100 * by[lb]['success']:.0f}")
                    for lb in labels])
    return out


def basin_html(study: dict) -> str:
    rows = basin_table(study)
    h = "".join(f"<th>{html.escape(x)}</th>" for x in rows[0])
    b = "".join("<tr>" + "".join(f"<td>{html.escape(x)}</td>" for x in r) + "</tr>" for r in rows[1:])
    return (f"<p>Success rate (%) = {html.escape(study['success'])} after refinement, from GT poses perturbed by "
            "the given rotation (deg) or translation; largest iteration budget per refiner.</p>"
            f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>")


def run_basin_study(base: ProfileConfig, out_dir, rot_deg=DEFAULT_ROT_DEG, trans_m=DEFAULT_TRANS_M,
                    samples: int = 3, plots: bool = True, **run_kw):
    """Build the study config from ``base`` (its refiners / iterations / dataset), run it and
    write its report (summary ``study`` entry, basin table and plots); ``run_kw`` go to
    ``run_profile``. Returns the ProfileRun with its summary."""
    from .profiling.run import run_profile
    from .report import write_report

    def extend(summary: dict, rows: list[dict], plot_dir):
        summary["study"] = summarize_basin(rows, run.config)
        paths = None
        if plot_dir is not None:  # one "combination" per level x refiner: the study's own plots
            from .plots import basin_plots

            paths = basin_plots(summary["study"], plot_dir)
        return [("Refinement basin", basin_html(summary["study"]))], paths

    run = run_profile(basin_config(base, rot_deg, trans_m, samples), out_dir, write_report=False, **run_kw)
    run.summary = write_report(run, out_dir, plots=plots, extend=extend)
    return run
