"""Profiler outputs: ``summary.json``, ``per_instance.csv``, one BOP results CSV per
combination, plots and a self-contained ``report.html`` (PNGs embedded as base64).

summary.json schema ("cellpose6d.profile.summary", version 2.0)
=============================================================
Top level::

    schema, schema_version        "cellpose6d.profile.summary", 2 (bumped on any breaking change; 2:
                                  latency over the pipeline's own stages incl. verification, BOP
                                  recalls over BOP targets)
    schema_minor                  0 (bumped on additions)
    created_utc, cellpose6d_version, engine ("serial" | "ray")
    config                        the ProfileConfig as a dict (dataset, objects, estimators, ...)
    dataset                       {root, name, split, n_frames_total, n_frames, frames: [index, ...],
                                   n_gt_instances, n_gt_headline (visib_fract >= visib_min)}
    headline                      {visib_min, metric: "add_s_recall_0.1", latency: "frame_total_median_ms"}
    combinations                  [Combination, ...] in configured order (below)
    skipped                       [{combination, reason}]: not built, or failed on every frame
    pareto                        [key, ...] combinations on the accuracy/latency Pareto front
    overhead                      {wall_s, frames_wall_s, load_s, stage_s, metrics_s, metrics_wait_s,
                                   bookkeeping_s, overhead_frac, instrumentation_frac, target_frac: 0.10,
                                   metric_workers} (see ``overhead``)
    peak_rss_mb                   max over worker processes (getrusage ru_maxrss)
    segmentation                  masks "auto" only (else null): the segment stage against the GT visible
                                  masks, cellpose6d.eval.segmentation: {recall, precision,
                                  class_accuracy, mean_iou, ap, ap50, ap50_agnostic, ms_median, ms_p95,
                                  n_required, n_matched, n_pred, n_pred_ignored}
    files                         {summary, per_instance, report, bop_csv: {key: path}, plots: {name: path}}
    study                         only for --study refine-basin (see cellpose6d.eval.study)

Combination::

    key ("est/ref" or "est/ref@N"), estimator, refiner, iterations (int | null)
    status                        "ok" | "partial" (some frames failed) | "failed" | "skipped"
    n_frames, n_frames_failed
    accuracy                      Accuracy over GT instances with visib_fract >= visib_min
    accuracy_all                  Accuracy over all GT instances
    latency_ms                    {per_frame: {segment, estimate, refine, verify, fallback, collide,
                                   total},
                                   per_object: {estimate, refine, total}}; each {median, p95, mean, n}
                                   (per_object.estimate = the frame's estimate time / its instances)
    memory                        {rss_max_mb (current RSS after this combination, max over frames)}
    failures                      {reason: count} (digits in reasons folded to '#')
    per_object                    {obj_id (str): Accuracy + {refine_median_ms}}
    by_visib                      [{lo, hi, n, add_s_recall_0.1, add_s_auc, adds_auc}]

Accuracy::

    n, n_detected
    add_s_recall                  {"0.02", "0.05", "0.1"}: ADD(-S) < k * diameter (ADD-S for objects
                                  scored symmetric, ADD otherwise; misses count as failures)
    adds_auc, add_s_auc           area under accuracy-threshold curve to 10 cm (YCB-V VOCap), [0, 1]
    deg5cm5                       fraction with rotation error < 5 deg and translation error < 5 cm, both
                                  to the closest symmetric GT pose (BOP symmetries of the model)
    proj2d_5px                    fraction with 2D projection error < 5 px
    bop                           {ar_vsd, ar_mssd, ar_mspd, ar, n_targets} as bop_toolkit computes
                                  them: over BOP targets (visib_fract >= 0.1, whatever visib_min),
                                  estimates matched to targets by error (``bop_recalls``); the same
                                  in accuracy and accuracy_all; ar_vsd and ar (their mean) are null
                                  when VSD was not computed (--no-bop)

All recalls / AUCs are fractions in [0, 1]; times in ms; memory in MiB.

per_instance.csv: one row per (frame, combination, GT instance[, sample]); columns
``INSTANCE_COLUMNS`` (errors in m / deg / px as suffixed; empty = not applicable).
"""
from __future__ import annotations

