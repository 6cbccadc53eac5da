"""Built-in parts, build_model, library storage, symmetries and bad meshes."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cellpose6d.errors import ModelError, UnknownObjectError
from cellpose6d.objects import build_model, load_builtin, load_library
from cellpose6d.objects.library import (build_builtin, check_symmetries, continuous_transform, import_mesh,
                                        load_library_dir, mesh_diameter, parse_symmetry, symmetry_error)
from cellpose6d.objects.parts import make_builtin_parts


@pytest.fixture(scope="module")
def parts():
    return make_builtin_parts()


@pytest.fixture(scope="module")
def lib():
    return load_builtin()


def test_builtin_parts_watertight_sized_and_distinct(parts):
    assert len(parts) >= 6
    names = {p.name for p in parts}
    assert {"l_bracket", "flange", "hex_nut", "pipe_tee", "stepped_shaft", "housing"} <= names
    assert len({p.obj_id for p in parts}) == len(parts)
    assert len({tuple(p.color) for p in parts}) == len(parts)
    for p in parts:
        m = p.mesh
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0, p.name
        d = mesh_diameter(m)
        assert 0.03 <= d <= 0.20, (p.name, d)
        assert 0.03 <= max(m.extents) <= 0.20, p.name
        # object frame centred on the bounding box
        np.testing.assert_allclose(m.bounds.mean(0), 0, atol=1e-9)


def test_builtin_generation_is_deterministic(parts):
    again = make_builtin_parts()
    for a, b in zip(parts, again):
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)


def test_declared_symmetries_map_each_part_onto_itself(parts):
    for p in parts:
        for T in p.symmetries_discrete:
            assert np.abs(T - np.eye(4)).max() > 1e-6, f"{p.name}: identity listed"
            assert symmetry_error(p.mesh, T) < 1e-5, p.name
        for c in p.symmetries_continuous:
            for a in (0.37, 1.9, 4.4):
                # tessellation (96-gons) limits continuous symmetry to the chord sagitta, < 0.05 mm
                assert symmetry_error(p.mesh, continuous_transform(c, a)) < 5e-5, p.name


def test_symmetry_sets_are_complete_where_known(parts):
    by = {p.name: p for p in parts}
    assert len(by["hex_nut"].symmetries_discrete) == 11          # dihedral D6
    assert len(by["flange"].symmetries_discrete) == 5            # C6, hub blocks the flip
    assert len(by["stepped_shaft"].symmetries_discrete) == 0 and len(by["stepped_shaft"].symmetries_continuous) == 1
    assert len(by["l_bracket"].symmetries_discrete) == 0 and not by["l_bracket"].symmetries_continuous
    # a wrong symmetry really is detected: flipping the flange / shaft moves the surface
    flip = np.diag([1.0, -1, -1, 1])
    assert symmetry_error(by["flange"].mesh, flip) > 1e-3
    assert symmetry_error(by["stepped_shaft"].mesh, flip) > 1e-3
    assert symmetry_error(by["hex_nut"].mesh, continuous_transform(by["stepped_shaft"].symmetries_continuous[0],
                                                                   np.pi / 6)) > 1e-3


def _surface_gap(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 3000) -> float:
    """Largest distance (m) from evenly sampled points of ``a`` to the surface of ``b``."""
    pts, _ = trimesh.sample.sample_surface_even(a, n, seed=0)
    _, d, _ = trimesh.proximity.closest_point(b, pts)
    return float(d.max())


def test_load_builtin_metadata_matches_generated(lib, parts):
    """The shipped meshes and the generator describe the same solids: compared by geometry
    (volume, area, bounds, two-way surface distance), not by vertex arrays, which depend on the
    CSG library's triangulation."""
    assert len(lib) == len(parts)
    for p in parts:
        m = lib[p.name]
        assert lib[p.obj_id] is m
        assert m.mesh.volume == pytest.approx(p.mesh.volume, rel=1e-6), p.name
        assert m.mesh.area == pytest.approx(p.mesh.area, rel=1e-6), p.name
        np.testing.assert_allclose(m.mesh.bounds, p.mesh.bounds, atol=1e-9)
        assert _surface_gap(m.mesh, p.mesh) < 1e-6 and _surface_gap(p.mesh, m.mesh) < 1e-6, p.name
        assert m.diameter == pytest.approx(mesh_diameter(p.mesh), abs=1e-7)
        np.testing.assert_allclose(m.symmetries_discrete.reshape(-1, 4, 4),
                                   np.asarray(p.symmetries_discrete).reshape(-1, 4, 4), atol=1e-9)
        assert m.adds_symmetric == (len(p.symmetries_discrete) > 0 or len(p.symmetries_continuous) > 0)
        # the shipped mesh keeps the declared symmetries of the generated solid
        for T in m.symmetries_discrete.reshape(-1, 4, 4):
            assert symmetry_error(m.mesh, T) < 1e-5, p.name
        assert m.keypoints.shape == (8, 3)
        assert m.points.shape == (2000, 3) and m.normals.shape == (2000, 3)
        np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-6)
        # keypoints lie on the surface
        _, dist, _ = trimesh.proximity.closest_point(m.mesh, m.keypoints)
        assert dist.max() < 1e-6
        assert len(m.grasps) >= 50
    with pytest.raises(UnknownObjectError):
        lib["no_such_part"]


