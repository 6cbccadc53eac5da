"""Building, storing and loading object models.

- :func:`build_model` (cellpose6d.objects.meshes) turns a mesh (m) + metadata into an
  :class:`ObjectModel` (diameter, surface samples + normals, FPS keypoints) after validating it.
- A *library dir* holds, per part, ``NAME.ply`` (mesh, metres), ``NAME.json`` (metadata) and
  ``NAME_grasps.npz`` (grasp set), plus ``index.json`` listing the parts in id order. The
  built-in parts ship as such a folder inside the package (``cellpose6d/objects/builtin/``),
  so they never depend on the CSG library's triangulation at install time;
  ``cellpose6d objects build-builtin --out DIR`` regenerates them from code.
- BOP ``models/`` folders: :func:`load_bop_models`, :func:`export_bop` (cellpose6d.objects.bop_models).
- :func:`load_library` resolves a spec string: "builtin", a BOP models dir, a library dir, or
  several of these joined by "+".
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import trimesh

from ..errors import ModelError
from .meshes import build_model, mesh_diameter, sample_surface, validate_mesh
from .model import ContinuousSymmetry, GraspSet, ObjectLibrary, ObjectModel

FORMAT_VERSION = 1


# ---------------------------------------------------------------- symmetry checks

def symmetry_error(mesh: trimesh.Trimesh, T: np.ndarray, n: int = 500, seed: int = 0) -> float:
    """Max distance (m) from ``T``-transformed surface samples to the untransformed surface:
    ~0 when the 4x4 ``T`` is a symmetry of the mesh."""
    pts, _ = sample_surface(mesh, n, seed=seed)
    q = pts @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    _, dist, _ = trimesh.proximity.closest_point(mesh, q)
    return float(np.max(dist))


def continuous_transform(sym: ContinuousSymmetry, angle: float) -> np.ndarray:
    """4x4 rotation by ``angle`` rad about the continuous symmetry's axis through its offset."""
    return trimesh.transformations.rotation_matrix(angle, sym.axis, point=sym.offset)


# ---------------------------------------------------------------- library dirs (json + ply + npz)

def model_metadata(model: ObjectModel) -> dict:
    """JSON-ready metadata of a model (metres)."""
    b = np.asarray(model.mesh.bounds)
    return {
        "format_version": FORMAT_VERSION,
        "name": model.name,
        "obj_id": int(model.obj_id),
        "units": "m",
        "diameter": float(model.diameter),
        "bbox_min": b[0].tolist(),
        "bbox_size": (b[1] - b[0]).tolist(),
        "symmetries_discrete": [T.tolist() for T in model.symmetries_discrete],
        "symmetries_continuous": [{"axis": c.axis.tolist(), "offset": c.offset.tolist()}
                                  for c in model.symmetries_continuous],
        "adds_symmetric": bool(model.adds_symmetric),
        "keypoints": model.keypoints.tolist(),
        "color": [int(c) for c in model.color],
        "n_faces": int(len(model.mesh.faces)),
        "watertight": bool(model.mesh.is_watertight),
        "n_grasps": len(model.grasps),
    }


def save_model(model: ObjectModel, lib_dir: str | Path, extra: dict | None = None) -> None:
    """Write NAME.ply / NAME.json / NAME_grasps.npz into ``lib_dir`` and update index.json."""
    d = Path(lib_dir)
    d.mkdir(parents=True, exist_ok=True)
    meta = model_metadata(model)
    if extra:
        meta.update(extra)
    (d / f"{model.name}.ply").write_bytes(trimesh.exchange.ply.export_ply(model.mesh, encoding="binary",
                                                                           include_attributes=False))
    (d / f"{model.name}.json").write_text(json.dumps(meta, indent=1) + "\n")
    save_grasps(model.grasps, d / f"{model.name}_grasps.npz")
    _update_index(d, model.name, model.obj_id)


