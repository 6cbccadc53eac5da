"""The cell controller's call under a time budget, and warm-up (behaviour only; the latency
figures are in benchmarks/runtime_latency.py)."""
from __future__ import annotations

import numpy as np
import pytest

import cellpose6d as cp
from cellpose6d.cell import default_cell
from cellpose6d.config import PipelineConfig, StageConfig
from cellpose6d.data.bop import gt_instances
from cellpose6d.data.synth.config import SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.errors import InputError
from cellpose6d.objects.cache import model_cache
from cellpose6d.objects.library import load_builtin

CFG = PipelineConfig(segmenter=StageConfig("gt"), estimator=StageConfig("fpfh"), refiner=StageConfig("icp-p2l"),
                     fallback_estimator=None, fallback_max_violation=None)


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


@pytest.fixture(scope="module")
def setup(lib):
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=11, config=SynthConfig(min_parts=4, max_parts=4))))
    cell = default_cell().with_camera(s.frame.intrinsics, s.frame.T_base_cam)
    given, _ = gt_instances(s, lib, min_visib=0.3)
    pipe = cp.Pipeline(lib, cell, CFG)
    return pipe, s.frame, given, pipe(s.frame, instances=given)


def test_ample_budget_gives_the_unbudgeted_results(setup):
    pipe, frame, given, ref = setup
    got = pipe(frame, instances=given, time_budget_ms=1e6)
    assert not pipe.last_timed_out and len(got) == len(ref) == len(given) >= 3
    by_inst = {r.instance_id: r for r in ref}
    for r in got:
        a = by_inst[r.instance_id]
        assert not r.timed_out and r.obj_id == a.obj_id and r.grasp_ready == a.grasp_ready
        assert np.array_equal(r.T_cam_obj, a.T_cam_obj) and r.score == a.score
        assert len(r.grasps) == len(a.grasps)


def test_exhausted_budget_returns_marked_partial_results(setup):
    pipe, frame, given, ref = setup
    got = pipe(frame, instances=given, time_budget_ms=1e-3)
    # The first part's estimate has a measured time now, so nothing more fits in 1 us.
    assert pipe.last_timed_out
    assert len(got) <= 1
    for r in got:
        assert r.timed_out and not r.grasp_ready and any("time budget" in n for n in r.notes)


def test_budget_cut_after_some_parts(setup, monkeypatch):
    """A budget that runs out after the second part's estimate: two parts come back, the
    first complete (verified), the second only estimated, neither collision-checked."""
    import cellpose6d.pipeline as pl

    pipe, frame, given, ref = setup
    clock = {"t": 0.0}
    monkeypatch.setattr(pl.time, "perf_counter", lambda: clock["t"])
    real_estimate = pipe.estimate
    calls = []

    def estimate(f, insts, timings=None):
        calls.append(insts[0].instance_id)
        out = real_estimate(f, insts, timings)
        clock["t"] += 0.03  # each estimate "takes" 30 ms of the 50 ms budget
        return out

    monkeypatch.setattr(pipe, "estimate", estimate)
    pipe._part_s.clear()
    got = pipe(frame, instances=given, time_budget_ms=50)
    assert calls == [given[0].instance_id, given[1].instance_id]
    assert pipe.last_timed_out and len(got) == 2
    by_inst = {r.instance_id: r for r in got}
    first, second = by_inst[given[0].instance_id], by_inst[given[1].instance_id]
    assert first.verification is not None and second.verification is None
    assert any("not refined or verified" in n for n in second.notes)
    assert all(r.timed_out and not r.grasp_ready and not r.grasps for r in got)
    assert all(any("after 2 of" in n for n in r.notes) for r in got)


def test_budget_must_be_positive(setup):
    pipe, frame, given, _ = setup
    for bad in (0, -5, float("nan")):
        with pytest.raises(InputError):
            pipe(frame, instances=given, time_budget_ms=bad)


def test_warmup_fills_every_models_caches():
    fresh = load_builtin().subset(["hex_nut", "flange", "housing"])  # new model objects, empty caches
    pipe = cp.Pipeline(fresh, default_cell(), CFG)
    assert all(not model_cache(m) for m in pipe.library)  # a fresh library: nothing cached yet
    ms = pipe.warmup()
    assert ms > 0
    for m in pipe.library:
        keys = {k[0] if isinstance(k, tuple) else k for k in model_cache(m)}
        assert {"fpfh", "tree"} <= keys, (m.name, keys)  # FPFH features and the fit KD-tree


def test_glue_threads_one_torch_thread_around_onnx_stages_only():
    """Around a stage whose network runs in onnxruntime torch runs on one thread (and gets its
    count back after, also on error); other stages keep the pipeline's thread count."""
    import threading

    import torch

    from cellpose6d.pipeline import _glue_threads

    class Stage:
        def __init__(self, backend):
            self.backend = backend

    seen = {}

    def work():
        torch.set_num_threads(2)
        with _glue_threads(Stage("onnx")):
            seen["onnx"] = torch.get_num_threads()
        seen["after"] = torch.get_num_threads()
        with _glue_threads(Stage("torch")):
            seen["torch"] = torch.get_num_threads()
        with pytest.raises(RuntimeError):
            with _glue_threads(Stage("onnx")):
                raise RuntimeError("stage failed")
        seen["after_error"] = torch.get_num_threads()

    t = threading.Thread(target=work)  # a thread's own setting: the test runner's is left alone
    t.start()
    t.join()
    assert seen == {"onnx": 1, "after": 2, "torch": 2, "after_error": 2}
