"""The onnxruntime backend of the shipped networks against their torch networks: raw outputs
within 1e-4, poses within 1e-4 m / 1e-3 rad, on the crops of one generated bin frame; the
exported graph is cached and reused; a missing onnxruntime is a ConfigError saying how to
install it. The comparison tests skip where onnxruntime / onnx are not installed."""
from __future__ import annotations

import copy
import importlib.util
import sys

import numpy as np
import pytest
import torch

from cellpose6d import registry
from cellpose6d.cli import main as cli_main
from cellpose6d.errors import ConfigError
from cellpose6d.estimate.crops import repo_weights_dir
from cellpose6d.nn.onnx_backend import FixedBinAvgPool2d, check_backend, onnx_dir
from cellpose6d.refine.learned import LearnedRefiner, PoseRefineNet
from cellpose6d.weights import load_checkpoint, save_checkpoint

HAVE_ORT = importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None
needs_ort = pytest.mark.skipif(not HAVE_ORT, reason="onnxruntime / onnx not installed (pip install cellpose6d[onnx])")
ESTIMATORS = ["pixelfusion-rgbd", "pixelfusion-depth", "cgaf-rgbd", "cgaf-depth"]
ATOL = 1e-4


@pytest.fixture(scope="module")
def onnx_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        d = tmp_path_factory.mktemp("onnx")
        mp.setenv("CELLPOSE6D_ONNX_DIR", str(d))
        yield d


@pytest.fixture(scope="module")
def scene():
    from cellpose6d.data.bop import gt_instances
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.objects.library import load_builtin

    lib = load_builtin(with_grasps=False)
    s = next(iter(iter_synth_frames(lib, n_frames=1, seed=3, config=SynthConfig(min_parts=6, max_parts=6))))
    given, _ = gt_instances(s, lib, min_px=100)
    assert len(given) >= 4
    return lib, s.frame, given


def rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def assert_poses_close(Ta: np.ndarray, Tb: np.ndarray) -> None:
    for a, b in zip(Ta, Tb):
        assert np.abs(a[:3, 3] - b[:3, 3]).max() <= 1e-4, (a, b)
        assert rot_angle(a[:3, :3], b[:3, :3]) <= 1e-3, (a, b)


def test_fixed_bin_pool_is_torchs_adaptive_pool_on_uneven_bins():
    x = torch.arange(2 * 3 * 8 * 10, dtype=torch.float64).reshape(2, 3, 8, 10).sin()
    for bins in (1, 2, 3, 4, 6):
        got = FixedBinAvgPool2d(bins)(x)
        ref = np.zeros((2, 3, bins, bins))
        xn = x.numpy()
        for i in range(bins):       # bin i spans floor(i n / b) .. ceil((i + 1) n / b)
            r0, r1 = (i * 8) // bins, -(-((i + 1) * 8) // bins)
            for j in range(bins):
                c0, c1 = (j * 10) // bins, -(-((j + 1) * 10) // bins)
                ref[:, :, i, j] = xn[:, :, r0:r1, c0:c1].mean(axis=(2, 3))
        np.testing.assert_allclose(got.numpy(), ref, rtol=0, atol=1e-12)


def test_backend_names_and_missing_onnxruntime(monkeypatch):
    with pytest.raises(ConfigError, match="backend must be one of"):
        check_backend("tensorrt", "test")
    with pytest.raises(ConfigError, match="backend must be one of"):
        registry.create("estimator", "cgaf-depth", backend="jit")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)   # as if not installed
    with pytest.raises(ConfigError, match=r"pip install cellpose6d\[onnx\]"):
        registry.create("estimator", "cgaf-depth", backend="onnx")
    with pytest.raises(ConfigError, match="onnxruntime"):
        registry.create("segmenter", "centervote-depth", backend="onnx")
    assert check_backend("torch", "test") == "torch"


def test_backend_is_a_stage_parameter():
    for kind, name in [("estimator", n) for n in ESTIMATORS] + [("refiner", "learned"), ("segmenter", "auto"),
                                                               ("segmenter", "centervote-rgbd")]:
        assert "backend" in registry.accepted_params(registry.resolve(kind, name)), (kind, name)


