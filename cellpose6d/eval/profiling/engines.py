"""Execution engines of the profiler: where ``profile_sample`` runs.

- ``SerialEngine``: this process, frame after frame. With ``metric_workers`` N >= 1 the
  metrics of frame k are computed in N spawned worker processes (niced, one thread each)
  while this process runs the pipeline of frame k+1; at most N frames wait for their
  metrics while a pipeline runs (memory stays flat). The worker builds its model caches once
  from ``cfg.objects``; per frame it gets only the poses, GT poses, depth and intrinsics
  (``MetricTask``) and returns the error values. Time this process spends blocked on them
  (including the drain after the last frame) is recorded per frame as ``metrics_wait_ms``.
- ``RayEngine``: one actor per CPU slot of a Ray cluster (a local one by default, or the
  cluster at ``address``); each actor builds the stages once and profiles whole frames, so
  a frame's combinations stay paired inside one process. Results are identical to the
  serial engine because every stage call is seeded from (seed, frame, stage), not from the
  order frames are processed in. Ray is an optional extra: ``pip install 'cellpose6d[ray]'``.
  On a multi-node cluster the dataset and object paths must be readable by every node and
  cellpose6d installed there (or shipped with a Ray runtime_env).

Engine protocol (context manager)::

    with get_engine("serial") as eng:
        skipped = eng.open(cfg)                 # build stages; {combination key: reason}
        eng.run(todo, sink, progress=True)      # todo: {frame index: [combination keys]}
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterator

from tqdm import tqdm

from ...errors import ConfigError
from ..scoring import MetricContext, MetricTask, score_task
from .frame import PendingFrame, finish_frame, pipeline_sample, profile_sample
from .spec import ProfileConfig
from .stages import Stages

Sink = Callable[[list[dict]], None]
# Set in a metric worker's environment before it starts (so before numpy / Open3D / torch load
# their thread pools): one thread each, next to the pipeline's --threads.
WORKER_ENV = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")}
WORKER_NICE = 10  # niceness added to a metric worker: next to the pipeline it gets ~1/10 of a contended core
_worker_ctx: MetricContext | None = None  # a metric worker's context (built by _init_metric_worker)


def _stamp(recs: list[dict], load_ms: float) -> list[dict]:
    for r in recs:
        if r.get("type") == "frame":
            r["load_ms"] = load_ms
    return recs


def _load(ds, index: int) -> tuple[object, float]:
    t0 = time.perf_counter()
    sample = ds[index]
    return sample, (time.perf_counter() - t0) * 1e3


def profile_frame_at(stages: Stages, ds, index: int, keys: list[str]) -> list[dict]:
    """Load sample ``index`` of BopDataset ``ds`` and profile combinations ``keys`` on it."""
    sample, load_ms = _load(ds, index)
    return _stamp(profile_sample(stages, sample, index, keys), load_ms)


def pipeline_frame_at(stages: Stages, ds, index: int, keys: list[str]) -> PendingFrame:
    """``profile_frame_at`` without the metrics (``pipeline_sample``)."""
    sample, load_ms = _load(ds, index)
    pending = pipeline_sample(stages, sample, index, keys)
    _stamp(pending.records, load_ms)
    return pending


def metric_worker_count(cfg: ProfileConfig) -> int:
    """``cfg.metric_workers``, or by default 1 when this process may run on more CPUs than the
    pipeline's ``num_threads`` (a spare core for the metrics), else 0."""
    if cfg.metric_workers is not None:
        return int(cfg.metric_workers)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 1 if cpus > max(1, int(cfg.num_threads)) else 0