import base64
import csv
import datetime as _dt
import html
import json
import re
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from . import metrics as M
from .profiling.cache import json_default
from .profiling.spec import ORACLES
from .rows import INSTANCE_COLUMNS, instance_rows, values, visib
from .scoring import dataset_name_split

SCHEMA_NAME = "cellpose6d.profile.summary"
SCHEMA_VERSION = 2
SCHEMA_MINOR = 0
RECALL_FRACS = ("0.02", "0.05", "0.1")
VISIB_BINS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0)
OVERHEAD_TARGET = 0.10
# The pipeline's stages as the profiler times them (Pipeline methods; "fallback" = the verified
# second opinion, "collide" only with a cell): a frame's latency is their sum.
STAGES = ("segment", "estimate", "refine", "verify", "fallback", "collide")

# ----------------------------------------------------------------------------------------
# aggregation
# ----------------------------------------------------------------------------------------
def accuracy(rows: list[dict], image_width: int = 640) -> dict[str, Any]:
    """Accuracy block (see module doc) of instance rows; NaNs where ``rows`` is empty. Its
    ``bop`` entry is filled by ``summarize`` from the result records (``bop_recalls``)."""
    n = len(rows)
    out: dict[str, Any] = {"n": n, "n_detected": int(sum(r["detected"] for r in rows))}
    diam = np.array([float(r.get("diameter_m") or 1.0) for r in rows])
    add_s = values(rows, "add_s_m")
    out["add_s_recall"] = {f: _nan(M.recall_at(add_s, diam, float(f))) for f in RECALL_FRACS}
    out["adds_auc"] = _nan(M.auc(values(rows, "adds_m")))
    out["add_s_auc"] = _nan(M.auc(add_s))
    re_, te_ = values(rows, "re_sym_deg"), values(rows, "te_sym_m")  # symmetry-aware (parts like nuts, rings)
    out["deg5cm5"] = _nan(float(np.mean((re_ < 5.0) & (te_ < 0.05)))) if n else None
    out["proj2d_5px"] = _nan(float(np.mean(values(rows, "proj_px") < 5.0))) if n else None
    out["bop"] = None
    return out


def bop_recalls(results: list[dict], image_width: int = 640, obj_id: int | None = None) -> dict[str, Any] | None:
    """BOP 2019 average recalls {ar_vsd, ar_mssd, ar_mspd, ar, n_targets} of a combination's
    result records (of object ``obj_id`` only, if given), as bop_toolkit computes them
    (``eval_calc_scores`` with ``pose_matching.match_poses``): targets are the GT instances with
    visib_fract >= metrics.BOP_VISIB_MIN; per image and object the highest-scoring estimates,
    as many as it has targets, are matched greedily in descending score order, each to the
    not yet matched target with the lowest error below the threshold; this runs separately for
    every threshold (and VSD tau), and AR is the mean recall over them. ar_vsd and ar are None
    without VSD (--no-bop); None when no frame ran."""
    frames = []  # per result: (targets {gt_index: (obj_id, diameter)}, estimates, pair errors)
    for r in results:
        tg = {i["gt_index"]: (i["obj_id"], float(i.get("diameter_m") or 1.0)) for i in r["instances"]
              if i.get("sample", 0) == 0 and visib(i) >= M.BOP_VISIB_MIN and obj_id in (None, i["obj_id"])}
        b = r.get("bop") or {"estimates": [], "pairs": []}
        errs = {(p["est"], p["gt_index"]): p["errors"] for p in b["pairs"] if p.get("errors")}
        frames.append((tg, b["estimates"], errs))
    if not any(r.get("bop") for r in results):
        return None
    n_targets = sum(len(f[0]) for f in frames)

    def recall(err_of, threshold_of) -> float:
        """Matched targets / targets; err_of(errors dict) -> error, threshold_of(diameter) -> threshold."""
        hit = 0
        for tg, ests, errs in frames:
            for oid in {o for o, _ in tg.values()}:
                gids = sorted(g for g, (o, _) in tg.items() if o == oid)
                cand = sorted((k for k, e in enumerate(ests) if e["obj_id"] == oid), key=lambda k: -ests[k]["score"])
                used: set[int] = set()
                for k in cand[:len(gids)]:
                    best, best_e = None, None
                    for g in gids:
                        e = errs.get((k, g))
                        if g in used or e is None or err_of(e) is None:
                            continue
                        v = err_of(e)
                        if v < threshold_of(tg[g][1]) and (best_e is None or v < best_e):
                            best, best_e = g, v
                    if best is not None:
                        used.add(best)
                hit += len(used)
        return hit / n_targets if n_targets else float("nan")

    a_mssd = float(np.mean([recall(lambda e: e.get("mssd_m"), lambda d, th=th: th * d) for th in M.MSSD_THRESHOLDS]))
    w = image_width / 640.0
    a_mspd = float(np.mean([recall(lambda e: e.get("mspd_px"), lambda d, th=th: th * w)
                            for th in M.MSPD_THRESHOLDS_PX]))
    a_vsd = None
    if any(e.get("vsd") is not None for _, _, errs in frames for e in errs.values()):
        a_vsd = float(np.mean([recall(lambda e, i=i: None if e.get("vsd") is None else e["vsd"][i],
                                      lambda d, th=th: th)
                               for i in range(len(M.VSD_TAUS)) for th in M.VSD_THRESHOLDS]))
    return {"ar_vsd": _nan(a_vsd), "ar_mssd": _nan(a_mssd), "ar_mspd": _nan(a_mspd),
            "ar": None if a_vsd is None else _nan(M.ar_bop(a_vsd, a_mssd, a_mspd)), "n_targets": n_targets}


