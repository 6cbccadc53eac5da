"""Resumable record store of a profile run: ``cache.jsonl`` in the output folder."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import ConfigError
from .spec import ProfileConfig

CACHE_VERSION = 1


class ResultCache:
    """Append-only JSONL of records in ``out_dir/cache.jsonl``; line 1 is a header with the
    config fingerprint and the stages seen so far. A truncated line (interrupted write) is
    ignored. Resuming with other shared settings, or with a stage label whose name/params
    changed, raises ConfigError (the cached entries would not be comparable)."""

    def __init__(self, out_dir: str | Path, cfg: ProfileConfig, resume: bool) -> None:
        self.path = Path(out_dir) / "cache.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fingerprint = cfg.fingerprint()
        self.stages = cfg.stage_fingerprints()
        self.records: list[dict] = []
        lines: list[str] = []
        if resume and self.path.is_file():
            lines = self._load()
        header = {"type": "header", "version": CACHE_VERSION, "fingerprint": self.fingerprint,
                  "stages": self.stages, "config": cfg.to_dict()}
        # Rewritten whole: merged header, and no torn tail so new lines start on a fresh line.
        self.path.write_text(json.dumps(header, default=str) + "\n" + "".join(g + "\n" for g in lines))

    def _load(self) -> list[str]:
        lines = self.path.read_text().splitlines()
        good = []
        for n, line in enumerate(lines):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # interrupted write
            if n == 0:
                if rec.get("type") != "header" or rec.get("version") != CACHE_VERSION:
                    raise ConfigError(f"{self.path}: not a cellpose6d profile cache (version {CACHE_VERSION})")
                if rec.get("fingerprint") != self.fingerprint:
                    raise ConfigError(
                        f"{self.path}: made with a different configuration (dataset, objects, masks, seed, BOP "
                        "metrics or segmenter changed); use another --out or run without --resume")
                old = rec.get("stages", {})
                changed = [k for k in old if k in self.stages and old[k] != self.stages[k]]
                if changed:
                    raise ConfigError(f"{self.path}: stages {changed} have other names/parameters than in the "
                                      "cached run; give the variant a new label or run without --resume")
                self.stages = {**old, **self.stages}
                continue
            good.append(line)
            self.records.append(rec)
        return good

    def done(self) -> set[tuple[int, str]]:
        """(frame index, combination key) pairs already computed."""
        return {(r["frame"], r["combo"]) for r in self.records if r.get("type") == "result"}

    def append(self, recs: list[dict]) -> None:
        lines = [json.dumps(r, default=json_default) for r in recs]
        with self.path.open("a") as fh:
            fh.write("".join(line + "\n" for line in lines))
            fh.flush()
            os.fsync(fh.fileno())
        self.records.extend(json.loads(line) for line in lines)  # as a resumed run reads them


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for the profiler's records and summaries: numpy scalars and
    arrays as Python numbers and lists, anything else as its string."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)

