"""Stage contracts: every registered stage derives from its kind's abstract base class,
declares its capabilities, and ``registry.create`` refuses parameters the stage does not take
with a ConfigError that names them and lists the accepted ones."""
from __future__ import annotations

import pytest

from cellpose6d import registry
from cellpose6d.config import PipelineConfig, StageConfig
from cellpose6d.errors import ConfigError
from cellpose6d.estimate.base import Estimator
from cellpose6d.pipeline import Pipeline
from cellpose6d.refine.base import NoRefiner, PointRefiner, Refiner
from cellpose6d.segment.base import Segmenter

BASES = {"segmenter": Segmenter, "estimator": Estimator, "refiner": Refiner}


@pytest.mark.parametrize("kind,name", [(k, n) for k, t in registry.KINDS.items() for n in t])
def test_registered_stages_derive_from_their_base_and_declare_capabilities(kind, name):
    cls = registry.stage_class(registry.resolve(kind, name))
    assert cls is not None and issubclass(cls, BASES[kind])
    for cap in ("uses_device", "trainable"):
        assert isinstance(getattr(cls, cap), bool)
    # a stage that takes a device says so, and one that says so takes it
    assert cls.uses_device == ("device" in registry.accepted_params(registry.resolve(kind, name)))


def test_learned_stages_declare_device_and_training():
    for kind, name in [("estimator", "pixelfusion-rgbd"), ("estimator", "dmg6d-depth"), ("refiner", "learned")]:
        cls = registry.stage_class(registry.resolve(kind, name))
        assert cls.uses_device and cls.trainable
    fpfh = registry.stage_class(registry.resolve("estimator", "fpfh"))
    assert not fpfh.uses_device and not fpfh.trainable and fpfh.needs_depth and not fpfh.needs_rgb


def test_bases_are_abstract():
    for base in (Segmenter, Estimator, Refiner, PointRefiner):
        with pytest.raises(TypeError, match="abstract"):
            base()

    class HalfRefiner(PointRefiner):   # neither refine_points nor a refine of its own
        pass

    with pytest.raises(TypeError, match="refine_points"):
        HalfRefiner()


def test_misspelled_parameter_is_a_config_error_listing_the_accepted_ones():
    with pytest.raises(ConfigError, match=r"refiner 'icp-p2l': unknown parameter 'max_iter'; accepted: .*max_iterations"):
        registry.create("refiner", "icp-p2l", max_iter=3)
    # a classmethod factory passing **kw on: the class's __init__ chain is checked, before any weights load
    with pytest.raises(ConfigError, match=r"estimator 'pixelfusion-rgbd': unknown parameter 'weigths'; .*weights"):
        registry.create("estimator", "pixelfusion-rgbd", weigths="x.pt")
    with pytest.raises(ConfigError, match="unknown parameters 'a', 'b'"):
        registry.create("segmenter", "given", a=1, b=2)
    with pytest.raises(ConfigError, match="modality.*fixes that parameter"):   # pixelfusion-rgbd is modality rgbd
        registry.create("estimator", "pixelfusion-rgbd", modality="depth")


def test_pipeline_reports_the_stage_and_the_parameter():
    cfg = PipelineConfig(segmenter=StageConfig("given"), estimator=StageConfig("fpfh"),
                         refiner=StageConfig("icp-p2l", {"max_iter": 3}))
    with pytest.raises(ConfigError, match="refiner 'icp-p2l': unknown parameter 'max_iter'"):
        Pipeline("builtin", config=cfg)


def test_default_device_goes_only_to_stages_that_use_one():
    icp = registry.create("refiner", "icp-p2l", default_device="cuda:7")   # takes no device: not passed
    assert icp.name == "icp-p2l"
    chain = registry.create("refiner", "chain", stages=["none", {"name": "icp-p2p", "params": {"max_iterations": 5}}],
                            default_device="cpu")
    assert chain.name == "none+icp-p2p"
    with pytest.raises(ConfigError, match="refiner 'icp-p2p': unknown parameter 'iters'"):
        registry.create("refiner", "chain", stages=[{"name": "icp-p2p", "params": {"iters": 5}}])


def test_missing_required_parameter_is_a_config_error():
    with pytest.raises(ConfigError, match="refiner 'tests.test_registry:NeedsTol'.*'tol'.*stage's params"):
        registry.create("refiner", "tests.test_registry:NeedsTol")
    assert registry.create("refiner", "tests.test_registry:NeedsTol", tol=0.1).tol == 0.1


class NeedsTol(NoRefiner):
    def __init__(self, tol: float) -> None:
        super().__init__()
        self.tol = tol


def test_a_stage_outside_the_registry_by_module_path():
    r = registry.create("refiner", "cellpose6d.refine.base:NoRefiner", inlier_dist=0.01)
    assert isinstance(r, NoRefiner) and r.inlier_dist == 0.01
    with pytest.raises(ConfigError, match="cannot import"):
        registry.resolve("refiner", "cellpose6d.refine.base:NoSuchRefiner")
    with pytest.raises(ConfigError, match="registered"):
        registry.resolve("refiner", "no-such-refiner")


def test_a_network_outside_the_crop_contract_is_refused():
    import torch

    from cellpose6d.estimate.pixelfusion import PixelFusionEstimator, PixelFusionNet
    from cellpose6d.nn.crop_net import CropNetwork

    class NoPoses(torch.nn.Module):       # forward only: neither select_poses nor training_loss
        num_objects, crop_size, in_channels = 2, 32, 3

        def forward(self, img, points, choose, obj_idx):
            return {}

    assert isinstance(PixelFusionNet(2, 64, 32, **PixelFusionNet.tiny_kwargs()), CropNetwork)
    assert not isinstance(NoPoses(), CropNetwork)
    with pytest.raises(ConfigError, match="NoPoses is not a crop network"):
        PixelFusionEstimator(net=NoPoses(), meta={"crop": {}, "objects": []}, num_threads=None)
