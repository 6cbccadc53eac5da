"""``cellpose6d objects``: add a user mesh, list a library, export as BOP, rebuild the built-ins.

    cellpose6d objects add MESH --name N [--units mm] [--symmetry 6:z,flip:x] [--library DIR]
    cellpose6d objects list [--library SPEC]
    cellpose6d objects export-bop DIR [--library SPEC]
    cellpose6d objects build-builtin [--out DIR]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..errors import ModelError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="objects_cmd", required=True)

    a = sub.add_parser("add", help="import a mesh into a user library (mesh, metadata, keypoints, grasps)")
    a.add_argument("mesh", help="mesh file (PLY, STL, OBJ, ...)")
    a.add_argument("--name", required=True, help="object name (letters, digits, _ -)")
    a.add_argument("--units", choices=["m", "mm"], default="m", help="units of the mesh file (default m)")
    a.add_argument("--symmetry", action="append", default=None,
                   help="symmetry terms: none | cont:AXIS | N:AXIS | flip:AXIS (AXIS x|y|z, through the origin), "
                        "comma-separated or repeated, e.g. '6:z,flip:x'")
    a.add_argument("--library", default=None, help="user library dir (default objects/user)")
    a.add_argument("--id", type=int, default=None, help="obj_id (default: next free id >= 101)")
    a.add_argument("--center", action="store_true", help="move the origin to the bounding-box centre first")
    a.add_argument("--allow-open", action="store_true", help="accept a non-watertight mesh (e.g. a scan)")
    a.add_argument("--no-grasps", action="store_true", help="skip grasp sampling")
    a.add_argument("--cell", default=None, help="cell YAML whose gripper is used for grasps (default gripper)")
    a.add_argument("--force", action="store_true", help="replace an object of the same name")
    a.add_argument("--seed", type=int, default=0)

    ls = sub.add_parser("list", help="list a library")
    ls.add_argument("--library", default="builtin", help="builtin | BOP models dir | library dir (join with +)")

    e = sub.add_parser("export-bop", help="write a library as a BOP models folder (PLY in mm + models_info.json)")
    e.add_argument("dir")
    e.add_argument("--library", default="builtin")

    b = sub.add_parser("build-builtin", help="regenerate the built-in parts' files from code into a folder")
    b.add_argument("--out", required=True,
                   help="output dir (the shipped files are cellpose6d/objects/builtin; the tests compare "
                        "the generator with them by geometry)")
    b.add_argument("--no-grasps", action="store_true")
    b.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    return {"add": _add, "list": _list, "export-bop": _export, "build-builtin": _build}[args.objects_cmd](args)


def _add(args) -> int:
    from .library import import_mesh, load_model, next_user_id, read_index, save_model, user_library_dir

    lib_dir = Path(args.library) if args.library else user_library_dir()
    existing = {e["name"]: int(e["obj_id"]) for e in read_index(lib_dir)} if lib_dir.is_dir() else {}
    if args.name in existing and not args.force:
        raise ModelError(f"object {args.name!r} already in {lib_dir}; pass --force to replace it")
    obj_id = args.id if args.id is not None else existing.get(args.name, next_user_id(lib_dir))
    if obj_id in {i for n, i in existing.items() if n != args.name}:
        raise ModelError(f"obj_id {obj_id} already used in {lib_dir}")
    gripper = None
    if args.cell:
        from ..cell import Cell
        gripper = Cell.from_yaml(args.cell).gripper
    t0 = time.perf_counter()
    m = import_mesh(args.mesh, args.name, units=args.units, symmetry=args.symmetry, obj_id=obj_id,
                    center=args.center, check_watertight=not args.allow_open, with_grasps=not args.no_grasps,
                    gripper=gripper, seed=args.seed)
    save_model(m, lib_dir, extra={"source_mesh": str(args.mesh), "source_units": args.units})
    m = load_model(lib_dir, m.name)  # what later runs will see
    print(f"added {m.name} (id {m.obj_id}) to {lib_dir}: diameter {m.diameter * 1e3:.1f} mm, "
          f"{len(m.symmetries_discrete)} discrete + {len(m.symmetries_continuous)} continuous symmetries, "
          f"{len(m.keypoints)} keypoints, {len(m.grasps)} grasps ({time.perf_counter() - t0:.1f} s)")
    return 0


def _sym_str(m) -> str:
    parts = []
    if len(m.symmetries_discrete):
        parts.append(f"{len(m.symmetries_discrete)} discrete")
    for c in m.symmetries_continuous:
        parts.append("cont " + "/".join(f"{x:g}" for x in np.round(c.axis, 3)))
    return ", ".join(parts) or "none"


def _list(args) -> int:
    from .library import load_library

    lib = load_library(args.library)
    print(f"{'id':>4}  {'name':<22} {'diam mm':>8}  {'size mm':<18} {'faces':>6} {'grasps':>6}  symmetries")
    for m in sorted(lib, key=lambda m: m.obj_id):
        size = "x".join(f"{x:.0f}" for x in np.asarray(m.mesh.extents) * 1e3)
        print(f"{m.obj_id:>4}  {m.name:<22} {m.diameter * 1e3:8.1f}  {size:<18} {len(m.mesh.faces):>6} "
              f"{len(m.grasps):>6}  {_sym_str(m)}{'  (ADD-S)' if m.adds_symmetric else ''}")
    print(f"{len(lib)} objects from {lib.source}")
    return 0


def _export(args) -> int:
    from .library import export_bop, load_library

    lib = load_library(args.library, with_grasps=False)
    out = export_bop(lib, args.dir)
    print(f"wrote {len(lib)} models (PLY in mm) and models_info.json to {out}")
    return 0


def _build(args) -> int:
    from .library import build_builtin

    t0 = time.perf_counter()
    lib = build_builtin(args.out, with_grasps=not args.no_grasps, seed=args.seed)
    print(f"built {len(lib)} parts into {lib.source} in {time.perf_counter() - t0:.1f} s")
    for m in lib:
        print(f"  {m.obj_id:>2} {m.name:<14} {m.diameter * 1e3:6.1f} mm  {len(m.grasps):>4} grasps  {_sym_str(m)}")
    return 0
