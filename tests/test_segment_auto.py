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
    # some of the built-in parts (a bin known to hold those): the network, classing among them
    some = lib.subset(["hex_nut", "flange"])
    want = "centervote-rgbd" if default_weights("rgbd").is_file() else "classical"
    assert seg.choose(_frame(True), some).name == want
    # a library with an object the weights never saw: the classical segmenter
    from cellpose6d.objects.model import ObjectLibrary
    from cellpose6d.train.toy import toy_library

    foreign = ObjectLibrary(list(lib.subset(["hex_nut"])) + [toy_library()["toy_bracket"]])
    assert seg.choose(_frame(True), foreign).name == "classical"


def test_a_library_of_some_parts_gets_only_those_classes(lib):
    """On a generated pile of all the parts, the network with a two-part library reports only
    those two (each cluster's distribution restricted to them), and their masks are the same
    clusters the full library gives."""
    from cellpose6d.cell import default_cell
    from cellpose6d.data.synth.config import SynthConfig
    from cellpose6d.data.synth.generator import iter_synth_frames
    from cellpose6d.segment.centervote import CenterVoteSegmenter

    if not default_weights("rgbd").is_file():
        pytest.skip("no shipped centervote-rgbd weights")
    seg = CenterVoteSegmenter("rgbd", threads=1)
    s = next(iter(iter_synth_frames(lib, 1, seed=4242, config=SynthConfig(min_parts=8, max_parts=8))))
    full = seg.segment(s.frame, lib, default_cell())
    some = lib.subset(["hex_nut", "housing"])
    part = seg.segment(s.frame, some, default_cell())
    assert full and part and len(part) <= len(full)
    assert all(set(i.obj_ids) <= {"hex_nut", "housing"} for i in part)
    assert all(abs(sum(i.obj_probs) - 1.0) < 1e-6 or len(i.obj_probs) < 2 for i in part)
    assert {i.obj_ids[0] for i in full} - {"hex_nut", "housing"}  # the pile holds other parts too
    # back on the full library, the same result as before (no state carried over)
    again = seg.segment(s.frame, lib, default_cell())
    assert [i.obj_ids for i in again] == [i.obj_ids for i in full]
    assert all((a.mask == b.mask).all() for a, b in zip(again, full))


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