def test_surface_gap_detects_a_changed_solid(parts):
    """The geometric comparison above can fail: a part scaled by 1 % is 0.3 mm or more away."""
    m = parts[0].mesh
    bigger = m.copy()
    bigger.apply_scale(1.01)
    assert _surface_gap(bigger, m) > 3e-4
    assert bigger.volume != pytest.approx(m.volume, rel=1e-6)


def test_build_model_deterministic_and_fps(lib):
    m0 = lib["housing"]
    a = build_model("h", 1, m0.mesh, seed=3)
    b = build_model("h", 1, m0.mesh, seed=3)
    c = build_model("h", 1, m0.mesh, seed=4)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    assert not np.array_equal(a.points, c.points)
    # FPS keypoints are spread: min pairwise distance well above random-pick expectations
    d = np.linalg.norm(a.keypoints[:, None] - a.keypoints[None], axis=2) + np.eye(8)
    assert d.min() > 0.2 * a.diameter
    assert not a.adds_symmetric


def test_diameter_matches_brute_force():
    box = trimesh.creation.box(extents=(0.03, 0.04, 0.12))
    assert mesh_diameter(box) == pytest.approx(np.sqrt(0.03 ** 2 + 0.04 ** 2 + 0.12 ** 2), rel=1e-9)


def test_bad_meshes_raise_model_error():
    with pytest.raises(ModelError, match="empty"):
        build_model("e", 1, trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)))
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])
    with pytest.raises(ModelError, match="watertight"):
        build_model("o", 1, open_box)
    build_model("o", 1, open_box, check_watertight=False)  # allowed for scans
    mm = trimesh.creation.box(extents=(50.0, 40.0, 30.0))  # a mm mesh passed as metres
    with pytest.raises(ModelError, match="millimetres"):
        build_model("mm", 1, mm)
    nan = box.copy()
    nan.vertices[0, 0] = np.nan
    with pytest.raises(ModelError, match="NaN"):
        build_model("n", 1, nan)
    with pytest.raises(ModelError, match="Trimesh"):
        build_model("x", 1, "not a mesh")
    with pytest.raises(ModelError, match="proper rotation"):
        build_model("r", 1, box, symmetries_discrete=[np.diag([-1.0, 1, 1, 1])])


def test_parse_symmetry_groups():
    d, c = parse_symmetry("6:z,flip:x")
    assert len(d) == 11 and not c
    d, c = parse_symmetry(["cont:z", "flip:x"])
    assert len(d) == 1 and len(c) == 1
    np.testing.assert_allclose(c[0].axis, [0, 0, 1])
    assert parse_symmetry("none")[0].shape == (0, 4, 4)
    with pytest.raises(ModelError, match="axis"):
        parse_symmetry("cont:w")
    with pytest.raises(ModelError, match="not understood"):
        parse_symmetry("spin:z")


