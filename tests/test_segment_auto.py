"""The product's segmenter picks the centre-voting network only where its weights fit."""
import numpy as np
import pytest

from cellpose6d.objects import load_builtin
from cellpose6d.segment.auto import AutoSegmenter
from cellpose6d.segment.centervote import default_weights
from cellpose6d.types import CameraIntrinsics, Frame

K = CameraIntrinsics(600.0, 600.0, 159.5, 119.5, 320, 240)


def _frame(rgb: bool) -> Frame:
    depth = np.full((240, 320), 0.7, np.float32)
    return Frame(depth=depth, intrinsics=K, rgb=np.zeros((240, 320, 3), np.uint8) if rgb else None)


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


def test_network_for_its_library_classical_otherwise(lib):
    seg = AutoSegmenter()
    for rgb, modality in ((True, "rgbd"), (False, "depth")):
        chosen = seg.choose(_frame(rgb), lib)
        want = f"centervote-{modality}" if default_weights(modality).is_file() else "classical"
        assert chosen.name == want
        assert seg.choose(_frame(rgb), lib) is chosen  # built once per library and modality
    # a subset of the built-in parts is not what the weights were trained on
    assert seg.choose(_frame(True), lib.subset(["hex_nut", "flange"])).name == "classical"


def test_empty_bin_gives_no_instances_and_names_the_choice(lib):
    seg = AutoSegmenter()
    assert seg.segment(_frame(True), lib) == []
    assert seg.last_notes[0].startswith("segmenter: ")


def test_network_parameters_reach_the_network_segmenter(lib):
    from cellpose6d.errors import ConfigError

    if not default_weights("rgbd").is_file():
        pytest.skip("no shipped centervote-rgbd weights")
    seg = AutoSegmenter(network={"mirror": False, "input_size": [256, 192]})
    net = seg.choose(_frame(True), lib)
    assert net.mirror is False and net.input_size == (256, 192)
    assert net.predict_maps(_frame(True))["probs"].shape[1:] == (96, 128)  # half the input
    with pytest.raises(ConfigError):
        AutoSegmenter(network={"threads": 2})
    with pytest.raises(ConfigError, match="mirorr"):  # a misspelt key, refused when configured
        AutoSegmenter(network={"mirorr": False})
