"""``cellpose6d calibrate intrinsics|handeye|register|simulate``: calibrate a cell's camera and
hand-eye transform and merge the results into its cell YAML (see docs/calibration.md)."""
from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

import numpy as np
import yaml

from ..errors import ConfigError, InputError
from ..yamlio import read_yaml_mapping

BOARD_HELP = ("board spec, lengths in mm: charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy] "
              "(e.g. charuco:8x6:30:22:DICT_5X5_100) or chessboard:COLSxROWS:SQUARE_MM")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="calib_cmd", required=True)

    q = sub.add_parser("intrinsics", help="camera matrix + distortion from board images")
    q.add_argument("images", nargs="+", help="board images (PNG/JPG) of one camera")
    q.add_argument("--board", required=True, help=BOARD_HELP)
    q.add_argument("--model", type=int, choices=(5, 8), default=5,
                   help="distortion coefficients: 5 (k1 k2 p1 p2 k3) or 8 (rational model)")
    q.add_argument("--cell", required=True, help="cell YAML to write / merge into (e.g. calibration/mycell.yaml)")
    q.add_argument("--force", action="store_true", help="replace values already in the cell file")
    q.add_argument("--report-dir", default=None, help="folder for coverage.png and intrinsics.json "
                                                      "(default: beside the cell file, <cell>_calibration/)")

    h = sub.add_parser("handeye", help="T_base_cam (eye-to-hand) or T_tcp_cam (eye-in-hand) from robot poses + images")
    g = h.add_mutually_exclusive_group(required=True)
    g.add_argument("--eye-in-hand", action="store_true", help="camera on the robot tool, board fixed")
    g.add_argument("--eye-to-hand", action="store_true", help="camera fixed in the cell, board held by the tool")
    h.add_argument("--robot-poses", required=True, help="T_base_tcp per image: .json or .csv (docs/calibration.md)")
    h.add_argument("--units", choices=("mm", "m"), default=None,
                   help="robot translation units (required for CSV; must match a JSON file's 'units')")
    h.add_argument("--rotation", choices=("rotvec", "quat", "euler-xyz"), default=None,
                   help="CSV rotation columns: rotvec rx,ry,rz | quat qw,qx,qy,qz | euler-xyz roll,pitch,yaw")
    h.add_argument("--angles", choices=("deg", "rad"), default=None, help="angle unit for rotvec / euler-xyz")
    h.add_argument("images", nargs="+", help="board images, one per robot pose (matched by file name)")
    h.add_argument("--board", required=True, help=BOARD_HELP)
    h.add_argument("--cell", required=True, help="cell YAML holding the calibrated camera; the result is merged into it")
    h.add_argument("--intrinsics", default=None, help="read the camera from this cell YAML instead of --cell")
    h.add_argument("--force", action="store_true", help="replace a T_base_cam / T_tcp_cam already in the cell file")
    h.add_argument("--robot-repeatability", nargs=2, type=float, default=(0.1, 0.02), metavar=("MM", "DEG"),
                   help="robot pose repeatability (translation mm, rotation deg) for the maximum-likelihood "
                        "refinement (default 0.1 0.02)")
    h.add_argument("--refine-intrinsics", action="store_true",
                   help="refine the camera jointly with the hand-eye (maximum likelihood) and write it too "
                        "(replaces the cell's camera: needs --force)")
    h.add_argument("--report-dir", default=None, help="folder for handeye.json (default <cell>_calibration/)")

    r = sub.add_parser("register", help="depth -> colour registration and depth-scale check against the board")
    r.add_argument("--cell", required=True, help="cell YAML with the colour camera (camera: K, dist)")
    r.add_argument("--depth", required=True, help="depth PNG (uint16) of the depth camera")
    r.add_argument("--depth-scale", type=float, required=True, help="metres per depth unit (0.001 = mm)")
    r.add_argument("--depth-camera", required=True,
                   help="YAML: {K, width, height, dist (optional), T_color_depth (4x4, m)}")
    r.add_argument("--color", required=True, help="colour image showing the board")
    r.add_argument("--board", required=True, help=BOARD_HELP)
    r.add_argument("--out", default=None, help="write the registered depth (uint16 PNG, same depth scale) here")
    r.add_argument("--write-cell", action="store_true", help="merge depth_camera + the check into the cell file")
    r.add_argument("--force", action="store_true", help="replace a depth_camera already in the cell file")

    s = sub.add_parser("simulate", help="write a simulated calibration data set with known truth")
    s.add_argument("out", help="output folder")
    s.add_argument("--board", default="charuco:8x6:30:22:DICT_5X5_100", help=BOARD_HELP)
    s.add_argument("--views", type=int, default=15)
    s.add_argument("--size", default="1280x960", help="image WxH (the lens scales with it)")
    s.add_argument("--eye-in-hand", action="store_true", help="camera on the tool (default: eye-to-hand)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", type=float, default=2.0, help="grey-level noise sigma")
    s.add_argument("--blur", type=float, default=0.7, help="Gaussian blur sigma (px)")
    s.add_argument("--supersample", type=int, default=3, help="sub-pixels per pixel side (anti-aliasing)")
    s.add_argument("--rgbd", action="store_true",
                   help="also write depth.png (mm), color.png and depth_camera.yaml of a depth camera beside it")


