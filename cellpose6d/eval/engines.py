"""Execution engines of the profiler: where ``profile_sample`` runs.

- ``SerialEngine``: this process, frame after frame.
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

import time
from typing import Callable

from tqdm import tqdm

from ..errors import ConfigError
from .profile import ProfileConfig, Stages, profile_sample

Sink = Callable[[list[dict]], None]


def _stamp(recs: list[dict], load_ms: float) -> list[dict]:
    for r in recs:
        if r.get("type") == "frame":
            r["load_ms"] = load_ms
    return recs


def profile_frame_at(stages: Stages, ds, index: int, keys: list[str]) -> list[dict]:
    """Load sample ``index`` of BopDataset ``ds`` and profile combinations ``keys`` on it."""
    t0 = time.perf_counter()
    sample = ds[index]
    load_ms = (time.perf_counter() - t0) * 1e3
    return _stamp(profile_sample(stages, sample, index, keys), load_ms)


class SerialEngine:
    name = "serial"

    def __init__(self) -> None:
        self.stages: Stages | None = None
        self._ds = None

    def __enter__(self) -> "SerialEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self, cfg: ProfileConfig) -> dict[str, str]:
        from ..data.bop import BopDataset

        self.stages = Stages(cfg)
        self._ds = BopDataset(cfg.dataset)
        return self.stages.skipped()

    def run(self, todo: dict[int, list[str]], sink: Sink, progress: bool = True) -> None:
        if self.stages is None:
            raise ConfigError("engine not opened; call open(cfg) first")
        for f in tqdm(sorted(todo), desc="profile", unit="frame", disable=not progress):
            sink(profile_frame_at(self.stages, self._ds, f, todo[f]))

    def close(self) -> None:
        self.stages, self._ds = None, None


class _Worker:
    """Ray actor body: stages built once per actor process."""

    def __init__(self, cfg_dict: dict) -> None:
        from ..data.bop import BopDataset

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
        self._started = False
        self._actors: list = []

    def __enter__(self) -> "RayEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self, cfg: ProfileConfig) -> dict[str, str]:
        import ray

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
