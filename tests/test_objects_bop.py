"""BOP models folders: export/import round trip, real ycbv/lmo models, CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cellpose6d.cli import main
from cellpose6d.errors import ModelError
from cellpose6d.objects import load_builtin, load_library
from cellpose6d.objects.library import export_bop, load_bop_models, load_library_dir
from conftest import shared_path


@pytest.fixture(scope="module")
def lib():
    return load_builtin(with_grasps=False)


def test_export_then_load_bop_roundtrip(tmp_path, lib):
    out = export_bop(lib, tmp_path / "models")
    info = json.loads((out / "models_info.json").read_text())
    nut = info[str(lib["hex_nut"].obj_id)]
    assert nut["diameter"] == pytest.approx(lib["hex_nut"].diameter * 1e3)
    assert len(nut["symmetries_discrete"]) == 11 and all(len(s) == 16 for s in nut["symmetries_discrete"])
    shaft = info[str(lib["stepped_shaft"].obj_id)]
    assert shaft["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    assert "symmetries_discrete" not in shaft
    # meshes in mm
    raw = trimesh.load(out / f"obj_{lib['housing'].obj_id:06d}.ply", process=False)
    assert max(raw.extents) == pytest.approx(120.0, abs=1e-3)
    back = load_bop_models(out)
    assert sorted(back.ids) == sorted(lib.ids)
    for m in lib:
        b = back[m.obj_id]
        assert b.name == f"obj_{m.obj_id:06d}"
        assert b.diameter == pytest.approx(m.diameter, rel=1e-9)
        np.testing.assert_allclose(b.symmetries_discrete, m.symmetries_discrete.reshape(-1, 4, 4), atol=1e-9)
        assert len(b.symmetries_continuous) == len(m.symmetries_continuous)
        for c1, c2 in zip(b.symmetries_continuous, m.symmetries_continuous):
            np.testing.assert_allclose(c1.axis, c2.axis)
            np.testing.assert_allclose(c1.offset, c2.offset, atol=1e-12)
        assert b.adds_symmetric == m.adds_symmetric
        np.testing.assert_array_equal(b.color, m.color)
        np.testing.assert_allclose(b.mesh.vertices, m.mesh.vertices, atol=1e-6)
    assert len(load_bop_models(out, obj_ids=[3])) == 1
    with pytest.raises(ModelError, match="not listed"):
        load_bop_models(out, obj_ids=[99])


def test_bop_flags_from_symmetries_when_no_adds_file(tmp_path, lib):
    out = export_bop(lib, tmp_path / "m")
    (out / "adds_symmetric_obj_ids.json").unlink()
    back = load_bop_models(out)
    assert back["obj_000001"].adds_symmetric is False and back["obj_000003"].adds_symmetric is True


def test_malformed_bop_folder(tmp_path):
    with pytest.raises(ModelError, match="models_info"):
        load_bop_models(tmp_path)
    (tmp_path / "models_info.json").write_text("{not json")
    with pytest.raises(ModelError, match="JSON"):
        load_bop_models(tmp_path)
    (tmp_path / "models_info.json").write_text(json.dumps({"1": {"diameter": 10.0}}))
    with pytest.raises(ModelError, match="missing"):
        load_bop_models(tmp_path)


@pytest.mark.shared
def test_ycbv_models_load():
    d = shared_path("ycbv", "models")
    lib = load_bop_models(d)
    assert len(lib) == 21
    info = json.loads((d / "models_info.json").read_text())
    adds = set(json.loads((d / "adds_symmetric_obj_ids.json").read_text()))
    for m in lib:
        assert m.diameter == pytest.approx(info[str(m.obj_id)]["diameter"] * 1e-3)
        assert 0.03 < max(m.mesh.extents) < 0.5  # metres now
        assert m.adds_symmetric == (m.obj_id in adds)
        assert m.keypoints.shape == (8, 3) and m.points.shape == (2000, 3)
    assert load_library(str(d)).ids == lib.ids


@pytest.mark.shared
def test_lmo_models_load_with_colours_and_symmetries():
    d = shared_path("lmo", "models")
    lib = load_bop_models(d, obj_ids=[1, 10])
    assert lib[1].color.tolist() != [160, 160, 170]       # vertex colours carried
    assert len(lib[10].symmetries_discrete) >= 1           # eggbox is BOP-symmetric
    assert lib[10].adds_symmetric and not lib[1].adds_symmetric


def test_cli_add_list_export(tmp_path, lib, capsys):
    mesh = lib["flange"].mesh.copy()
    mesh.apply_scale(1000.0)
    src = tmp_path / "flange_mm.ply"
    mesh.export(src)
    user = tmp_path / "user"
    rc = main(["objects", "add", str(src), "--name", "my_flange", "--units", "mm", "--symmetry", "6:z",
               "--library", str(user)])
    assert rc == 0
    for suffix in (".ply", ".json", "_grasps.npz"):
        assert (user / f"my_flange{suffix}").is_file()
    meta = json.loads((user / "my_flange.json").read_text())
    assert meta["obj_id"] == 101 and len(meta["symmetries_discrete"]) == 5 and meta["n_grasps"] >= 50
    ul = load_library_dir(user)
    assert ul["my_flange"].diameter == pytest.approx(lib["flange"].diameter, rel=1e-6)
    # same name again needs --force; a wrong symmetry is refused with a clear error (rc 2)
    assert main(["objects", "add", str(src), "--name", "my_flange", "--units", "mm", "--library", str(user)]) == 2
    assert main(["objects", "add", str(src), "--name", "f2", "--units", "mm", "--symmetry", "flip:x",
                 "--library", str(user), "--no-grasps"]) == 2
    assert "declared" in capsys.readouterr().err
    # combined spec, list and export
    assert main(["objects", "list", "--library", f"builtin+{user}"]) == 0
    out = capsys.readouterr().out
    assert "my_flange" in out and "hex_nut" in out
    bop = tmp_path / "bop"
    assert main(["objects", "export-bop", str(bop), "--library", f"builtin+{user}"]) == 0
    info = json.loads((bop / "models_info.json").read_text())
    assert sorted(int(k) for k in info) == sorted(lib.ids + [101])
    assert (bop / "obj_000101.ply").is_file()


def test_fast_ascii_ply_reader_matches_trimesh(tmp_path, lib):
    from cellpose6d.objects.bop_models import read_ply

    m = lib["pipe_tee"].mesh.copy()
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([10, 20, 30, 255], (len(m.vertices), 1)))
    p = tmp_path / "a.ply"
    p.write_bytes(trimesh.exchange.ply.export_ply(m, encoding="ascii"))
    a, b = read_ply(p), trimesh.load(p, force="mesh", process=False)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.visual.vertex_colors[:, :3], 10 * np.arange(1, 4)[None].repeat(len(a.vertices), 0))
