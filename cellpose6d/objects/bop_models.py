"""BOP ``models/`` folders: load any as an ObjectLibrary (mm -> m), export a library as one.

BOP format: ``obj_XXXXXX.ply`` meshes in millimetres and ``models_info.json`` mapping the
obj_id (as a string) to ``diameter`` (mm), ``min_x/y/z``, ``size_x/y/z`` (mm) and optionally
``symmetries_discrete`` (list of 16 numbers: a row-major 4x4 with translation in mm) and
``symmetries_continuous`` (list of {"axis": [3], "offset": [3] mm}). ``adds_symmetric_obj_ids.json``
(a list of ids, as shipped with ycbv here) overrides which objects are scored with ADD-S.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from ..errors import ModelError
from .meshes import build_model, mesh_vertex_color
from .model import ContinuousSymmetry, ObjectLibrary, ObjectModel


def _read_json(p: Path):
    try:
        return json.loads(p.read_text())
    except ValueError as e:
        raise ModelError(f"{p}: not valid JSON ({e}); expected a BOP models_info.json") from e


def parse_models_info_entry(info: dict, where: str) -> dict:
    """One models_info.json entry -> dict(diameter m, symmetries_discrete (S,4,4) m,
    symmetries_continuous list[ContinuousSymmetry] m)."""
    if not isinstance(info, dict) or "diameter" not in info:
        raise ModelError(f"{where}: models_info entry has no 'diameter'; expected BOP models_info fields")
    sd = []
    for s in info.get("symmetries_discrete", []) or []:
        a = np.asarray(s, dtype=np.float64)
        if a.size != 16:
            raise ModelError(f"{where}: a symmetries_discrete entry has {a.size} numbers; expected 16 (row-major 4x4)")
        T = a.reshape(4, 4).copy()
        T[:3, 3] *= 1e-3
        sd.append(T)
    sc = []
    for c in info.get("symmetries_continuous", []) or []:
        if not isinstance(c, dict) or "axis" not in c:
            raise ModelError(f"{where}: a symmetries_continuous entry lacks 'axis'")
        sc.append(ContinuousSymmetry(np.asarray(c["axis"], float),
                                     np.asarray(c.get("offset", [0, 0, 0]), float) * 1e-3))
    return {"diameter": float(info["diameter"]) * 1e-3, "symmetries_discrete": np.array(sd).reshape(-1, 4, 4),
            "symmetries_continuous": sc}


def load_bop_models(models_dir: str | Path, obj_ids: list[int] | None = None, *, n_points: int = 2000,
                    n_keypoints: int = 8, with_grasps: bool = False, gripper=None, seed: int = 0,
                    progress: bool = False) -> ObjectLibrary:
    """A BOP models folder as an ObjectLibrary (metres, names "obj_%06d").

    Diameters and symmetries come from models_info.json; ADD-S flags from
    adds_symmetric_obj_ids.json when present, else "has a BOP symmetry". Meshes need not be
    watertight (scans). Grasps are not sampled unless ``with_grasps`` (slow on 30k-face scans;
    see ``grasps.ensure_grasps`` to compute them lazily per object).
    """
    d = Path(models_dir)
    ip = d / "models_info.json"
    if not ip.is_file():
        raise ModelError(f"{d}: no models_info.json; expected a BOP models folder")
    info = _read_json(ip)
    if not isinstance(info, dict):
        raise ModelError(f"{ip}: expected a mapping obj_id -> info")
    try:
        all_ids = sorted(int(k) for k in info)
    except ValueError as e:
        raise ModelError(f"{ip}: keys must be integer obj_ids ({e})") from e
    ids = all_ids if obj_ids is None else [int(i) for i in obj_ids]
    for i in ids:
        if str(i) not in info:
            raise ModelError(f"{ip}: obj_id {i} not listed (have {all_ids})")
    adds_ids = None
    ap = d / "adds_symmetric_obj_ids.json"
    if ap.is_file():
        adds_ids = {int(i) for i in _read_json(ap)}
    it = ids
    if progress:
        from tqdm import tqdm
        it = tqdm(ids, desc=f"BOP models {d.name}", unit="obj")
    models = []
    for i in it:
        mp = d / f"obj_{i:06d}.ply"
        if not mp.is_file():
            raise ModelError(f"{d}: mesh {mp.name} for obj_id {i} is missing")
        try:
            mesh = read_ply(mp)
        except Exception as e:  # corrupt files raise UnicodeDecodeError, ValueError, ... inside trimesh
            raise ModelError(f"{mp}: cannot read the mesh ({type(e).__name__}: {e}); expected a BOP PLY") from e
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ModelError(f"{mp}: not a triangle mesh (or empty)")
        color = mesh_vertex_color(mesh)
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64) * 1e-3, mesh.faces, process=False)
        meta = parse_models_info_entry(info[str(i)], f"{ip} obj {i}")
        adds = None if adds_ids is None else (i in adds_ids)
        models.append(build_model(f"obj_{i:06d}", i, mesh, symmetries_discrete=meta["symmetries_discrete"],
                                  symmetries_continuous=meta["symmetries_continuous"], adds_symmetric=adds,
                                  color=color, n_points=n_points, n_keypoints=n_keypoints,
                                  check_watertight=False, seed=seed, diameter=meta["diameter"]))
    if with_grasps:
        from .grasps import ensure_grasps
        for m in models:
            ensure_grasps(m, gripper, seed=seed)
    return ObjectLibrary(models, source=str(d))


def read_ply(path: str | Path) -> trimesh.Trimesh:
    """A PLY mesh as stored (no processing). ASCII triangle PLYs (LineMOD's) are parsed with a
    single numpy pass, ~20x faster than trimesh's line-by-line ASCII reader; everything
    else goes through trimesh."""
    p = Path(path)
    data = p.read_bytes()
    end = data.find(b"end_header")
    header = data[:end].decode("ascii", "replace").splitlines() if end > 0 else []
    if "format ascii 1.0" not in header:
        return trimesh.load(p, force="mesh", process=False)
    nv = nf = 0
    vprops: list[str] = []
    face_ok, elem = True, None
    for line in header:
        t = line.split()
        if t[:1] == ["element"]:
            elem = t[1]
            if elem == "vertex":
                nv = int(t[2])
            elif elem == "face":
                nf = int(t[2])
            else:
                face_ok = False  # other elements: leave to trimesh
        elif t[:1] == ["property"]:
            if elem == "vertex":
                vprops.append(t[-1])
            elif elem == "face" and not (t[1] == "list" and t[-1] in ("vertex_indices", "vertex_index")):
                face_ok = False
    try:
        tok = np.array(data[data.index(b"\n", end) + 1:].split(), dtype=np.float64)
        nvp = len(vprops)
        v = tok[:nv * nvp].reshape(nv, nvp)
        f = tok[nv * nvp:nv * nvp + 4 * nf].reshape(nf, 4)
        ok = face_ok and len(tok) == nv * nvp + 4 * nf and bool(np.all(f[:, 0] == 3))
    except (ValueError, IndexError):
        ok = False
    if not ok:
        return trimesh.load(p, force="mesh", process=False)
    ix = [vprops.index(k) for k in ("x", "y", "z")]
    mesh = trimesh.Trimesh(v[:, ix], f[:, 1:].astype(np.int64), process=False)
    if all(k in vprops for k in ("red", "green", "blue")):
        c = v[:, [vprops.index(k) for k in ("red", "green", "blue")]]
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.clip(c, 0, 255).astype(np.uint8))
    return mesh




def models_info_entry(model: ObjectModel) -> dict:
    """BOP models_info.json entry of a model (mm)."""
    b = np.asarray(model.mesh.bounds) * 1e3
    e = {"diameter": float(model.diameter) * 1e3,
         "min_x": float(b[0, 0]), "min_y": float(b[0, 1]), "min_z": float(b[0, 2]),
         "size_x": float(b[1, 0] - b[0, 0]), "size_y": float(b[1, 1] - b[0, 1]), "size_z": float(b[1, 2] - b[0, 2])}
    if len(model.symmetries_discrete):
        out = []
        for T in model.symmetries_discrete:
            T = np.array(T, dtype=np.float64)
            T[:3, 3] *= 1e3
            out.append([float(x) for x in T.reshape(-1)])
        e["symmetries_discrete"] = out
    if model.symmetries_continuous:
        e["symmetries_continuous"] = [{"axis": [float(x) for x in c.axis],
                                       "offset": [float(x) * 1e3 for x in c.offset]}
                                      for c in model.symmetries_continuous]
    return e


def export_bop(library: ObjectLibrary, out_dir: str | Path) -> Path:
    """Write ``library`` as a BOP models folder: obj_XXXXXX.ply (mm, vertex colours),
    models_info.json, plus names.json and adds_symmetric_obj_ids.json. Returns out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    info, names, adds = {}, {}, []
    for m in sorted(library, key=lambda m: m.obj_id):
        mm = trimesh.Trimesh(np.asarray(m.mesh.vertices) * 1e3, m.mesh.faces, process=False)
        mm.visual = trimesh.visual.ColorVisuals(mm, vertex_colors=np.tile(np.r_[m.color, 255].astype(np.uint8),
                                                                          (len(mm.vertices), 1)))
        (out / f"obj_{m.obj_id:06d}.ply").write_bytes(trimesh.exchange.ply.export_ply(mm, encoding="binary"))
        info[str(m.obj_id)] = models_info_entry(m)
        names[str(m.obj_id)] = m.name
        if m.adds_symmetric:
            adds.append(int(m.obj_id))
    (out / "models_info.json").write_text(json.dumps(info, indent=1) + "\n")
    (out / "names.json").write_text(json.dumps(names, indent=1) + "\n")
    (out / "adds_symmetric_obj_ids.json").write_text(json.dumps(adds) + "\n")
    return out
