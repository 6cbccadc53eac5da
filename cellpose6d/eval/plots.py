"""Plots of a profile summary (matplotlib, Agg backend, PNG files).

Profile: accuracy vs latency (Pareto front marked), ADD-S / ADD(-S) accuracy-threshold
curves, accuracy vs visible fraction, per-object bars, per-stage latency stacks.
Refine-basin study: success rate vs initial rotation / translation error, final error vs
iterations, time vs iterations. Every function returns the PNG path it wrote.
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from . import metrics as M
from .rows import values, visib


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return str(path)


def _runnable(summary: dict) -> list[dict]:
    return [c for c in summary["combinations"] if c["status"] in ("ok", "partial")]


def accuracy_vs_latency(summary: dict, path: Path) -> str:
    """Scatter: median frame latency (ms, log x) vs ADD(-S)@0.1d; Pareto front as a step line."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 5))
    front = set(summary["pareto"])
    pts = {}
    for n, c in enumerate(_runnable(summary)):
        lat = c["latency_ms"]["per_frame"]["total"]["median"]
        acc = c["accuracy"]["add_s_recall"]["0.1"]
        if lat is None or acc is None:
            continue
        pts[c["key"]] = (lat, 100 * acc)
        on = c["key"] in front
        ax.scatter(lat, 100 * acc, s=60 if on else 35, c="tab:red" if on else "tab:blue", zorder=3,
                   edgecolors="k" if on else "none")
        ax.annotate(c["key"], (lat, 100 * acc), textcoords="offset points", xytext=(5, 4 - 9 * (n % 3)), fontsize=7)
    fp = sorted(pts[k] for k in front if k in pts)
    if fp:
        xs, ys = zip(*fp)
        ax.step(xs, ys, where="post", color="tab:red", lw=1, alpha=0.7, label="Pareto front")
        ax.legend(loc="lower right")
    if pts:
        ax.set_xscale("log")
    ax.set_xlabel("latency per frame, median (ms; all pipeline stages)")
    ax.set_ylabel(f"ADD(-S) < 0.1 d (%), visib ≥ {summary['headline']['visib_min']}")
    ax.set_title("accuracy vs latency")
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def threshold_curves(summary: dict, rows: list[dict], path: Path) -> str:
    """Accuracy vs threshold: ADD-S (absolute, 0-10 cm: the AUC curve) and ADD(-S) (fraction of d)."""
    plt = _plt()
    vmin = summary["headline"]["visib_min"]
    by = defaultdict(list)
    for r in rows:
        if visib(r) >= vmin:
            by[r["combo"]].append(r)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for c in _runnable(summary):
        sel = by.get(c["key"], [])
        if not sel:
            continue
        th, acc = M.accuracy_curve(values(sel, "adds_m"), max_value=0.1)
        a1.plot(100 * th, 100 * acc, label=c["key"])
        d = np.array([float(r.get("diameter_m") or 1.0) for r in sel])
        rel = values(sel, "add_s_m") / d
        th2, acc2 = M.accuracy_curve(rel, max_value=0.3)
        a2.plot(th2, 100 * acc2, label=c["key"])
    a1.set_xlabel("ADD-S threshold (cm)"); a1.set_ylabel("accuracy (%)"); a1.set_title("ADD-S (AUC curve)")
    a2.set_xlabel("ADD(-S) threshold (fraction of diameter)"); a2.set_ylabel("accuracy (%)")
    a2.set_title("ADD(-S)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.set_ylim(0, 101)
    a2.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def accuracy_vs_visibility(summary: dict, path: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for c in _runnable(summary):
        b = [x for x in c["by_visib"] if x["n"] > 0 and x["add_s_recall_0.1"] is not None]
        if b:
            ax.plot([(x["lo"] + x["hi"]) / 2 for x in b], [100 * x["add_s_recall_0.1"] for x in b], "o-",
                    label=c["key"], ms=4)
    ax.set_xlabel("visible fraction (bin centre)")
    ax.set_ylabel("ADD(-S) < 0.1 d (%)")
    ax.set_title("accuracy vs visible fraction")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def per_object_bars(summary: dict, path: Path) -> str:
    plt = _plt()
    combos = _runnable(summary)
    objs = sorted({o for c in combos for o in c["per_object"]}, key=lambda s: int(s))
    fig, ax = plt.subplots(figsize=(max(7.0, 0.6 * len(objs) * max(1, len(combos)) / 2 + 3), 4.5))
    w = 0.8 / max(1, len(combos))
    x = np.arange(len(objs))
    for k, c in enumerate(combos):
        vals = [c["per_object"].get(o, {}).get("add_s_recall", {}).get("0.1") for o in objs]
        ax.bar(x + k * w - 0.4 + w / 2, [100 * v if v is not None else 0 for v in vals], w, label=c["key"])
    ax.set_xticks(x, [f"obj {o}" for o in objs], rotation=45, ha="right")
    ax.set_ylabel("ADD(-S) < 0.1 d (%)")
    ax.set_ylim(0, 101)
    ax.set_title("per object")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def latency_stacks(summary: dict, path: Path) -> str:
    """Stacked median per-frame stage times per combination."""
    plt = _plt()
    combos = _runnable(summary)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(combos) + 2), 4.5))
    bottom = np.zeros(len(combos))
    for stage, col in (("segment", "tab:gray"), ("estimate", "tab:blue"), ("refine", "tab:orange"),
                       ("verify", "tab:green"), ("fallback", "tab:purple"), ("collide", "tab:red")):
        v = np.array([c["latency_ms"]["per_frame"][stage]["median"] or 0.0 for c in combos])
        ax.bar(range(len(combos)), v, bottom=bottom, color=col, label=stage)
        bottom += v
    p95 = [c["latency_ms"]["per_frame"]["total"]["p95"] or 0.0 for c in combos]
    ax.scatter(range(len(combos)), p95, marker="_", s=200, c="k", label="total p95", zorder=3)
    ax.set_xticks(range(len(combos)), [c["key"] for c in combos], rotation=30, ha="right")
    ax.set_ylabel("ms per frame (median)")
    ax.set_title("per-stage latency")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def profile_plots(summary: dict, rows: list[dict], out_dir: str | Path) -> dict[str, str]:
    """All profile plots into ``out_dir``; name -> PNG path."""
    out = Path(out_dir)
    return {
        "accuracy_vs_latency": accuracy_vs_latency(summary, out / "accuracy_vs_latency.png"),
        "accuracy_threshold_curves": threshold_curves(summary, rows, out / "accuracy_threshold_curves.png"),
        "accuracy_vs_visibility": accuracy_vs_visibility(summary, out / "accuracy_vs_visibility.png"),
        "per_object": per_object_bars(summary, out / "per_object.png"),
        "latency_stacks": latency_stacks(summary, out / "latency_stacks.png"),
    }


