"""BOP reader / writer / results CSV: real data (../shared), round trips and malformed input."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest
import trimesh

from cellpose6d.data.bop import (BopDataset, BopSceneWriter, GTInstance, ResultRow, read_results_csv,
                                 write_results_csv)
from cellpose6d.errors import DatasetError, InputError
from cellpose6d.geometry.transforms import backproject, make_pose, transform_points
from cellpose6d.types import CameraIntrinsics, Frame

from conftest import shared_path


def _mesh_m(ply: Path) -> trimesh.Trimesh:
    m = trimesh.load(ply, force="mesh", process=False)
    m.apply_scale(0.001)  # BOP models are mm
    return m


@pytest.mark.shared
def test_ycbv_every_frame_loads_and_masked_depth_matches_posed_meshes():
    root = shared_path("ycbv")
    ds = BopDataset(root)
    assert ds.scene_ids == [0, 1] and len(ds) == 40
    meshes: dict[int, o3d.t.geometry.RaycastingScene] = {}
    per_scene: dict[int, list[np.ndarray]] = {0: [], 1: []}
    n_inst = 0
    for s in ds.samples():
        f = s.frame
        assert f.depth is not None and f.depth.dtype == np.float32 and f.rgb.shape == (480, 640, 3)
        assert f.intrinsics.width == 640 and abs(f.intrinsics.fx - 1066.8) < 1
        for g in s.gt:
            n_inst += 1
            assert g.mask_visib is not None and g.mask_visib.shape == (480, 640) and 0 <= g.visib_fract <= 1
            if g.obj_id not in meshes:
                sc = o3d.t.geometry.RaycastingScene()
                m = _mesh_m(root / "models" / f"obj_{g.obj_id:06d}.ply")
                sc.add_triangles(o3c.Tensor(np.asarray(m.vertices, np.float32)), o3c.Tensor(np.asarray(m.faces, np.uint32)))
                meshes[g.obj_id] = sc
            if s.im_id % 4:  # distances on a quarter of the frames keep the test fast
                continue
            pts = backproject(f.depth, f.intrinsics, g.mask_visib)
            if len(pts) < 50:
                continue
            p_obj = transform_points(np.linalg.inv(g.T_cam_obj), pts[::3]).astype(np.float32)
            per_scene[s.scene_id].append(meshes[g.obj_id].compute_distance(o3c.Tensor(p_obj)).numpy())
    assert n_inst == 140
    for sid, ds_ in per_scene.items():
        med = float(np.median(np.concatenate(ds_)))
        assert med < 3e-3, f"scene {sid}: masked depth vs posed mesh median {med * 1e3:.2f} mm (expected < 3 mm)"


@pytest.mark.shared
def test_lmo_loads_rgb_only_with_8_objects():
    ds = BopDataset(shared_path("lmo"), split_dir="test")
    assert len(ds) == 40
    objs = set()
    for s in ds.samples():
        assert s.frame.depth is None and s.frame.rgb.dtype == np.uint8 and s.frame.rgb.shape == (480, 640, 3)
        assert s.gt and all(g.mask_visib is None for g in s.gt)
        for g in s.gt:
            R = g.T_cam_obj[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)  # snapped to a rotation
            assert 0.3 < g.T_cam_obj[2, 3] < 2.0  # mm -> m
        objs |= {g.obj_id for g in s.gt}
    assert objs == {1, 5, 6, 8, 9, 10, 11, 12}


def _toy_scene(d: Path, n_images: int = 2) -> list[tuple[Frame, list[GTInstance]]]:
    K = CameraIntrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    rng = np.random.default_rng(0)
    w = BopSceneWriter(d)
    out = []
    T_base_cam = make_pose(np.diag([1.0, -1.0, -1.0]), [0.5, 0.1, 0.9])
    for im in range(n_images):
        depth = rng.uniform(0.5, 1.0, (48, 64)).astype(np.float32)
        depth = (np.round(depth * 1e4) / 1e4).astype(np.float32)
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        f = Frame(depth, K, rgb=rgb, T_base_cam=T_base_cam)
        m = np.zeros((48, 64), bool); m[5:20, 10:30] = True
        gt = [GTInstance(3, make_pose(np.eye(3), [0.01, -0.02, 0.7]), m, 0.75, 0)]
        w.add(im, f, gt, px_count_all=[400])
        out.append((f, gt))
    w.close()
    return out


def test_writer_reader_round_trip(tmp_path):
    written = _toy_scene(tmp_path / "000000")
    for root in (tmp_path, tmp_path / "000000"):  # split dir and scene dir both accepted
        ds = BopDataset(root)
        assert len(ds) == 2 and ds.scene_ids == [0]
        for s, (f, gt) in zip(ds.samples(), written):
            np.testing.assert_array_equal(s.frame.rgb, f.rgb)
            np.testing.assert_allclose(s.frame.depth, f.depth, atol=5e-5)  # 0.1 mm units
            np.testing.assert_allclose(s.frame.T_base_cam, f.T_base_cam, atol=1e-12)
            assert s.gt[0].obj_id == 3 and s.gt[0].visib_fract == 0.75
            np.testing.assert_allclose(s.gt[0].T_cam_obj, gt[0].T_cam_obj, atol=1e-12)
            np.testing.assert_array_equal(s.gt[0].mask_visib, gt[0].mask_visib)
            assert s.gt[0].info["px_count_all"] == 400 and s.gt[0].info["bbox_visib"] == [10, 5, 20, 15]


def test_dataset_dir_with_split_folder(tmp_path):
    _toy_scene(tmp_path / "train_pbr" / "000004", 1)
    ds = BopDataset(tmp_path)
    assert ds.scene_ids == [4] and ds[0].im_id == 0
    assert ds.sample(4, 0).frame.frame_id == "000004/000000"
    with pytest.raises(DatasetError, match="split folder not found"):
        BopDataset(tmp_path, split_dir="test")


@pytest.mark.parametrize("breakage, match", [
    ("camera_json", "scene_camera.json: malformed JSON"),
    ("gt_json", "scene_gt.json: malformed JSON"),
    ("no_cam_K", "no 'cam_K'"),
    ("missing_depth", "depth image 000001.png not found"),
    ("missing_mask", "visible mask not found"),
    ("bad_R", "not a rotation"),
    ("info_count", "expected 1 entries"),
])
def test_malformed_datasets_raise_dataset_error_naming_the_file(tmp_path, breakage, match):
    d = tmp_path / "000000"
    _toy_scene(d)
    if breakage == "camera_json":
        (d / "scene_camera.json").write_text("{ not json")
    elif breakage == "gt_json":
        (d / "scene_gt.json").write_text('{"0": [')
    elif breakage == "no_cam_K":
        cams = json.loads((d / "scene_camera.json").read_text()); del cams["1"]["cam_K"]
        (d / "scene_camera.json").write_text(json.dumps(cams))
    elif breakage == "missing_depth":
        (d / "depth" / "000001.png").unlink()
    elif breakage == "missing_mask":
        (d / "mask_visib" / "000001_000000.png").unlink()
    elif breakage == "bad_R":
        gts = json.loads((d / "scene_gt.json").read_text()); gts["1"][0]["cam_R_m2c"] = [1, 0, 0, 0, 2, 0, 0, 0, 1]
        (d / "scene_gt.json").write_text(json.dumps(gts))
    elif breakage == "info_count":
        infos = json.loads((d / "scene_gt_info.json").read_text()); infos["1"] = []
        (d / "scene_gt_info.json").write_text(json.dumps(infos))
    with pytest.raises(DatasetError, match=match):
        list(BopDataset(d).samples())


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="not a directory"):
        BopDataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no BOP scene folders"):
        BopDataset(tmp_path / "empty")


def test_results_csv_round_trip_and_bop_toolkit_layout(tmp_path):
    R = trimesh.transformations.rotation_matrix(0.3, [0, 1, 0])[:3, :3]
    rows = [ResultRow(1, 7, 5, 0.9, R, [0.01, -0.02, 0.5], 0.25), ResultRow(1, 7, 2, 0.4, np.eye(3), [0, 0, 1.0], 0.25)]
    p = write_results_csv(tmp_path / "res.csv", rows)
    lines = p.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    f = lines[2].split(",")  # bop_toolkit: 7 comma fields, R/t space-separated, t in mm
    assert len(f) == 7 and [float(x) for x in f[5].split()] == [0.0, 0.0, 1000.0]
    back = read_results_csv(p)
    assert len(back) == 2 and back[0].obj_id == 5 and back[0].time_s == 0.25
    np.testing.assert_allclose(back[0].R, R, atol=1e-15)
    np.testing.assert_allclose(back[0].t_m, [0.01, -0.02, 0.5], atol=1e-15)
    with pytest.raises(InputError, match="different times"):
        write_results_csv(tmp_path / "bad.csv", [rows[0], ResultRow(1, 7, 2, 0.4, np.eye(3), [0, 0, 1], 0.3)])
    (tmp_path / "broken.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0,0 0 0,1\n")
    with pytest.raises(DatasetError, match="broken.csv:2"):
        read_results_csv(tmp_path / "broken.csv")