def _command(args: argparse.Namespace) -> str:
    """The command line, rebuilt from the parsed arguments (recorded in the cell file)."""
    parts = ["cellpose6d", "calibrate", args.calib_cmd]
    skip = {"command", "calib_cmd", "_run", "images", "out"}
    for k, v in vars(args).items():
        if k in skip or v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        parts += [flag] if v is True else [flag, *map(str, v)] if isinstance(v, (list, tuple)) else [flag, str(v)]
    if getattr(args, "out", None) is not None and args.calib_cmd == "simulate":
        parts.append(args.out)
    parts += list(getattr(args, "images", []) or [])
    return shlex.join(parts)


def _report_dir(args: argparse.Namespace) -> Path:
    if args.report_dir:
        return Path(args.report_dir)
    c = Path(args.cell)
    return c.with_name(c.stem + "_calibration")


def _cell_camera(path: str):
    from ..cell import Cell

    return Cell.from_yaml(path).intrinsics


def run(args: argparse.Namespace) -> int:
    return {"intrinsics": _intrinsics, "handeye": _handeye, "register": _register,
            "simulate": _simulate}[args.calib_cmd](args)


def _intrinsics(args: argparse.Namespace) -> int:
    from .boards import BoardDetector
    from .cellfile import camera_dict, merge_cell
    from .intrinsics import calibrate_intrinsics, detect_views, draw_coverage, load_images

    imgs = load_images(args.images)
    dets, missing = detect_views(imgs, BoardDetector(args.board), progress=True)
    for n in missing:
        print(f"board not found, skipped: {n}")
    H, W = imgs[0][1].shape[:2]
    res = calibrate_intrinsics(dets, (W, H), n_coeffs=args.model, not_found=missing)
    out = _report_dir(args)
    out.mkdir(parents=True, exist_ok=True)
    draw_coverage(dets, res, out / "coverage.png")
    (out / "intrinsics.json").write_text(json.dumps({**res.summary(), "recommendations": res.recommendations}, indent=1))
    K = res.intrinsics
    print(f"K: fx {K.fx:.3f} fy {K.fy:.3f} cx {K.cx:.3f} cy {K.cy:.3f} px; dist {np.round(K.dist or [], 6).tolist()}")
    print(f"RMS reprojection {res.rms_px:.3f} px over {len(res.views) - len(res.rejected)} views; "
          f"coverage {res.coverage:.0%}")
    for v in res.views:
        print(f"  {v.name:<24} {v.n_corners:4d} corners  {v.rms_px:.3f} px" + ("  REJECTED (outlier)" if v.rejected else ""))
    for r in res.recommendations:
        print(f"recommendation: {r}")
    merge_cell(args.cell, {"camera": camera_dict(K)}, "intrinsics", res.summary(), _command(args),
               rms_px=res.rms_px, force=args.force)
    print(f"wrote {args.cell} and {out / 'coverage.png'}")
    return 0


def _handeye(args: argparse.Namespace) -> int:
    from .boards import BoardDetector
    from .cellfile import camera_dict, merge_cell
    from .handeye import board_poses, solve_handeye
    from .intrinsics import detect_views, load_images
    from .robot_poses import load_robot_poses, match_poses

    src = args.intrinsics or args.cell
    if not Path(src).is_file():
        raise ConfigError(f"cell file {src} does not exist; run 'cellpose6d calibrate intrinsics' first "
                          "(or pass --intrinsics CELL.yaml)")
    K = _cell_camera(src)
    imgs = load_images(args.images)
    if imgs[0][1].shape[:2] != (K.height, K.width):
        raise InputError(f"images are {imgs[0][1].shape[1]}x{imgs[0][1].shape[0]} but the camera in {src} is "
                         f"{K.width}x{K.height}")
    poses = match_poses(load_robot_poses(args.robot_poses, args.units, args.rotation, args.angles),
                        [n for n, _ in imgs])
    dets, missing = detect_views(imgs, BoardDetector(args.board), progress=True)
    for n in missing:
        print(f"board not found, skipped (with its robot pose): {n}")
    res = solve_handeye(poses, board_poses(dets, K), dets, K, eye_in_hand=args.eye_in_hand,
                        robot_trans_sigma_m=args.robot_repeatability[0] / 1000.0,
                        robot_rot_sigma_deg=args.robot_repeatability[1], refine_intrinsics=args.refine_intrinsics)
    print(f"{'method':<18} {'rot deg':>9} {'trans mm':>9} {'reproj px':>10}")
    for c in sorted(res.candidates, key=lambda c: c.reproj_px):
        print(f"{c.method:<18} {c.rot_deg:9.4f} {c.trans_mm:9.3f} {c.reproj_px:10.4f}" + ("  <- chosen" if c.method == res.method else ""))
    for n in res.rejected:
        print(f"outlier view rejected: {n}")
    print(f"{res.key}:\n{np.array2string(res.T, precision=6, suppress_small=True)}")
    summary = {**res.summary(), "board_not_found": missing}
    out = _report_dir(args)
    out.mkdir(parents=True, exist_ok=True)
    (out / "handeye.json").write_text(json.dumps({**summary, res.key: res.T.tolist(),
                                                  "per_view": res.per_view}, indent=1))
    values = {res.key: res.T}
    if args.intrinsics:
        values["camera"] = camera_dict(K)
    if res.intrinsics is not None:
        Kr = res.intrinsics
        print(f"camera refined jointly: fx {Kr.fx:.3f} fy {Kr.fy:.3f} cx {Kr.cx:.3f} cy {Kr.cy:.3f} px")
        values["camera"] = camera_dict(Kr)
    merge_cell(args.cell, values, "handeye", summary, _command(args), force=args.force)
    print(f"wrote {args.cell}")
    return 0