def save_grasps(g: GraspSet, path: str | Path) -> None:
    """GraspSet -> .npz of plain float arrays (readable with allow_pickle=False)."""
    with open(path, "wb") as f:  # np.savez_compressed is deterministic given the arrays
        np.savez_compressed(f, T_obj_grasp=np.asarray(g.T_obj_grasp, np.float64).reshape(-1, 4, 4),
                            widths=np.asarray(g.widths, np.float64), scores=np.asarray(g.scores, np.float64))


def load_grasps(path: str | Path) -> GraspSet:
    p = Path(path)
    if not p.is_file():
        return GraspSet.empty()
    try:
        with np.load(p, allow_pickle=False) as z:
            T, w, s = z["T_obj_grasp"], z["widths"], z["scores"]
    except (OSError, ValueError, KeyError, EOFError) as e:  # not an npz, pickled data, missing arrays
        raise ModelError(f"{p}: not a readable grasp file ({type(e).__name__}: {e}); expected an npz with "
                         "T_obj_grasp, widths, scores") from e
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(w) != len(T) or len(s) != len(T):
        raise ModelError(f"{p}: grasp file is malformed (T_obj_grasp {T.shape}, widths {w.shape}, "
                         f"scores {s.shape}); expected (G,4,4), (G,), (G,)")
    return GraspSet(T, w, s)


def _index_path(d: Path) -> Path:
    return d / "index.json"


def read_index(lib_dir: str | Path) -> list[dict]:
    """[{"name", "obj_id"}] of a library dir, in id order (from index.json, else from *.json)."""
    d = Path(lib_dir)
    ip = _index_path(d)
    if ip.is_file():
        try:
            entries = json.loads(ip.read_text())["objects"]
        except (ValueError, KeyError, TypeError) as e:
            raise ModelError(f"{ip}: malformed library index ({e}); expected {{'objects': [{{name, obj_id}}]}}")
    else:
        entries = []
        for jp in sorted(d.glob("*.json")):
            try:
                m = json.loads(jp.read_text())
            except ValueError:
                continue
            if isinstance(m, dict) and "obj_id" in m and "name" in m:
                entries.append({"name": m["name"], "obj_id": int(m["obj_id"])})
    return sorted(entries, key=lambda e: int(e["obj_id"]))


def _update_index(d: Path, name: str, obj_id: int) -> None:
    entries = [e for e in read_index(d) if e["name"] != name] if _index_path(d).is_file() else []
    entries.append({"name": name, "obj_id": int(obj_id)})
    entries.sort(key=lambda e: int(e["obj_id"]))
    _index_path(d).write_text(json.dumps({"format_version": FORMAT_VERSION, "objects": entries}, indent=1) + "\n")


def load_model(lib_dir: str | Path, name: str, with_grasps: bool = True, n_points: int = 2000,
               seed: int = 0) -> ObjectModel:
    """One model of a library dir (metadata as stored: keypoints and diameter are not recomputed)."""
    d = Path(lib_dir)
    jp, mp = d / f"{name}.json", d / f"{name}.ply"
    if not jp.is_file() or not mp.is_file():
        raise ModelError(f"library {d}: {name}.json / {name}.ply missing; expected both")
    try:
        meta = json.loads(jp.read_text())
    except ValueError as e:
        raise ModelError(f"{jp}: not valid JSON: {e}") from e
    for k in ("name", "obj_id", "diameter"):
        if k not in meta:
            raise ModelError(f"{jp}: missing key {k!r}")
    try:
        mesh = trimesh.load(mp, force="mesh", process=True)
    except Exception as e:  # trimesh raises many types (UnicodeDecodeError, ValueError, ...) for corrupt files
        raise ModelError(f"{mp}: cannot read the mesh ({type(e).__name__}: {e}); expected a valid PLY") from e
    sc = [ContinuousSymmetry(np.asarray(c["axis"], float), np.asarray(c.get("offset", [0, 0, 0]), float))
          for c in meta.get("symmetries_continuous", [])]
    grasps = load_grasps(d / f"{name}_grasps.npz") if with_grasps else None
    kp = meta.get("keypoints")
    return build_model(meta["name"], int(meta["obj_id"]), mesh,
                       symmetries_discrete=meta.get("symmetries_discrete"), symmetries_continuous=sc,
                       adds_symmetric=meta.get("adds_symmetric"), color=meta.get("color"), n_points=n_points,
                       grasps=grasps, check_watertight=bool(meta.get("watertight", True)), seed=seed,
                       diameter=float(meta["diameter"]),
                       keypoints=None if kp is None else np.asarray(kp, float))