# ----------------------------------------------------------------------------------------
# refine-basin study
# ----------------------------------------------------------------------------------------
def basin_plots(study: dict, out_dir: str | Path) -> dict[str, str]:
    """Plots of ``cellpose6d.eval.study.summarize_basin`` output."""
    plt = _plt()
    out = Path(out_dir)
    paths = {}
    curves = study["curves"]  # refiner -> {"rot": [...], "trans": [...]} at the largest iteration budget
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for ref, cv in curves.items():
        if cv["rot"]:
            a1.plot([p["level"] for p in cv["rot"]], [100 * p["success"] for p in cv["rot"]], "o-", label=ref, ms=4)
        if cv["trans"]:
            a2.plot([1000 * p["level"] for p in cv["trans"]], [100 * p["success"] for p in cv["trans"]], "o-",
                    label=ref, ms=4)
    a1.set_xlabel("initial rotation error (deg)"); a2.set_xlabel("initial translation error (mm)")
    for a in (a1, a2):
        a.set_ylabel(f"success (%): {study['success']}")
        a.set_ylim(0, 101)
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    a1.set_title("basin of convergence: rotation"); a2.set_title("basin of convergence: translation")
    paths["basin_success"] = _save(fig, out / "basin_success.png")

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for ref, pts in study["vs_iterations"].items():
        its = [p["iterations"] for p in pts]
        a1.plot(its, [p["final_err_rel_median"] for p in pts], "o-", label=ref, ms=4)
        a2.plot(its, [p["refine_ms_median"] for p in pts], "o-", label=ref, ms=4)
    a1.set_xlabel("iterations"); a1.set_ylabel(f"final {study['success'].split(' <')[0]} / diameter (median)")
    a1.set_title(f"final error vs iterations ({study['iterations_level']})")
    a1.set_yscale("log")
    a2.set_xlabel("iterations"); a2.set_ylabel("refine ms per object (median)"); a2.set_title("time vs iterations")
    for a in (a1, a2):
        a.set_xscale("log", base=2)
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    paths["basin_iterations"] = _save(fig, out / "basin_iterations.png")
    return paths