def _nan(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def stats(values: Iterable[float]) -> dict[str, Any]:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return {"median": None, "p95": None, "mean": None, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "mean": float(v.mean()),
            "n": int(v.size)}


def latency(results: list[dict], rows: list[dict]) -> dict[str, Any]:
    """Per-frame stage times of a combination's result records and per-object times of its rows."""
    per_frame = {k: stats(r["stage_ms"].get(k, 0.0) for r in results) for k in STAGES}
    per_frame["total"] = stats(sum(r["stage_ms"].get(k, 0.0) for k in STAGES)
                               for r in results)
    det = [r for r in rows if r["detected"] and r.get("sample", 0) == 0]
    per_object = {"estimate": stats(r["estimate_ms"] for r in det), "refine": stats(r["refine_ms"] for r in det),
                  "total": stats((r["estimate_ms"] or 0.0) + (r["refine_ms"] or 0.0) for r in det)}
    return {"per_frame": per_frame, "per_object": per_object}


def fold_reason(reason: str) -> str:
    """Reason with numbers folded to '#', so counts group by kind ("only # observed points")."""
    return re.sub(r"\d+(\.\d+)?", "#", reason)[:160]


def by_visib(rows: list[dict], bins=VISIB_BINS) -> list[dict]:
    from . import metrics as M

    out = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = [r for r in rows if lo <= visib(r) < hi or (hi == bins[-1] and visib(r) == hi)]
        diam = np.array([float(r.get("diameter_m") or 1.0) for r in sel])
        add_s = values(sel, "add_s_m")
        out.append({"lo": lo, "hi": hi, "n": len(sel),
                    "add_s_recall_0.1": _nan(M.recall_at(add_s, diam, 0.1)) if sel else None,
                    "add_s_auc": _nan(M.auc(add_s)) if sel else None,
                    "adds_auc": _nan(M.auc(values(sel, "adds_m"))) if sel else None})
    return out


def pareto_front(points: dict[str, tuple[float, float]]) -> list[str]:
    """Keys not dominated in (lower latency, higher accuracy); points: key -> (latency, accuracy)."""
    front = []
    for k, (lat, acc) in points.items():
        if lat is None or acc is None:
            continue
        dominated = any(l2 is not None and a2 is not None and l2 <= lat and a2 >= acc and (l2 < lat or a2 > acc)
                        for k2, (l2, a2) in points.items() if k2 != k)
        if not dominated:
            front.append(k)
    return sorted(front, key=lambda k: points[k][0])


def summarize(run, image_width: int | None = None) -> dict[str, Any]:
    """The summary dict (schema in the module doc) of a ProfileRun."""
    import cellpose6d

    cfg = run.config
    results = [r for r in run.records if r["type"] == "result"]
    frames_rec = [r for r in run.records if r["type"] == "frame"]
    rows = instance_rows(results)
    if image_width is None:
        image_width = _image_width(cfg)
    by_combo_res: dict[str, list[dict]] = defaultdict(list)
    by_combo_rows: dict[str, list[dict]] = defaultdict(list)
    for r in results:
        by_combo_res[r["combo"]].append(r)
    for r in rows:
        by_combo_rows[r["combo"]].append(r)
    combos = []
    skipped = [{"combination": k, "reason": v} for k, v in run.skipped.items()]
    for c in cfg.combinations():
        res = by_combo_res.get(c.key, [])
        crow = by_combo_rows.get(c.key, [])
        n_fail = sum(1 for r in res if r.get("error"))
        if c.key in run.skipped:
            status = "skipped"
        elif res and n_fail == len(res):
            status = "failed"
            reason = Counter(fold_reason(r["error"]) for r in res).most_common(1)[0][0]
            skipped.append({"combination": c.key, "reason": f"failed on every frame: {reason}"})
        elif n_fail:
            status = "partial"
        else:
            status = "ok"
        head = [r for r in crow if visib(r) >= cfg.visib_min]
        fails = Counter(fold_reason(r["reason"]) for r in crow if not r["detected"] and r.get("reason"))
        per_obj = {}
        for oid in sorted({r["obj_id"] for r in crow}):
            sel = [r for r in head if r["obj_id"] == oid]
            a = accuracy(sel, image_width)
            a["refine_median_ms"] = stats(r["refine_ms"] for r in sel if r["detected"])["median"]
            a["bop"] = bop_recalls(res, image_width, obj_id=oid)
            per_obj[str(oid)] = a
        acc, acc_all = accuracy(head, image_width), accuracy(crow, image_width)
        acc["bop"] = acc_all["bop"] = bop_recalls(res, image_width)  # over BOP's targets, not visib_min
        combos.append({
            "key": c.key, "estimator": c.estimator, "refiner": c.refiner, "iterations": c.iterations,
            "status": status, "n_frames": len(res), "n_frames_failed": n_fail,
            "accuracy": acc, "accuracy_all": acc_all,
            "latency_ms": latency(res, crow),
            "memory": {"rss_max_mb": max((r.get("rss_mb") or 0.0 for r in res), default=None)},
            "failures": dict(fails.most_common()),
            "per_object": per_obj,
            "by_visib": by_visib(crow),
        })
    # Oracle estimators (GT poses) are references, not choices a cell can make: off the front.
    pts = {c["key"]: (c["latency_ms"]["per_frame"]["total"]["median"], c["accuracy"]["add_s_recall"]["0.1"])
           for c in combos if c["status"] in ("ok", "partial") and c["estimator"].split("(")[0] not in ORACLES}
    any_rows = by_combo_rows[next(iter(by_combo_rows))] if by_combo_rows else []
    n_gt = len({(r["frame"], r["gt_index"]) for r in any_rows})
    n_head = len({(r["frame"], r["gt_index"]) for r in any_rows if visib(r) >= cfg.visib_min})
    name, split = dataset_name_split(cfg.dataset)
    return {
        "schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION, "schema_minor": SCHEMA_MINOR,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "cellpose6d_version": getattr(cellpose6d, "__version__", "?"), "engine": run.engine,
        "config": cfg.to_dict(),
        "dataset": {"root": cfg.dataset, "name": name, "split": split, "n_frames": len(run.frames),
                    "frames": list(run.frames), "n_gt_instances": n_gt, "n_gt_headline": n_head},
        "headline": {"visib_min": cfg.visib_min, "metric": "add_s_recall_0.1", "latency": "frame_total_median_ms"},
        "combinations": combos, "skipped": skipped, "pareto": pareto_front(pts),
        "overhead": overhead(frames_rec, run.wall_s, run.metric_workers),
        "segmentation": segmentation(frames_rec),
        "peak_rss_mb": max((r.get("peak_rss_mb") or 0.0 for r in frames_rec), default=None),
        "files": {},
    }


def segmentation(frames_rec: list[dict]) -> dict[str, Any] | None:
    """The segment stage's instance-segmentation figures over the frames (``eval.segmentation``:
    recall, precision, class accuracy, mean IoU, ms; NaN -> None), or None with GT masks."""
    latest = {r["frame"]: r["segmentation"] for r in frames_rec if r.get("segmentation")}
    if not latest:
        return None
    from .segmentation import SegCounts

    total = SegCounts()
    for d in latest.values():
        total.add(SegCounts(**d))
    return {k: (_nan(v) if isinstance(v, float) else v) for k, v in total.summary().items()}


def overhead(frames_rec: list[dict], wall_s: float, metric_workers: int = 0) -> dict[str, Any]:
    """Where the profiling time went (s). ``frames_wall_s``: the pipeline process's time on
    the frames (stages, bookkeeping, and metrics computed in that process); ``metrics_s``:
    metric computation (incl. VSD renders) wherever it ran: in a metric worker it overlaps the
    next frame's pipeline and is not part of ``frames_wall_s``; ``metrics_wait_s``: the time
    the pipeline process was blocked waiting for worker results (incl. the drain after the
    last frame). ``overhead_frac`` = (total - pipeline stages) / total with total = frame wall
    + load + wait: everything that is not the pipeline (data loading, metrics in-process or
    waited for, bookkeeping). ``instrumentation_frac`` = bookkeeping / frame wall: the
    timing / copying / recording cost alone (excludes metrics and I/O). ``metric_workers``:
    metric worker processes of this run (0 = in-process)."""
    fw = sum(r["wall_ms"] for r in frames_rec) / 1e3
    st = sum(r["stage_ms"] for r in frames_rec) / 1e3
    me = sum(r["metrics_ms"] for r in frames_rec) / 1e3
    me_inline = sum(r["metrics_ms"] for r in frames_rec if not r.get("metrics_in_worker")) / 1e3
    wait = sum(r.get("metrics_wait_ms", 0.0) for r in frames_rec) / 1e3
    ld = sum(r.get("load_ms", 0.0) for r in frames_rec) / 1e3
    book = max(0.0, fw - st - me_inline)
    tot = fw + ld + wait
    return {"wall_s": float(wall_s), "frames_wall_s": fw, "load_s": ld, "stage_s": st, "metrics_s": me,
            "metrics_wait_s": wait, "bookkeeping_s": book, "overhead_frac": (tot - st) / tot if tot > 0 else None,
            "instrumentation_frac": book / fw if fw > 0 else None, "target_frac": OVERHEAD_TARGET,
            "metric_workers": int(metric_workers)}


def metrics_where(n: int) -> str:
    """Where the metrics of a run with ``n`` metric workers were computed, in words."""
    return "in the pipeline's process" if n == 0 else f"in {n} worker process{'es' if n > 1 else ''}"


def _image_width(cfg) -> int:
    try:
        from ..data.bop import BopDataset

        ds = BopDataset(cfg.dataset, load_rgb=False, load_masks=False)
        return int(ds[0].frame.intrinsics.width) if len(ds) else 640
    except Exception:  # noqa: BLE001 - only used for MSPD threshold scaling
        return 640



def _method_name(key: str) -> str:
    """bop_toolkit parses METHOD_DATASET-SPLIT.csv: no '_' in METHOD."""
    return re.sub(r"[^A-Za-z0-9.+-]", "-", key.replace("/", "+").replace("@", "-it"))


# ----------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------
def write_per_instance_csv(rows: list[dict], path: Path) -> Path:
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=INSTANCE_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r[k]) for k in INSTANCE_COLUMNS})
    return Path(path)


