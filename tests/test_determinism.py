"""Bitwise repeatability and thread safety of the Pipeline.

Same frame, same config -> the same poses, scores, verification, grasps and grasp_ready, bit
for bit: call after call in one Pipeline, between two fresh Pipelines, and with two Pipelines
running at once in two threads (Open3D's thread count and RNG are process-global; the point
stages pin and seed them under a process-wide lock). One Pipeline shared by two threads is
refused with a ConcurrencyError.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.config import PipelineConfig, StageConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.errors import ConcurrencyError
from cellpose6d.estimate.base import Estimator
from cellpose6d.objects.library import load_builtin

CALLS = 5  # per Pipeline
THREAD_CALLS = 2  # per thread


def _classical() -> PipelineConfig:
    return PipelineConfig(segmenter=StageConfig("classical"), estimator=StageConfig("fpfh"),
                          refiner=StageConfig("icp-p2l"), fallback_estimator=None, fallback_max_violation=None)


CONFIGS = {"product_default": PipelineConfig.product_default, "classical": _classical}


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


@pytest.fixture(scope="module")
def sample(lib):
    cfg = SynthConfig(min_parts=3, max_parts=3)
    return next(iter(iter_synth_frames(lib, n_frames=1, seed=11, config=cfg)))


@pytest.fixture(scope="module")
def cell(sample):
    return default_cell().with_camera(sample.frame.intrinsics, sample.frame.T_base_cam)


def _b(x) -> bytes:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64)).tobytes()


def signature(results: list[cp.PoseResult]) -> list[tuple]:
    """Everything a cell controller reads from the results, as exact bytes / values."""
    out = []
    for r in results:
        v = r.verification
        out.append((
            r.obj_id, r.instance_id, r.estimator, _b(r.T_cam_obj),
            None if r.T_base_obj is None else _b(r.T_base_obj), _b(r.score),
            None if v is None else _b([v.inlier_fraction, v.free_space_violation, v.coverage, v.score]),
            None if r.fit is None else _b([r.fit.fitness, r.fit.inlier_rmse]),
            r.collision_free, _b(r.penetration_m), r.grasp_ready,
            tuple((_b(g.T_cam_tcp), None if g.T_base_tcp is None else _b(g.T_base_tcp),
                   _b([g.width, g.clearance, g.approach_angle, g.score]), g.grasp_index) for g in r.grasps),
        ))
    return out


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def runs(request, lib, cell, sample):
    """Two fresh Pipelines of one config and CALLS signatures from each, serially."""
    pipes = [cp.Pipeline(lib, cell, CONFIGS[request.param]()) for _ in range(2)]
    sigs = [[signature(p(sample.frame)) for _ in range(CALLS)] for p in pipes]
    return request.param, pipes, sigs


def test_repeated_calls_and_fresh_pipelines_are_bitwise_equal(runs, sample):
    name, _, sigs = runs
    ref = sigs[0][0]
    assert len(ref) >= 2, f"{name}: expected parts found in a 3-part frame, got {len(ref)}"
    assert any(s[11] for s in ref), f"{name}: expected at least one part with grasps to compare"
    for k, per_pipe in enumerate(sigs):
        for i, s in enumerate(per_pipe):
            assert s == ref, f"{name}: pipeline {k} call {i} differs from pipeline 0 call 0"


def test_two_pipelines_in_two_threads_give_the_serial_results(runs, sample):
    name, pipes, sigs = runs
    ref = sigs[0][0]
    got: dict[int, list] = {}
    errors: list[BaseException] = []
    start = threading.Barrier(len(pipes))

    def work(k: int) -> None:
        try:
            start.wait()
            got[k] = [signature(pipes[k](sample.frame)) for _ in range(THREAD_CALLS)]
        except BaseException as e:  # noqa: BLE001 (re-raised in the main thread)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(pipes))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for k in range(len(pipes)):
        assert len(got[k]) == THREAD_CALLS
        for i, s in enumerate(got[k]):
            assert s == ref, f"{name}: thread {k} call {i} differs from the serial result"


class _Blocking(Estimator):
    """Holds the first call inside the estimate stage until released."""

    name = "blocking"
    needs_depth = True

    def __init__(self, inner: Estimator) -> None:
        self.inner, self.entered, self.release = inner, threading.Event(), threading.Event()

    def estimate(self, frame, instances, library):
        self.entered.set()
        self.release.wait(timeout=60)
        return self.inner.estimate(frame, instances, library)


def test_one_pipeline_shared_by_two_threads_is_refused(lib, cell, sample):
    cfg = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh"), refiner=StageConfig("icp-p2l"),
                         fallback_estimator=None, fallback_max_violation=None)
    pipe = cp.Pipeline(lib, cell, cfg)
    blocker = _Blocking(pipe.estimator)
    pipe.estimator = blocker
    given, _ = gt_instances(sample, lib, min_visib=0.3)
    first: dict[str, object] = {}
    t = threading.Thread(target=lambda: first.setdefault("res", pipe(sample.frame, instances=given)))
    t.start()
    try:
        assert blocker.entered.wait(timeout=60)
        with pytest.raises(ConcurrencyError, match="one Pipeline per thread"):
            pipe(sample.frame, instances=given)
    finally:
        blocker.release.set()
        t.join()
    assert len(first["res"]) == len(given)  # the first call was not disturbed
    # and the Pipeline is usable again once the first call has returned
    assert len(pipe(sample.frame, instances=given)) == len(given)


_CHILD = """
import hashlib, sys
sys.path.insert(0, {tests!r})
import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.objects.library import load_builtin
from test_determinism import CONFIGS, signature
lib = load_builtin()
s = next(iter(iter_synth_frames(lib, n_frames=1, seed=11, config=SynthConfig(min_parts=3, max_parts=3))))
cell = default_cell().with_camera(s.frame.intrinsics, s.frame.T_base_cam)
print(hashlib.sha256(repr(signature(cp.Pipeline(lib, cell, CONFIGS[{name!r}]())(s.frame))).encode()).hexdigest())
"""


def test_another_process_gives_the_same_bits(runs):
    """A fresh interpreter (its own Open3D / torch state) reproduces the results exactly."""
    import hashlib
    import subprocess
    import sys
    from pathlib import Path

    name, _, sigs = runs
    code = _CHILD.format(tests=str(Path(__file__).resolve().parent), name=name)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == hashlib.sha256(repr(sigs[0][0]).encode()).hexdigest()


def test_refinement_on_two_workers_gives_the_one_worker_bits(lib, cell, sample):
    """num_threads=2 refines a frame's hypotheses on two threads (Open3D ICP releases the GIL);
    the results are those of the serial loop, bit for bit."""
    base = PipelineConfig.product_default()
    serial = base.replace(refiner=StageConfig(base.refiner.name, {**base.refiner.params, "workers": 1}))
    two = cp.Pipeline(lib, cell, base)
    one = cp.Pipeline(lib, cell, serial)
    assert (two.refiner.workers, one.refiner.workers) == (2, 1)
    assert signature(two(sample.frame)) == signature(one(sample.frame))


def test_map_pinned_keeps_order_and_refuses_what_would_deadlock():
    from cellpose6d.geometry.clouds import map_pinned, open3d_threads

    assert map_pinned(lambda x: x * x, range(7), workers=3) == [x * x for x in range(7)]

    def seeded(_):
        with open3d_threads(1, seed=3):  # the caller holds the lock: refused, not a hang
            return 0

    with pytest.raises(RuntimeError, match="map_pinned"):
        map_pinned(seeded, [1, 2], workers=2)
    assert map_pinned(seeded, [1], workers=2) == [0]  # one item: serial, in the caller's thread