@contextlib.contextmanager
def _environ(env: dict[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def start_metric_pool(cfg: ProfileConfig, n: int) -> ProcessPoolExecutor:
    """``n`` spawned metric worker processes (spawn, not fork: forking a process with Open3D /
    torch threads is unsafe) with ``WORKER_ENV`` in their environment, niced by
    ``WORKER_NICE``; each builds a ``MetricContext`` of ``cfg`` (one ray-casting thread).
    Returns once they have started, so their start-up is not counted in any frame."""
    with _environ(WORKER_ENV):
        pool = ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_metric_worker, initargs=(cfg.to_dict(),))
        # the executor starts a process per submission: now, with WORKER_ENV set
        started = [pool.submit(os.getpid) for _ in range(n)]
    try:
        for f in started:
            f.result()
    except BrokenProcessPool as e:
        pool.shutdown(wait=False, cancel_futures=True)
        raise ConfigError("a metric worker process failed to start (its error is printed above); a script that "
                          "profiles with metric workers needs an `if __name__ == '__main__':` guard (spawned "
                          "processes import the main module), else use metric_workers=0 / --metric-workers 0") from e
    return pool


def _init_metric_worker(cfg_dict: dict) -> None:
    global _worker_ctx
    os.nice(WORKER_NICE)
    cfg = ProfileConfig.from_dict({**cfg_dict, "num_threads": 1})
    _worker_ctx = MetricContext(cfg)
    if cfg.bop_metrics:  # VSD ray-casts with Open3D: imported at start-up, as the pipeline's process has it
        import open3d  # noqa: F401


def _score_in_worker(task: MetricTask) -> tuple[list[dict], float]:
    assert _worker_ctx is not None, "not a metric worker"
    return score_task(_worker_ctx, task)


class SerialEngine:
    name = "serial"

    def __init__(self) -> None:
        self.stages: Stages | None = None
        self._ds = None
        self._pool: ProcessPoolExecutor | None = None
        self.metric_workers = 0

    def __enter__(self) -> "SerialEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self, cfg: ProfileConfig) -> dict[str, str]:
        from ...data.bop import BopDataset

        self.stages = Stages(cfg)  # before any worker: a missing built-in library is generated here, once
        self._ds = BopDataset(cfg.dataset)
        self.metric_workers = metric_worker_count(cfg)
        return self.stages.skipped()

    def run(self, todo: dict[int, list[str]], sink: Sink, progress: bool = True) -> None:
        if self.stages is None:
            raise ConfigError("engine not opened; call open(cfg) first")
        frames = tqdm(sorted(todo), desc="profile", unit="frame", disable=not progress)
        if not self.metric_workers or not todo:
            for f in frames:
                sink(profile_frame_at(self.stages, self._ds, f, todo[f]))
            return
        if self._pool is None:  # started on first use: a resume with nothing left starts none
            self._pool = start_metric_pool(self.stages.cfg, self.metric_workers)
        pool = self._pool
        in_flight: deque[tuple[PendingFrame, Future]] = deque()

        def collect() -> None:  # the oldest frame; blocks until its metrics are back
            pending, fut = in_flight.popleft()
            t0 = time.perf_counter()
            outcomes, metrics_ms = fut.result()
            sink(finish_frame(pending, outcomes, metrics_ms, (time.perf_counter() - t0) * 1e3, in_worker=True))

        for f in frames:
            pending = pipeline_frame_at(self.stages, self._ds, f, todo[f])
            in_flight.append((pending, pool.submit(_score_in_worker, pending.task)))
            while in_flight and (len(in_flight) > self.metric_workers or in_flight[0][1].done()):
                collect()
        while in_flight:
            collect()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self.stages, self._ds, self._pool = None, None, None


class _Worker:
    """Ray actor body: stages built once per actor process."""

    def __init__(self, cfg_dict: dict) -> None:
        from ...data.bop import BopDataset

        self.stages = Stages(ProfileConfig.from_dict(cfg_dict))
        self.ds = BopDataset(self.stages.cfg.dataset)

    def skipped(self) -> dict[str, str]:
        return self.stages.skipped()

    def run(self, index: int, keys: list[str]) -> list[dict]:
        return profile_frame_at(self.stages, self.ds, index, keys)


class RayEngine:
    """Frames spread over Ray actors (``workers`` of them; default: the cluster's CPUs)."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        try:
            import ray  # noqa: F401
        except ImportError as e:
            raise ConfigError("--engine ray needs Ray, which is not installed; install the optional extra "
                              "with `pip install 'cellpose6d[ray]'` or use --engine serial") from e
        self.address, self.workers = address, workers
        self.metric_workers = 0  # each actor computes its frames' metrics itself
        self._started = False
        self._actors: list = []

    def __enter__(self) -> "RayEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self, cfg: ProfileConfig) -> dict[str, str]:
        import ray

        if cfg.metric_workers:
            raise ConfigError("metric workers are for --engine serial; Ray actors compute their frames' metrics "
                              "themselves (leave --metric-workers unset or 0)")
        if not ray.is_initialized():
            kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            if self.address:
                ray.init(address=self.address, **kw)
            else:
                ray.init(num_cpus=self.workers, **kw)
            self._started = True
        n = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        actor_cls = ray.remote(num_cpus=1)(_Worker)
        self._actors = [actor_cls.remote(cfg.to_dict()) for _ in range(n)]
        return ray.get(self._actors[0].skipped.remote())

    def run(self, todo: dict[int, list[str]], sink: Sink, progress: bool = True) -> None:
        from ray.util import ActorPool

        if not self._actors:
            raise ConfigError("engine not opened; call open(cfg) first")
        pool = ActorPool(self._actors)
        jobs = [(f, todo[f]) for f in sorted(todo)]
        with tqdm(total=len(jobs), desc="profile[ray]", unit="frame", disable=not progress) as bar:
            for recs in pool.map_unordered(lambda a, j: a.run.remote(*j), jobs):
                sink(recs)
                bar.update(1)

    def close(self) -> None:
        import ray

        for a in self._actors:
            ray.kill(a)
        self._actors = []
        if self._started and ray.is_initialized():
            ray.shutdown()
        self._started = False


ENGINES = ("serial", "ray")


def get_engine(name: str, address: str | None = None, workers: int | None = None):
    """Engine by name ("serial" or "ray"); ConfigError for anything else or when Ray is missing."""
    if name == "serial":
        if address:
            raise ConfigError("--address is only meaningful with --engine ray")
        return SerialEngine()
    if name == "ray":
        return RayEngine(address=address, workers=workers)
    raise ConfigError(f"unknown engine {name!r}; expected one of {ENGINES}")