def test_import_mesh_mm_and_symmetry_check(tmp_path, lib):
    src = lib["spacer_ring"].mesh.copy()
    src.apply_scale(1000.0)
    p = tmp_path / "ring_mm.stl"
    src.export(p)
    m = import_mesh(p, "ring", units="mm", symmetry="cont:z,flip:x", obj_id=101, with_grasps=False)
    assert m.diameter == pytest.approx(lib["spacer_ring"].diameter, rel=1e-6)
    assert m.adds_symmetric and len(m.symmetries_continuous) == 1
    with pytest.raises(ModelError, match="millimetres"):
        import_mesh(p, "ring", units="m", with_grasps=False)
    with pytest.raises(ModelError, match="declared"):
        import_mesh(p, "ring", units="mm", symmetry="cont:x", with_grasps=False)
    with pytest.raises(ModelError, match="does not exist"):
        import_mesh(tmp_path / "nope.ply", "x")
    (tmp_path / "empty.ply").write_text("")
    with pytest.raises(ModelError):
        import_mesh(tmp_path / "empty.ply", "x")


def test_check_symmetries_passes_true_ones(lib):
    m = lib["hex_nut"]
    assert check_symmetries(m.mesh, m.symmetries_discrete, m.symmetries_continuous, tol=1e-5) < 1e-5


def test_build_builtin_into_dir_roundtrips(tmp_path):
    lib = build_builtin(tmp_path / "b", with_grasps=False, progress=False)
    idx = json.loads((tmp_path / "b" / "index.json").read_text())
    assert [e["obj_id"] for e in idx["objects"]] == sorted(lib.ids)
    meta = json.loads((tmp_path / "b" / "hex_nut.json").read_text())
    assert {"name", "obj_id", "diameter", "bbox_min", "bbox_size", "symmetries_discrete",
            "symmetries_continuous", "keypoints", "color"} <= set(meta)
    again = load_library_dir(tmp_path / "b")
    for m in lib:
        np.testing.assert_allclose(again[m.name].keypoints, m.keypoints)
        np.testing.assert_allclose(again[m.name].symmetries_discrete, m.symmetries_discrete.reshape(-1, 4, 4))
    # two copies of the built-ins clash on names/ids: merging must refuse, not shadow
    with pytest.raises(ModelError, match="already"):
        load_library(f"builtin+{tmp_path / 'b'}")


def test_shipped_files_are_small_and_loadable_without_pickle(lib):
    from cellpose6d.objects.library import builtin_dir

    d = builtin_dir()
    total = sum(p.stat().st_size for p in d.iterdir())
    assert total < 3_000_000
    for p in d.glob("*_grasps.npz"):
        with np.load(p, allow_pickle=False) as z:
            assert z["T_obj_grasp"].shape[1:] == (4, 4)


def test_builtin_ships_inside_the_package(monkeypatch, lib):
    """The built-in parts load from package data, also without the repository around them
    (an installed wheel): every file the index names is in the package and is package data."""
    import tomllib
    from pathlib import Path

    import cellpose6d
    import cellpose6d.objects.library as L

    pkg = Path(cellpose6d.__file__).resolve().parent
    d = L.builtin_dir()
    assert d.is_relative_to(pkg)
    pyproject = tomllib.loads((pkg.parent / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["cellpose6d"]
    shipped = {p for g in globs for p in pkg.glob(g)}
    for e in json.loads((d / "index.json").read_text())["objects"]:
        for suffix in (".ply", ".json", "_grasps.npz"):
            f = d / f"{e['name']}{suffix}"
            assert f.is_file() and f in shipped, f
    monkeypatch.setattr(L, "repo_objects_dir", lambda: None)
    again = L.load_builtin()
    assert again.names == lib.names
    for m in lib:
        np.testing.assert_array_equal(again[m.name].mesh.vertices, m.mesh.vertices)