def load_library_dir(lib_dir: str | Path, with_grasps: bool = True, names: list[str] | None = None
                     ) -> ObjectLibrary:
    d = Path(lib_dir)
    if not d.is_dir():
        raise ModelError(f"library dir {d} does not exist")
    entries = read_index(d)
    if not entries:
        raise ModelError(f"library dir {d} has no objects (expected index.json or NAME.json + NAME.ply)")
    models = [load_model(d, e["name"], with_grasps=with_grasps) for e in entries
              if names is None or e["name"] in names]
    return ObjectLibrary(models, source=str(d))


# ---------------------------------------------------------------- built-in library

def repo_objects_dir() -> Path | None:
    """The repository's top-level ``objects/`` folder, or None in an installed wheel."""
    root = Path(__file__).resolve().parents[2]
    d = root / "objects"
    if d.is_dir() and (root / "pyproject.toml").is_file():
        return d
    return None


def builtin_dir() -> Path:
    """The shipped built-in parts' library folder (package data)."""
    return Path(__file__).resolve().parent / "builtin"


def user_library_dir() -> Path:
    """Default user library: ``<repo>/objects/user`` in a checkout, else a per-user cache dir
    (``$CELLPOSE6D_CACHE`` or ``~/.cache/cellpose6d``)."""
    d = repo_objects_dir()
    if d is not None:
        return d / "user"
    cache = Path(os.environ.get("CELLPOSE6D_CACHE", Path.home() / ".cache" / "cellpose6d"))
    return cache / "objects" / "user"


def build_builtin(out_dir: str | Path, with_grasps: bool = True, seed: int = 0,
                  progress: bool = True) -> ObjectLibrary:
    """Generate the built-in parts (mesh, metadata, grasps) into ``out_dir`` from code.
    Deterministic for one CSG library version; another manifold3d version may triangulate
    differently (same geometry, other vertices), which is why the shipped files are loaded,
    not regenerated."""
    from ..cell import GripperGeometry
    from .parts import make_builtin_parts

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for p in out.glob("*"):
        if p.suffix in (".ply", ".json", ".npz"):
            p.unlink()
    specs = make_builtin_parts()
    it = specs
    if progress:
        from tqdm import tqdm
        it = tqdm(specs, desc="built-in parts", unit="part")
    models = []
    for spec in it:
        m = build_model(spec.name, spec.obj_id, spec.mesh, symmetries_discrete=spec.symmetries_discrete,
                        symmetries_continuous=spec.symmetries_continuous, color=spec.color, seed=seed)
        if with_grasps:
            from .grasps import sample_antipodal_grasps
            m.grasps = sample_antipodal_grasps(m.mesh, GripperGeometry(), seed=seed)
        save_model(m, out, extra={"description": spec.description})
        models.append(m)
    return ObjectLibrary(models, source=str(out))


def load_builtin(with_grasps: bool = True) -> ObjectLibrary:
    """The built-in industrial parts, from the files shipped in the package."""
    d = builtin_dir()
    if not _index_path(d).is_file():
        raise ModelError(f"the built-in parts' files are missing from {d}; reinstall cellpose6d "
                         "or regenerate them with 'cellpose6d objects build-builtin --out DIR'")
    lib = load_library_dir(d, with_grasps=with_grasps)
    lib.source = "builtin"
    return lib