def write_bop_csvs(run, out_dir: Path) -> dict[str, str]:
    """One bop_toolkit results CSV per combination (estimates of detected instances, first
    sample, plus unmatched hypotheses); ``time`` = that image's pipeline seconds (all STAGES)."""
    from ..data.bop import ResultRow, write_results_csv

    name, split = dataset_name_split(run.config.dataset)
    by_combo: dict[str, list] = defaultdict(list)
    for r in run.records:
        if r["type"] != "result" or r.get("error"):
            continue
        t_s = sum(r["stage_ms"].get(k, 0.0) for k in STAGES) / 1e3
        ests = [(i["obj_id"], i["score"], i["T_est"]) for i in r["instances"]
                if i["detected"] and i.get("sample", 0) == 0]
        ests += [(x["obj_id"], x["score"], x["T_est"]) for x in r.get("extra", [])]
        for oid, score, T in ests:
            T = np.asarray(T, dtype=np.float64).reshape(4, 4)
            by_combo[r["combo"]].append(ResultRow(r["scene_id"], r["im_id"], int(oid), float(score),
                                                  T[:3, :3], T[:3, 3], t_s))
    out = {}
    for c in run.config.combinations():
        if c.key in run.skipped:
            continue
        p = out_dir / "bop" / f"{_method_name(c.key)}_{name}-{split}.csv"
        write_results_csv(p, by_combo.get(c.key, []))
        out[c.key] = str(p)
    return out


