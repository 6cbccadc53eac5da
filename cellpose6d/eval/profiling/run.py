"""``run_profile``: every (estimator, refiner[, iterations]) combination of a ProfileConfig on
the same frames through the product pipeline's stages, on an engine, resumable; the report
(``cellpose6d.eval.report``) is written from its records."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cache import ResultCache
from .spec import ProfileConfig


@dataclass
class ProfileRun:
    """What ``run_profile`` returns: the records of the selected frames and combinations,
    skipped combinations (key -> reason), the selected frame indices, wall time (s), the
    report summary (None when ``write_report=False``), and the number of metric worker
    processes this run used (0 = metrics in the pipeline's process)."""

    config: ProfileConfig
    records: list[dict]
    skipped: dict[str, str]
    frames: list[int]
    wall_s: float
    summary: dict | None = None
    out_dir: Path | None = None
    engine: str = "serial"
    metric_workers: int = 0


def select_frames(n_total: int, max_frames: int | None) -> list[int]:
    """Indices of an evenly spaced, deterministic subset (all when max_frames is None)."""
    if max_frames is None or max_frames >= n_total:
        return list(range(n_total))
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, int(max_frames))})


def plan(cfg: ProfileConfig, done: set[tuple[int, str]], n_total: int,
         skipped: dict[str, str]) -> tuple[list[int], dict[int, list[str]]]:
    """(selected frames, frame -> combination keys still to compute)."""
    frames = select_frames(n_total, cfg.max_frames)
    keys = [c.key for c in cfg.combinations() if c.key not in skipped]
    todo = {}
    for f in frames:
        missing = [k for k in keys if (f, k) not in done]
        if missing:
            todo[f] = missing
    return frames, todo


def run_profile(cfg: ProfileConfig, out_dir: str | Path, engine: str = "serial", address: str | None = None,
                resume: bool = False, write_report: bool = True, progress: bool = True,
                workers: int | None = None, plots: bool = True) -> ProfileRun:
    """Profile every combination of ``cfg`` on the dataset; results go to ``out_dir``.

    engine: "serial" (this process) or "ray" (frames spread over a Ray cluster: ``address``
    of an existing cluster, else a local one with ``workers`` CPUs). ``resume`` reuses
    ``out_dir/cache.jsonl`` and computes only missing (frame, combination) entries.
    ``write_report`` / ``plots``: write the report files / its PNGs (plots cost a few seconds).
    ``cfg.metric_workers``: serial engine only (see ``engines.SerialEngine``).
    Raises DatasetError when the dataset is not BOP; failing combinations are reported, not raised.
    """
    from ...data.bop import BopDataset
    from .engines import get_engine

    t_run = time.perf_counter()
    out_dir = Path(out_dir)
    n_total = len(BopDataset(cfg.dataset))  # fails fast on a folder that is not BOP
    with get_engine(engine, address=address, workers=workers) as eng:
        cache = ResultCache(out_dir, cfg, resume)
        skipped = eng.open(cfg)
        frames, todo = plan(cfg, cache.done(), n_total, skipped)
        eng.run(todo, cache.append, progress=progress)
        metric_workers = eng.metric_workers
    keys = {c.key for c in cfg.combinations()}
    fset = set(frames)
    latest: dict[tuple, dict] = {}
    for n, r in enumerate(cache.records):
        if r.get("frame") not in fset:
            continue
        if r["type"] == "result" and r.get("combo") in keys:
            latest[("result", r["frame"], r["combo"])] = r  # last one wins
        elif r["type"] == "frame":  # all kept: each is work done (a resumed frame has two)
            latest[("frame", r["frame"], str(n))] = r
    records = sorted(latest.values(), key=lambda r: (r["frame"], r["type"] != "result", r.get("combo") or ""))
    run = ProfileRun(cfg, records, skipped, frames, time.perf_counter() - t_run, out_dir=out_dir, engine=engine,
                     metric_workers=metric_workers)
    if write_report:
        from ..report import write_report as _write

        run.summary = _write(run, out_dir, plots=plots)
    return run