def test_export_cli_checks_before_work(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    assert cli_main(["export-onnx", "--all", "--out", str(f)]) == 2
    assert "OutputError" in capsys.readouterr().err
    if HAVE_ORT:
        assert cli_main(["export-onnx", "--out", str(tmp_path / "graphs")]) == 2
        assert "nothing to export" in capsys.readouterr().err


@needs_ort
@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimator_and_refiner_onnx_match_torch(name, scene, onnx_cache):
    from cellpose6d.estimate.crops import collate

    lib, frame, given = scene
    est_t = registry.create("estimator", name, num_threads=None)
    est_o = registry.create("estimator", name, num_threads=None, backend="onnx")
    crops = [est_t.crop_instance(frame, g) for g in given]
    crops = [(c, g) for c, g in zip(crops, given) if not isinstance(c, str)]
    batch = collate([c for c, _ in crops], [est_t.obj_index[g.obj_ids[0]] for _, g in crops])
    a, b = est_t.run_network(batch), est_o.run_network(batch)
    assert set(a) == set(b)
    for k in ("rot", "trans", "conf", "emb", "coords"):
        np.testing.assert_allclose(b[k].numpy(), a[k].numpy(), rtol=0, atol=ATOL, err_msg=k)
    assert torch.equal(a["coord_rows"], b["coord_rows"])

    ha, hb = est_t.estimate(frame, given, lib), est_o.estimate(frame, given, lib)
    assert [h.obj_id for h in ha] == [h.obj_id for h in hb]
    assert max(abs(x.score - y.score) for x, y in zip(ha, hb)) <= ATOL
    assert_poses_close(np.stack([h.T_cam_obj for h in ha]), np.stack([h.T_cam_obj for h in hb]))

    pts, cen = batch["points"], batch["centroid"]
    T0 = np.stack([h.T_cam_obj for h in ha])
    # the shipped refiners of this estimator (dense head; the global head where shipped)
    heads = [h for h, f in (("dense", "refiner"), ("global", "refiner-global"))
             if (repo_weights_dir() / f"{name}-{f}.pt").is_file()]
    assert "dense" in heads
    for head in heads:
        blob = load_checkpoint(repo_weights_dir() / f"{name}-{'refiner' if head == 'dense' else 'refiner-global'}.pt")
        net = PoseRefineNet(**blob["meta"]["net_kwargs"])
        net.load_state_dict(blob["state_dict"])
        ref_t = LearnedRefiner(net=net, estimator=est_t, meta=blob["meta"], num_threads=None, head=head)
        ref_o = LearnedRefiner(net=copy.deepcopy(net), estimator=est_o, meta=blob["meta"], num_threads=None,
                               head=head, backend="onnx")
        Ta = ref_t.refine_tensors(pts, cen, a["emb"], batch["obj_idx"], T0)
        Tb = ref_o.refine_tensors(pts, cen, a["emb"], batch["obj_idx"], T0)
        assert np.abs(Ta - T0).max() > 1e-4      # the refiner moved the poses: the comparison means something
        assert_poses_close(Ta, Tb)
        # same inputs, same session: bitwise the same
        assert np.array_equal(Tb, ref_o.refine_tensors(pts, cen, a["emb"], batch["obj_idx"], T0))
    assert torch.equal(b["conf"], est_o.run_network(batch)["conf"])


@needs_ort
@pytest.mark.parametrize("modality", ["rgbd", "depth"])
def test_segmenter_onnx_matches_torch(modality, scene, onnx_cache):
    lib, frame, _ = scene
    seg_t = registry.create("segmenter", f"centervote-{modality}")
    seg_o = registry.create("segmenter", f"centervote-{modality}", backend="onnx")
    ma, mb = seg_t.predict_maps(frame), seg_o.predict_maps(frame)
    np.testing.assert_allclose(mb["probs"], ma["probs"], rtol=0, atol=ATOL)
    np.testing.assert_allclose(mb["offsets"], ma["offsets"], rtol=0, atol=ATOL * 32)   # offsets in px (x 32)
    ia, ib = seg_t.segment(frame, lib), seg_o.segment(frame, lib)
    assert len(ia) == len(ib) > 0
    assert [i.obj_ids for i in ia] == [i.obj_ids for i in ib]
    for x, y in zip(ia, ib):
        assert np.mean(x.mask != y.mask) < 1e-3


@needs_ort
def test_export_is_cached_by_weights(onnx_cache, tmp_path):
    est = registry.create("estimator", "cgaf-depth", num_threads=None, backend="onnx")
    path = est.backend_net().graph.path
    assert path.parent == onnx_dir() == onnx_cache and path.is_file()
    stamp = path.stat().st_mtime_ns
    again = registry.create("estimator", "cgaf-depth", num_threads=None, backend="onnx")
    assert again.backend_net().graph.path == path and path.stat().st_mtime_ns == stamp   # reused, not re-exported
    # other weights (one bias changed) -> another graph file
    blob = load_checkpoint(repo_weights_dir() / "cgaf-depth.pt")
    sd = dict(blob["state_dict"])
    k = next(k for k in sd if k.endswith("bias"))
    sd[k] = sd[k] + 0.01
    w = save_checkpoint(tmp_path / "cgaf-depth.pt", sd, blob["meta"])
    other = registry.create("estimator", "cgaf-depth", weights=w, num_threads=None, backend="onnx")
    assert other.backend_net().graph.path != path
    # the refiner from the registry runs its estimator (for features of other hypotheses) on onnx too
    ref = registry.create("refiner", "learned", base="cgaf-depth", num_threads=None, backend="onnx")
    assert ref.estimator.backend == "onnx" and ref.estimator.backend_net().graph.path == path
    assert ref.backend_net().step_graph.path.is_file()


@needs_ort
@pytest.mark.parametrize("head", ["dense", "global"])
def test_refiner_step_heads_onnx_match_torch(head, onnx_cache):
    from cellpose6d.nn.onnx_backend import OnnxRefineNet
    from cellpose6d.refine.learned import refine_iterations

    torch.manual_seed(0)
    net = PoseRefineNet(num_objects=3, emb_dim=16, head=head, n_model_points=50).eval()
    with torch.no_grad():
        for p in net.parameters():   # the untrained heads output the identity: make them say something
            p.normal_(0.0, 0.1)
        net.set_model_points(torch.randn(3, 50, 3) * 0.03)
    runner = OnnxRefineNet(net, num_points=64, name=f"tiny-{head}", signature={"head": head}, threads=1)
    pts = torch.randn(4, 64, 3) * 0.03
    emb = torch.randn(4, 64, 16)
    oi = torch.tensor([0, 2, 1, 2])
    R0 = torch.eye(3).expand(4, 3, 3).contiguous()
    t0 = torch.full((4, 3), 0.01)
    with torch.inference_mode():
        Ra, ta = refine_iterations(net, pts, emb, oi, R0, t0, 2)
        Rb, tb = refine_iterations(runner, pts, emb, oi, R0, t0, 2)
    assert (ta - t0).abs().max() > 1e-3                    # the steps moved the pose
    np.testing.assert_allclose(tb.numpy(), ta.numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(Rb.numpy(), Ra.numpy(), rtol=0, atol=1e-4)


@needs_ort
def test_pipeline_gives_its_thread_count_to_the_onnx_sessions(onnx_cache):
    from cellpose6d.config import PipelineConfig
    from cellpose6d.pipeline import Pipeline

    def threads(graph):
        return graph.session.get_session_options().intra_op_num_threads

    before = torch.get_num_threads()
    onnx = {"backend": "onnx"}
    cfg = PipelineConfig(segmenter={"name": "centervote-depth", "params": onnx},
                         estimator={"name": "cgaf-depth", "params": onnx},
                         refiner={"name": "learned", "params": {"base": "cgaf-depth", **onnx}},
                         # a thread count set in the stage's params is kept
                         fallback_estimator={"name": "cgaf-depth", "params": {"num_threads": 1, **onnx}},
                         fallback_max_violation=None, num_threads=3)   # neither the stages' default (2) nor 1
    try:
        p = Pipeline(config=cfg)
        ref = p.refiner.backend_net()
        assert threads(p.segmenter.onnx.graph) == 3
        assert threads(p.estimator.backend_net().graph) == 3
        assert threads(ref.embed_graph) == threads(ref.step_graph) == 3
        assert threads(p.refiner.estimator.backend_net().graph) == 3   # the refiner's own estimator
        assert threads(p.fallback.backend_net().graph) == 1
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def tiny_estimator(arch: str, lib, backend: str, settings: dict | None = None, **est_kw):
    """An untrained tiny network of ``arch`` ("dmg6d" or "gfanet") for ``lib`` behind its crop
    estimator (32 px crops, 64 points); the same weights for every call (seed 0). ``est_kw``
    go to the estimator (e.g. ``fuse``)."""
    from cellpose6d.estimate.crops import CropConfig
    from cellpose6d.estimate.dmg6d import DMG6DEstimator, DMG6DNet
    from cellpose6d.estimate.gfanet import GFANet, GFANetEstimator
    from cellpose6d.train.run import default_net_kwargs
    from cellpose6d.train.toy import crop_net_meta

    est_cls, net_cls, modality = {"dmg6d": (DMG6DEstimator, DMG6DNet, "depth"),
                                  "gfanet": (GFANetEstimator, GFANet, "rgbd")}[arch]
    crop = CropConfig(crop_size=32, num_points=64, min_points=16)
    kw = {"num_objects": len(lib), "num_points": crop.num_points, "crop_size": crop.crop_size,
          **net_cls.tiny_kwargs(), **default_net_kwargs(net_cls, list(lib)), **(settings or {})}
    torch.manual_seed(0)
    net = net_cls(**kw)
    return est_cls(modality=modality, net=net, meta=crop_net_meta(net_cls, arch, modality, lib, kw, crop),
                   num_threads=None, backend=backend, **est_kw)


def crop_batch(est, frame, given):
    from cellpose6d.estimate.crops import collate

    crops = [(est.crop_instance(frame, g), g) for g in given]
    crops = [(c, g) for c, g in crops if not isinstance(c, str)]
    assert len(crops) >= 4
    return collate([c for c, _ in crops], [est.obj_index[g.obj_ids[0]] for _, g in crops])


@needs_ort
@pytest.mark.parametrize("settings,fuse", [({}, True), ({"gff": False, "normal_angle": False}, False)],
                         ids=["full-fused", "no-gff-no-angle"])
def test_dmg6d_onnx_matches_torch(settings, fuse, scene, onnx_cache):
    """fuse: both backends run the BatchNorm-folded channels-last copy (what the estimator
    loads from a weights file)."""
    lib, frame, given = scene
    est_t, est_o = (tiny_estimator("dmg6d", lib, b, settings, fuse=fuse) for b in ("torch", "onnx"))
    assert est_t.net.channels_last == fuse
    batch = crop_batch(est_t, frame, given)
    a, b = est_t.run_network(batch), est_o.run_network(batch)   # 6 crops: another batch size than exported
    assert set(a) == set(b)
    for k in ("conf", "emb", "kp_offsets", "ctr_offsets", "seg_logit", "keypoints", "agreement", "pose_score",
              "R", "trans"):
        np.testing.assert_allclose(b[k].numpy(), a[k].numpy(), rtol=0, atol=ATOL, err_msg=k)
    assert a["kp_offsets"].abs().max() > 1e-3 and a["keypoints"].std() > 1e-3   # the votes say something
    ha, hb = est_t.estimate(frame, given, lib), est_o.estimate(frame, given, lib)
    Ta, Tb = (np.stack([h.T_cam_obj for h in hs]) for hs in (ha, hb))
    assert max(rot_angle(Ta[0, :3, :3], T[:3, :3]) for T in Ta) > 0.1          # poses differ from crop to crop
    assert_poses_close(Ta, Tb)
    assert max(abs(x.score - y.score) for x, y in zip(ha, hb)) <= ATOL


@needs_ort
def test_gfanet_onnx_matches_torch(scene, onnx_cache):
    lib, frame, given = scene
    est_t, est_o = (tiny_estimator("gfanet", lib, b) for b in ("torch", "onnx"))
    batch = crop_batch(est_t, frame, given)
    a, b = est_t.run_network(batch), est_o.run_network(batch)
    assert set(a) == set(b)
    for k in ("coords", "conf", "emb"):
        np.testing.assert_allclose(b[k].numpy(), a[k].numpy(), rtol=0, atol=ATOL, err_msg=k)
    assert a["coords"].std() > 1e-3
    assert b["R"].isnan().all() and b["trans"].isnan().all()       # the pose is select_poses' PnP
    assert "points" not in est_o.backend_net().graph.inputs        # RGB only: the graph never sees points


def test_export_all_covers_every_shipped_crop_estimator():
    from cellpose6d.apps.export_onnx import SHIPPED_ESTIMATORS
    from cellpose6d.estimate.crops import estimator_class

    shipped = []
    for name in registry.ESTIMATORS:
        try:
            cls, _ = estimator_class(name)
        except ConfigError:   # not a learned crop estimator
            continue
        if (repo_weights_dir() / f"{name}.pt").is_file():
            shipped.append(name)
            assert callable(getattr(cls.network_cls, "graph", None)), name   # has the split forward
    assert sorted(shipped) == sorted(SHIPPED_ESTIMATORS)