def _fmt(x: Any, pct: bool = False, nd: int = 1) -> str:
    if x is None:
        return "–"
    return f"{100 * x:.{nd}f}" if pct else f"{x:.{nd}f}"


def key_table(summary: dict) -> list[list[str]]:
    """Rows of the key table (header first): accuracy at visib >= visib_min and latency."""
    hdr = ["combination", "status", "n", "ADD(-S)@.02d", "@.05d", "@0.1d", "ADD-S AUC", "ADD(S) AUC", "5°5cm",
           "2D@5px", "AR_BOP", "frame ms (med/p95)", "refine ms/obj (med/p95)", "RSS MiB"]
    out = [hdr]
    for c in summary["combinations"]:
        a, L = c["accuracy"], c["latency_ms"]
        bop = a.get("bop") or {}
        f, o = L["per_frame"]["total"], L["per_object"]["refine"]
        out.append([c["key"], c["status"], str(a["n"]),
                    _fmt(a["add_s_recall"]["0.02"], True), _fmt(a["add_s_recall"]["0.05"], True),
                    _fmt(a["add_s_recall"]["0.1"], True), _fmt(a["adds_auc"], True), _fmt(a["add_s_auc"], True),
                    _fmt(a["deg5cm5"], True), _fmt(a["proj2d_5px"], True), _fmt(bop.get("ar"), True),
                    f"{_fmt(f['median'])} / {_fmt(f['p95'])}", f"{_fmt(o['median'], nd=2)} / {_fmt(o['p95'], nd=2)}",
                    _fmt(c["memory"]["rss_max_mb"], nd=0)])
    return out