def _load_depth_camera(path: str):
    from ..types import CameraIntrinsics, _as_pose

    p = Path(path)
    d = read_yaml_mapping(p, "depth camera file", missing=InputError)
    try:
        K = CameraIntrinsics.from_K(d["K"], int(d["width"]), int(d["height"]), d.get("dist"))
        T = _as_pose(d["T_color_depth"], f"{p}: T_color_depth")
    except (KeyError, TypeError) as e:
        raise InputError(f"{p}: expected {{K, width, height, dist (optional), T_color_depth}}: {e}") from e
    return K, T


def _register(args: argparse.Namespace) -> int:
    import cv2

    from .boards import BoardDetector
    from .cellfile import merge_cell
    from .registration import depth_scale_check, register_depth_to_color

    Kc = _cell_camera(args.cell)
    Kd, T_cd = _load_depth_camera(args.depth_camera)
    raw = cv2.imread(args.depth, cv2.IMREAD_UNCHANGED)
    color = cv2.imread(args.color, cv2.IMREAD_COLOR)
    if raw is None or raw.ndim != 2:
        raise InputError(f"could not read {args.depth} as a single-channel depth PNG")
    if color is None:
        raise InputError(f"could not read colour image {args.color}")
    depth = (raw.astype(np.float64) * args.depth_scale).astype(np.float32)
    reg = register_depth_to_color(depth, Kd, Kc, T_cd)
    rep = depth_scale_check(reg, color, Kc, BoardDetector(args.board), depth_scale_used=args.depth_scale)
    print(f"depth scale vs board plane: {rep.scale:.4f} (residual {rep.residual_mm:.2f} mm over {rep.n_pixels} px)"
          + ("" if rep.ok else f"; use --depth-scale {rep.suggested_depth_scale:.6g}"))
    if args.out:
        cv2.imwrite(args.out, np.clip(np.rint(reg / args.depth_scale), 0, 65535).astype(np.uint16))
        print(f"wrote {args.out}")
    if args.write_cell:
        from .cellfile import camera_dict

        dc = {**camera_dict(Kd), "T_color_depth": T_cd.tolist(), "depth_scale": args.depth_scale}
        merge_cell(args.cell, {"depth_camera": dc}, "register", rep.summary(), _command(args), force=args.force)
        print(f"wrote {args.cell}")
    return 0 if rep.ok else 1


def _simulate(args: argparse.Namespace) -> int:
    import cv2

    from .simulate import default_camera, simulate_calibration, simulate_rgbd

    try:
        W, H = (int(x) for x in args.size.lower().split("x"))
    except ValueError as e:
        raise InputError(f"--size must be WxH, e.g. 1280x960, got {args.size!r}") from e
    sim = simulate_calibration(args.board, default_camera(W, H), args.views, eye_in_hand=args.eye_in_hand,
                               seed=args.seed, blur_px=args.blur, noise=args.noise, supersample=args.supersample,
                               progress=True)
    out = sim.write(args.out)
    if args.rgbd:
        color, depth_mm, Kd, T_cd = simulate_rgbd(sim.spec, sim.K, seed=args.seed)
        cv2.imwrite(str(out / "color.png"), color)
        cv2.imwrite(str(out / "depth.png"), depth_mm)
        (out / "depth_camera.yaml").write_text(yaml.safe_dump(
            {"K": Kd.K.tolist(), "width": Kd.width, "height": Kd.height, "T_color_depth": T_cd.tolist()},
            default_flow_style=None))
    print(f"wrote {len(sim.images)} images, robot_poses.json/.csv and truth.json to {out}")
    return 0
