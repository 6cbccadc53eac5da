"""Segmenters: given masks (pass-through, GT ids, erosion, sparse-depth drop) and the
classical one (cell-geometry / RANSAC-plane background + clustering) on rendered bin scenes."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from cellpose6d import registry
from cellpose6d.cell import default_cell
from cellpose6d.data.synth.scene import static_meshes
from cellpose6d.errors import InputError, StageError, UnknownObjectError
from cellpose6d.geometry.transforms import invert, make_pose
from cellpose6d.objects.library import load_builtin
from cellpose6d.render.raycast import Renderer
from cellpose6d.segment.classical import ClassicalSegmenter
from cellpose6d.segment.masks import GivenMasksSegmenter
from cellpose6d.types import Frame, Instance

PARTS = ["flange", "pipe_tee", "housing", "hex_nut"]
# Part positions on the bin floor (base frame x, y), apart from each other and the walls.
XY = [(0.50, -0.07), (0.70, -0.07), (0.50, 0.07), (0.70, 0.08)]


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


def render_bin_scene(lib, parts, xy, with_bin=True):
    """Frame of the default cell (camera 0.8 m above the bin), parts resting upright at
    ``xy``, plus (H, W) int ids (index into parts, -1 background)."""
    cell = default_cell()
    if not with_bin:
        cell.bin = None
    models = [lib[p] for p in parts]
    floor = cell.bin.floor_height_base if cell.bin is not None else cell.table.height
    T_cam_base = invert(cell.T_base_cam)
    poses = []
    for m, (x, y) in zip(models, xy):
        z = floor - m.mesh.bounds[0][2] + 0.001
        poses.append(T_cam_base @ make_pose(np.eye(3), [x, y, z]))
    statics, _ = static_meshes(cell)
    statics = [s.copy().apply_transform(T_cam_base) for s in statics]
    out = Renderer([m.mesh for m in models]).render(poses, cell.intrinsics, extra_static=statics)
    frame = Frame(depth=out.depth, intrinsics=cell.intrinsics, T_base_cam=cell.T_base_cam)
    return frame, out.ids, cell


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture(scope="module")
def bin_scene(lib):
    return render_bin_scene(lib, PARTS, XY)


# -- given masks ---------------------------------------------------------------------------
@dataclass
class FakeGT:  # the attributes of cellpose6d.data.bop.GTInstance the segmenter reads
    obj_id: int
    mask_visib: np.ndarray
    gt_index: int


def test_given_instances_pass_through(bin_scene, lib):
    frame, ids, cell = bin_scene
    given = [Instance(mask=ids == k, obj_ids=[PARTS[k]], score=0.7, source="mine", instance_id=10 + k)
             for k in range(len(PARTS))]
    out = registry.create("segmenter", "given").segment(frame, lib, cell, given=given)
    assert [i.instance_id for i in out] == [10, 11, 12, 13]
    for g, o in zip(given, out):
        np.testing.assert_array_equal(o.mask, g.mask)
        assert o.obj_ids == g.obj_ids and o.score == 0.7 and o.source == "mine"


def test_gt_instances_ids_to_names_and_erosion(bin_scene, lib):
    frame, ids, cell = bin_scene
    gts = [FakeGT(lib[p].obj_id, ids == k, gt_index=k) for k, p in enumerate(PARTS)]
    out = GivenMasksSegmenter(source="gt").segment(frame, lib, given=gts)
    assert [i.obj_ids for i in out] == [[p] for p in PARTS]
    assert all(i.source == "gt" for i in out)
    er = GivenMasksSegmenter(erode_px=2).segment(frame, lib, given=gts)
    for a, b in zip(out, er):
        assert b.mask.sum() < a.mask.sum() and not (b.mask & ~a.mask).any()
    # plain masks and (mask, name) pairs
    out2 = GivenMasksSegmenter().segment(frame, lib, given=[ids == 0, (ids == 1, "pipe_tee")])
    assert out2[0].obj_ids == [] and out2[1].obj_ids == ["pipe_tee"]


def test_sparse_depth_mask_dropped_with_note(bin_scene, lib):
    frame, ids, cell = bin_scene
    tiny = np.zeros_like(ids, dtype=bool)
    tiny[tuple(np.argwhere(ids == 3)[:5].T)] = True
    nodepth = np.zeros_like(tiny)
    nodepth[0, 0] = True
    seg = GivenMasksSegmenter(min_depth_px=30)
    out = seg.segment(frame, lib, given=[(ids == 0, "flange"), (tiny, "hex_nut"), (nodepth, "housing")])
    assert len(out) == 1 and out[0].obj_ids == ["flange"]
    assert len(seg.last_notes) == 2 and "hex_nut" in seg.last_notes[0] and "dropped" in seg.last_notes[0]


def test_given_bad_input(bin_scene, lib):
    frame, ids, cell = bin_scene
    seg = GivenMasksSegmenter()
    with pytest.raises(StageError):
        seg.segment(frame, lib)
    with pytest.raises(InputError):
        seg.segment(frame, lib, given=[np.ones((10, 10), bool)])
    with pytest.raises(InputError):
        seg.segment(frame, lib, given=[np.stack([ids == 0, ids == 1])])
    with pytest.raises(UnknownObjectError):
        seg.segment(frame, lib, given=[(ids == 0, "no_such_part")])


# -- classical -----------------------------------------------------------------------------
@pytest.mark.parametrize("cluster", ["components", "dbscan"])
def test_classical_finds_separated_parts_with_cell(bin_scene, lib, cluster):
    frame, ids, cell = bin_scene
    seg = registry.create("segmenter", "classical", cluster=cluster)
    out = seg.segment(frame, lib, cell)
    assert seg.last_background == "cell"
    assert len(out) == len(PARTS), seg.last_notes
    for k in range(len(PARTS)):
        best = max(iou(i.mask, ids == k) for i in out)
        assert best > 0.8, (PARTS[k], best)
    assert all(i.obj_ids == [] and i.source == "classical" for i in out)
    assert sorted(i.instance_id for i in out) == list(range(len(PARTS)))


def test_classical_plane_without_cell(lib):
    # parts on the table, no bin, no calibration: the RANSAC plane removes the table
    frame, ids, cell = render_bin_scene(lib, PARTS[:3], XY[:3], with_bin=False)
    frame = Frame(depth=frame.depth, intrinsics=frame.intrinsics)
    seg = ClassicalSegmenter()
    out = seg.segment(frame, lib, cell=None)
    assert seg.last_background == "plane"
    assert len(out) == 3, seg.last_notes
    for k in range(3):
        assert max(iou(i.mask, ids == k) for i in out) > 0.8


def test_classical_empty_scenes(lib, bin_scene):
    frame, ids, cell = render_bin_scene(lib, [], [])
    seg = ClassicalSegmenter()
    assert seg.segment(frame, lib, cell) == []
    assert seg.last_notes
    zero = Frame(depth=np.zeros_like(frame.depth), intrinsics=frame.intrinsics)
    assert seg.segment(zero, lib, cell) == []
    assert "all zero" in seg.last_notes[0]


def test_cell_hits_are_the_bin_walls_floor_and_below_the_table():
    from cellpose6d.segment.classical import ClassicalSegmenter

    cell = default_cell()
    seg = ClassicalSegmenter(background="cell", cell_tol_m=0.004)
    b = cell.bin
    L, W, H = b.inner_size
    # points in the bin frame: on the floor, in the +x wall, 3 mm beside that wall (within
    # the tolerance), 2 cm inside the bin, above the rim, and far below everything
    pts_bin = np.array([[0.0, 0.0, b.floor - 0.001], [L / 2 + b.wall / 2, 0.0, b.floor + H / 2],
                        [L / 2 - 0.003, 0.0, b.floor + H / 2], [L / 2 - 0.02, 0.0, b.floor + H / 2],
                        [0.0, 0.0, b.floor + H + 0.05], [0.0, 0.0, -5.0]])
    T_base_cam = np.eye(4)
    T_base_cam[:3, 3] = (0.6, 0.0, 1.2)
    T_base_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down
    P_base = pts_bin @ b.T_base_bin[:3, :3].T + b.T_base_bin[:3, 3]
    P_cam = (P_base - T_base_cam[:3, 3]) @ T_base_cam[:3, :3]
    below_table = cell.table is not None
    want = [True, True, True, False, False, below_table]
    assert seg.cell_hits(P_cam, T_base_cam, cell).tolist() == want
    assert seg.cell_hits(P_cam, tests=seg.cell_tests(T_base_cam, cell)).tolist() == want