def markdown_table(rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(lines)


def _html_table(rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in rows[0])
    b = "".join("<tr>" + "".join(f"<td>{html.escape(x)}</td>" for x in r) + "</tr>" for r in rows[1:])
    return f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"


def write_html(summary: dict, plots: dict[str, str], path: Path, extra_sections: list[tuple[str, str]] = ()) -> Path:
    """Self-contained report: tables + PNGs embedded as base64 data URIs."""
    cfg = summary["config"]
    ov = summary["overhead"]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>cellpose6d profile</title><style>",
        "body{font-family:sans-serif;margin:2em;max-width:1300px}table{border-collapse:collapse;font-size:13px}",
        "td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}td:first-child{text-align:left}",
        "th{background:#eee}img{max-width:100%;border:1px solid #ddd;margin:6px 0}code{background:#f4f4f4}",
        "</style></head><body>",
        "<h1>cellpose6d profile</h1>",
        f"<p>dataset <code>{html.escape(cfg['dataset'])}</code> ({summary['dataset']['n_frames']} frames, "
        f"{summary['dataset']['n_gt_instances']} GT instances, {summary['dataset']['n_gt_headline']} with "
        f"visib_fract &ge; {cfg['visib_min']}), objects <code>{html.escape(cfg['objects'])}</code>, masks "
        f"<code>{cfg['masks']}</code>, seed {cfg['seed']}, engine {summary['engine']}; "
        f"schema {summary['schema']} v{summary['schema_version']}.{summary['schema_minor']}.</p>",
        f"<h2>Key table</h2><p>Accuracy over GT instances with visib_fract &ge; {cfg['visib_min']}; "
        "latency = the pipeline's stages per frame (segment to collide), refine per object.</p>",
        _html_table(key_table(summary)),
        f"<p>Pareto front (accuracy ADD(-S)@0.1d vs median frame latency): "
        f"{html.escape(', '.join(summary['pareto']) or '–')}</p>",
    ]
    if summary["skipped"]:
        parts.append("<h2>Skipped combinations</h2><ul>" + "".join(
            f"<li><b>{html.escape(s['combination'])}</b>: {html.escape(s['reason'])}</li>"
            for s in summary["skipped"]) + "</ul>")
    parts.append(
        "<h2>Profiler overhead</h2>"
        f"<p>frames wall {ov['frames_wall_s']:.2f} s + loading {ov['load_s']:.2f} s + waiting for metric "
        f"workers {ov['metrics_wait_s']:.2f} s; pipeline stages {ov['stage_s']:.2f} s, metrics "
        f"{ov['metrics_s']:.2f} s ({metrics_where(ov['metric_workers'])}), bookkeeping "
        f"{ov['bookkeeping_s']:.3f} s. "
        f"Non-pipeline share {_fmt(ov['overhead_frac'], True)} %, instrumentation alone "
        f"{_fmt(ov['instrumentation_frac'], True, 2)} % (target &lt; {100 * ov['target_frac']:.0f} %). "
        f"Peak RSS {_fmt(summary['peak_rss_mb'], nd=0)} MiB.</p>")
    sg = summary.get("segmentation")
    if sg:
        parts.append(
            "<h2>Segmentation</h2><p>Segment stage vs GT visible masks (IoU &ge; 0.5, parts with visib_fract "
            f"&ge; 0.3 required): recall {_fmt(sg['recall'], True)} %, precision {_fmt(sg['precision'], True)} %, "
            f"class accuracy {_fmt(sg['class_accuracy'], True)} %, mean IoU {_fmt(sg['mean_iou'], nd=3)}, "
            f"mask AP {_fmt(sg.get('ap'), True)} (AP50 {_fmt(sg.get('ap50'), True)}, class-agnostic "
            f"{_fmt(sg.get('ap50_agnostic'), True)}), "
            f"{_fmt(sg['ms_median'])} ms per frame (median) over {sg['n_required']} required parts.</p>")
    for title, body in extra_sections:
        parts.append(f"<h2>{html.escape(title)}</h2>{body}")
    for name, p in plots.items():
        data = base64.b64encode(Path(p).read_bytes()).decode()
        parts.append(f"<h3>{html.escape(name.replace('_', ' '))}</h3><img src='data:image/png;base64,{data}'>")
    fails = [[c["key"], html.escape("; ".join(f"{k}: {v}" for k, v in list(c["failures"].items())[:6]) or "–")]
             for c in summary["combinations"]]
    parts.append("<h2>Failures by reason</h2>" + _html_table([["combination", "reasons (count)"]] + fails))
    parts.append("</body></html>")
    Path(path).write_text("\n".join(parts))
    return Path(path)