# ---------------------------------------------------------------- specs

def load_library(spec: str, with_grasps: bool = True) -> ObjectLibrary:
    """Resolve a library spec: "builtin", a BOP ``models/`` dir (has models_info.json), a library
    dir (has index.json or NAME.json files), or several joined by "+" (ids must not clash)."""
    parts = [s for s in str(spec).split("+") if s.strip()]
    if not parts:
        raise ModelError("empty object library spec; expected 'builtin', a BOP models dir or a library dir")
    libs = [_load_one(s.strip(), with_grasps) for s in parts]
    if len(libs) == 1:
        return libs[0]
    out = ObjectLibrary(source=spec)
    for lib in libs:
        for m in lib:
            out.add(m)
    return out


def _load_one(spec: str, with_grasps: bool) -> ObjectLibrary:
    if spec == "builtin":
        return load_builtin(with_grasps=with_grasps)
    p = Path(spec)
    if not p.is_dir():
        raise ModelError(f"object library {spec!r}: not 'builtin' and not a directory")
    if (p / "models_info.json").is_file():
        from .bop_models import load_bop_models
        return load_bop_models(p)
    if (p / "models").is_dir() and (p / "models" / "models_info.json").is_file():
        from .bop_models import load_bop_models
        return load_bop_models(p / "models")
    return load_library_dir(p, with_grasps=with_grasps)


# ---------------------------------------------------------------- user meshes

_AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}


def parse_symmetry(spec: str | list[str] | None) -> tuple[np.ndarray, list[ContinuousSymmetry]]:
    """Symmetry spec -> (discrete (S,4,4) without identity, continuous list), axes through the
    object origin. Terms, joined by "," or "+" (or given as a list):
    ``none``; ``cont:AXIS`` continuous about AXIS; ``N:AXIS`` N-fold about AXIS (N >= 2);
    ``flip:AXIS`` 180 degrees about AXIS. AXIS is x, y or z. The discrete part is the group
    generated by all discrete terms, e.g. "6:z,flip:x" is a hex nut (11 elements) and
    "cont:z,flip:x" a plain cylinder."""
    from .parts import close_group, rot

    if spec is None:
        return np.zeros((0, 4, 4)), []
    terms = spec if isinstance(spec, (list, tuple)) else [spec]
    toks = [t.strip().lower() for s in terms for t in str(s).replace("+", ",").split(",") if t.strip()]
    gens, cont = [], []
    for t in toks:
        if t == "none":
            continue
        kind, _, ax = t.partition(":")
        if ax not in _AXES:
            raise ModelError(f"symmetry term {t!r}: axis must be x, y or z; expected e.g. 'cont:z', '6:z', 'flip:x'")
        if kind == "cont":
            cont.append(ContinuousSymmetry(_AXES[ax].copy()))
        elif kind == "flip":
            gens.append(rot(ax, np.pi))
        elif kind.isdigit() and int(kind) >= 2:
            gens.append(rot(ax, 2 * np.pi / int(kind)))
        else:
            raise ModelError(f"symmetry term {t!r} not understood; expected none, cont:AXIS, N:AXIS (N>=2) or flip:AXIS")
    disc = close_group(gens) if gens else np.zeros((0, 4, 4))
    return disc, cont