def write_report(run, out_dir: str | Path, plots: bool = True, extend=None) -> dict:
    """Write every output of ``run`` into ``out_dir``; returns the summary dict.

    ``extend(summary, rows, plot_dir)``: optional hook of a study (``study.run_basin_study``)
    that adds its entries to the summary and returns (html sections [(title, html)], its plots
    {name: PNG path} replacing the profile plots, or None to keep them); ``plot_dir`` is None
    when ``plots`` is off. Instance-segmentation figures of the segment stage belong in the
    same place: a hook reading the frame records."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(run)
    rows = instance_rows(run.records)
    files: dict[str, Any] = {"summary": str(out_dir / "summary.json"),
                             "per_instance": str(write_per_instance_csv(rows, out_dir / "per_instance.csv"))}
    files["bop_csv"] = write_bop_csvs(run, out_dir)
    extra: list[tuple[str, str]] = []
    plot_paths: dict[str, str] | None = None
    plot_dir = out_dir / "plots" if plots else None
    if extend is not None:
        extra, plot_paths = extend(summary, rows, plot_dir)
    if plots and plot_paths is None:
        from . import plots as P

        plot_paths = P.profile_plots(summary, rows, plot_dir)
    files["plots"] = plot_paths or {}
    files["report"] = str(write_html(summary, files["plots"], out_dir / "report.html", extra))
    summary["files"] = files
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False, default=json_default) + "\n")
    (out_dir / "key_table.md").write_text(markdown_table(key_table(summary)) + "\n")
    return summary