def check_symmetries(mesh: trimesh.Trimesh, discrete: np.ndarray, continuous: list[ContinuousSymmetry],
                     tol: float, name: str = "object") -> float:
    """Max symmetry deviation (m) over the declared symmetries (continuous ones at 7 angles);
    raises ModelError naming the first one that moves the surface by more than ``tol`` m."""
    worst = 0.0
    checks = [(f"discrete symmetry #{i}", T) for i, T in enumerate(discrete)]
    for j, c in enumerate(continuous):
        checks += [(f"continuous symmetry #{j} at {np.rad2deg(a):.0f} deg", continuous_transform(c, a))
                   for a in np.linspace(0.3, 2 * np.pi - 0.3, 7)]
    for label, T in checks:
        e = symmetry_error(mesh, T, n=300)
        if e > tol:
            raise ModelError(f"object {name!r}: declared {label} moves the surface by up to {e * 1e3:.2f} mm "
                             f"(> {tol * 1e3:.2f} mm); expected a transform that maps the mesh onto itself "
                             "(check the axis and that it passes through the origin, or use --center)")
        worst = max(worst, e)
    return worst


def import_mesh(path: str | Path, name: str, units: str = "m", symmetry: str | list[str] | None = None, *,
                obj_id: int = 1, center: bool = False, check_watertight: bool = True, with_grasps: bool = True,
                gripper=None, seed: int = 0, symmetry_tol: float | None = None, color=None) -> ObjectModel:
    """A user's mesh file (PLY/STL/OBJ/...) as an ObjectModel with diameter, keypoints and grasps.

    ``units`` "m" or "mm" (scaled to metres); ``symmetry`` see :func:`parse_symmetry` (axes
    through the object origin; ``center`` first moves the origin to the bounding-box centre).
    Declared symmetries are verified on the mesh (tolerance ``symmetry_tol`` m, default
    1 % of the diameter). Raises ModelError for an unreadable, empty, open (with
    ``check_watertight``) or wrong-unit mesh, or a symmetry that does not hold.
    """
    p = Path(path)
    if not p.is_file():
        raise ModelError(f"mesh file {p} does not exist")
    if units not in ("m", "mm"):
        raise ModelError(f"units must be 'm' or 'mm', got {units!r}")
    if not name or not all(ch.isalnum() or ch in "_-" for ch in name):
        raise ModelError(f"object name {name!r}: expected letters, digits, '_' or '-'")
    try:
        mesh = trimesh.load(p, force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ModelError(f"cannot read mesh {p}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh):
        raise ModelError(f"{p}: not a triangle mesh (got {type(mesh).__name__})")
    if len(mesh.faces) and np.all(np.isfinite(mesh.vertices)):
        if units == "mm":
            mesh.apply_scale(1e-3)
        if center:
            mesh.apply_translation(-mesh.bounds.mean(axis=0))
    validate_mesh(mesh, name, check_watertight)
    disc, cont = parse_symmetry(symmetry)
    diam = mesh_diameter(mesh)
    if len(disc) or cont:
        check_symmetries(mesh, disc, cont, symmetry_tol if symmetry_tol is not None else 0.01 * diam, name)
    grasps = None
    if with_grasps:
        from .grasps import sample_antipodal_grasps
        grasps = sample_antipodal_grasps(mesh, gripper, seed=seed)
    return build_model(name, obj_id, mesh, symmetries_discrete=disc, symmetries_continuous=cont, color=color,
                       grasps=grasps, check_watertight=check_watertight, seed=seed, diameter=diam)


def next_user_id(lib_dir: str | Path, first: int = 101) -> int:
    """The next free obj_id of a user library (user parts start at 101, clear of built-in ids)."""
    ids = [int(e["obj_id"]) for e in read_index(lib_dir)] if Path(lib_dir).is_dir() else []
    return max([first - 1, *ids]) + 1


def export_bop(library: ObjectLibrary, out_dir: str | Path) -> Path:
    """Write a library as a BOP models folder (see cellpose6d.objects.bop_models.export_bop)."""
    from .bop_models import export_bop as _export
    return _export(library, out_dir)


def load_bop_models(models_dir: str | Path, obj_ids: list[int] | None = None, **kw) -> ObjectLibrary:
    """A BOP models folder as a library (see cellpose6d.objects.bop_models.load_bop_models)."""
    from .bop_models import load_bop_models as _load
    return _load(models_dir, obj_ids, **kw)
