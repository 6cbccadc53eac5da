"""Camera, distance and depth-noise statistics of real frames beside the generator's renders of
the same meshes, one row per depth-sensor model (docs/sensors.md).

Per frame set: intrinsics; depth of the object pixels (median, 5-95 % range) and of all valid
pixels; the fraction of missing depth over the image, on the object pixels, on their 2-px rim
(``edge_in``), in their interior (3 px and more inside) and on the 1-4 px ring outside them
(``ring_out``, where a projector's shadow falls); the residual of the measured depth against
the depth rendered at the ground-truth poses on object pixels (median, robust sigma = 1.4826
MAD, p99 of |r|, fraction beyond 1 cm and 3 cm; on real frames the GT poses' own error is part
of it); the depth quantisation step (per frame the most frequent spacing of the distinct depth
values of the object pixels within 2.5 cm of 0.6 / 0.8 / 1.0 / 1.2 / 1.5 m, median over the frames
with at least 20 such values, shown from 3 frames). Object pixels: the GT visible masks.

The renders use ``SynthConfig.randomised()`` with the model's ``sensor``; ``--like-real`` takes the
real frames' median focal length and image size for the renders (so pixel-sized effects compare
like for like) and their object distances for the camera range.

    python benchmarks/sensor_stats.py [--data DATASET_DIR] [--synth 40] [--seed 4242]
        [--sensors basic,kinect,stereo,tof,mixed] [--like-real] [--override JSON] [--json OUT.json] [--png OUT.png]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from cellpose6d.data.bop import BopDataset
from cellpose6d.data.synth.config import CameraConfig, SynthConfig
from cellpose6d.data.synth.generator import iter_synth_frames
from cellpose6d.objects.library import load_library
from cellpose6d.render.raycast import Renderer

from _data import YCBV as DEFAULT_DATA  # noqa: E402
Q_BANDS = (0.6, 0.8, 1.0, 1.2, 1.5)
EDGE_BINS = 10


def quant_step(z: np.ndarray) -> float | None:
    """Depth step (m) of a narrow depth band: the most frequent spacing (to 0.01 mm) between
    its distinct values; where the band is sparsely sampled, gaps are multiples of the step and
    the single step is still the most frequent. None for fewer than 20 distinct values."""
    v = np.unique(np.round(z.astype(np.float64), 5))
    if v.size < 20:
        return None
    g = np.round(np.diff(v), 5)
    vals, counts = np.unique(g[g <= 0.02], return_counts=True)
    return float(vals[np.argmax(counts)])


class Acc:
    """Pooled per-pixel samples of one frame set."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.K: list[tuple[float, float, float, float, int, int]] = []
        self.z_obj: list[np.ndarray] = []
        self.z_all: list[np.ndarray] = []
        self.res: list[np.ndarray] = []
        self.res_z: list[np.ndarray] = []
        self.n = {k: 0 for k in ("img", "img_miss", "obj", "obj_miss", "edge", "edge_miss", "inner", "inner_miss",
                                 "ring", "ring_miss")}
        self.by_dist = np.zeros((2, EDGE_BINS))  # [pixels, missing] per distance to the mask border (px, inside)
        self.steps: dict[float, list[float]] = {z0: [] for z0 in Q_BANDS}
        self.frames = 0

    def add(self, depth: np.ndarray, K, masks: list[np.ndarray], ref: np.ndarray) -> None:
        """depth: measured (H, W) m, 0 = missing; masks: GT visible masks; ref: depth rendered at
        the GT poses (H, W) m."""
        self.frames += 1
        self.K.append((K.fx, K.fy, K.cx, K.cy, K.width, K.height))
        miss = depth <= 0
        self.n["img"] += miss.size
        self.n["img_miss"] += int(miss.sum())
        self.z_all.append(depth[~miss][::16])
        k5 = np.ones((5, 5), np.uint8)
        on_obj = np.zeros(depth.shape, bool)
        for m in masks:
            on_obj |= m
        zf = depth[on_obj & ~miss]
        for z0 in Q_BANDS:  # per frame: a randomised sensor may use another step in each view
            step = quant_step(zf[np.abs(zf - z0) < 0.025])
            if step is not None:
                self.steps[z0].append(step)
        for m in masks:
            if m.sum() < 50:
                continue
            m8 = m.astype(np.uint8)
            inner = cv2.erode(m8, k5, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
            edge = m & ~inner
            ring = (cv2.dilate(m8, np.ones((9, 9), np.uint8)) > 0) & ~m
            for key, sel in (("obj", m), ("edge", edge), ("inner", inner), ("ring", ring)):
                self.n[key] += int(sel.sum())
                self.n[key + "_miss"] += int((sel & miss).sum())
            dist = cv2.distanceTransform(np.pad(m8, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
            b = np.clip(np.ceil(dist[m]).astype(int) - 1, 0, EDGE_BINS - 1)
            np.add.at(self.by_dist[0], b, 1)
            np.add.at(self.by_dist[1], b, miss[m].astype(float))
            ok = m & ~miss & (ref > 0)
            self.z_obj.append(depth[m & ~miss])
            self.res.append((depth[ok] - ref[ok]).astype(np.float64))
            self.res_z.append(ref[ok])

    def summary(self) -> dict:
        Ks = np.asarray(self.K, float)
        z_obj, z_all = np.concatenate(self.z_obj), np.concatenate(self.z_all)
        r = np.concatenate(self.res)
        med = float(np.median(r))
        out = {"frames": self.frames,
               "fx_median": float(np.median(Ks[:, 0])), "fx_range": [float(Ks[:, 0].min()), float(Ks[:, 0].max())],
               "cx_cy_offset_px": float(np.median(np.hypot(Ks[:, 2] - (Ks[:, 4] - 1) / 2, Ks[:, 3] - (Ks[:, 5] - 1) / 2))),
               "size": [int(Ks[0, 4]), int(Ks[0, 5])],
               "z_obj_median_m": float(np.median(z_obj)), "z_obj_p5_m": float(np.percentile(z_obj, 5)),
               "z_obj_p95_m": float(np.percentile(z_obj, 95)), "z_all_median_m": float(np.median(z_all)),
               "missing_image": self.n["img_miss"] / max(self.n["img"], 1),
               "missing_obj": self.n["obj_miss"] / max(self.n["obj"], 1),
               "missing_edge_in": self.n["edge_miss"] / max(self.n["edge"], 1),
               "missing_interior": self.n["inner_miss"] / max(self.n["inner"], 1),
               "missing_ring_out": self.n["ring_miss"] / max(self.n["ring"], 1),
               "res_median_mm": 1e3 * med, "res_sigma_mm": 1e3 * 1.4826 * float(np.median(np.abs(r - med))),
               "res_p99_mm": 1e3 * float(np.percentile(np.abs(r), 99)),
               "res_gt_1cm": float(np.mean(np.abs(r) > 0.01)), "res_gt_3cm": float(np.mean(np.abs(r) > 0.03)),
               "missing_by_edge_distance": (self.by_dist[1] / np.maximum(self.by_dist[0], 1)).tolist(),
               "quant_step_mm": {}}
        for z0 in Q_BANDS:
            if len(self.steps[z0]) >= 3:
                out["quant_step_mm"][str(z0)] = 1e3 * float(np.median(self.steps[z0]))
        return out

    def hist_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self.z_obj), np.concatenate(self.res)


def real_stats(data: Path, lib, max_frames: int | None, progress: bool) -> Acc:
    ds = BopDataset(data, load_rgb=False)
    acc = Acc("real")
    renderers: dict[tuple[int, ...], Renderer] = {}
    n = len(ds) if max_frames is None else min(len(ds), max_frames)
    for i in tqdm(range(n), desc="real frames", unit="frame", disable=not progress):
        s = ds[i]
        gts = [g for g in s.gt if g.obj_id in lib and g.mask_visib is not None]
        key = tuple(g.obj_id for g in gts)
        if key not in renderers:
            renderers[key] = Renderer([lib[o].mesh for o in key], nthreads=0)
        ref = renderers[key].render([g.T_cam_obj for g in gts], s.frame.intrinsics)
        acc.add(s.frame.depth, s.frame.intrinsics, [g.mask_visib & (ref.ids == k) for k, g in enumerate(gts)],
                ref.depth)
    return acc


def synth_stats(lib, sensor: str, n: int, seed: int, camera: CameraConfig | None, progress: bool,
                override: dict | None = None) -> Acc:
    """Renders of ``SynthConfig.randomised()`` with ``sensor``; ``override``: SynthConfig fields
    on top of it, field by field (e.g. ``{"kinect": {"flying_p": 0.5}}``)."""
    base = dataclasses.replace(SynthConfig.randomised(), sensor=sensor, rgb_enabled=True).to_dict()
    for k, v in (override or {}).items():
        base[k] = {**base[k], **v} if isinstance(base.get(k), dict) and isinstance(v, dict) else v
    cfg = SynthConfig.from_dict(base)
    if camera is not None:
        cfg = dataclasses.replace(cfg, camera=camera)
    acc = Acc(f"render {sensor}")
    for s in tqdm(iter_synth_frames(lib, n, seed=seed, config=cfg.validate()), total=n, desc=f"render {sensor}",
                  unit="frame", disable=not progress):
        acc.add(s.frame.depth, s.frame.intrinsics, [g.mask_visib for g in s.gt], s.extras["depth_clean"])
    return acc


def like_real_camera(real: dict) -> CameraConfig:
    """The renders' camera at the real frames' focal length and size; camera-to-floor distances
    from the real object depths, farther by the parts' height above the floor (0.1-0.25 m)."""
    fx = real["fx_median"] * 640.0 / real["size"][0]
    w, h = real["size"]
    return dataclasses.replace(SynthConfig.randomised().camera, fx_range=(fx, fx), width=w, height=h,
                               distance_m=(max(0.3, real["z_obj_p5_m"] + 0.1), real["z_obj_p95_m"] + 0.25))


ROWS = [("fx (px), median [range]", lambda s: f"{s['fx_median']:.0f} [{s['fx_range'][0]:.0f}-{s['fx_range'][1]:.0f}]"),
        ("principal point off centre (px)", lambda s: f"{s['cx_cy_offset_px']:.1f}"),
        ("object depth median [5-95 %] (m)",
         lambda s: f"{s['z_obj_median_m']:.2f} [{s['z_obj_p5_m']:.2f}-{s['z_obj_p95_m']:.2f}]"),
        ("all valid depth, median (m)", lambda s: f"{s['z_all_median_m']:.2f}"),
        ("missing, whole image", lambda s: f"{100 * s['missing_image']:.1f} %"),
        ("missing, object pixels", lambda s: f"{100 * s['missing_obj']:.1f} %"),
        ("missing, object rim (2 px)", lambda s: f"{100 * s['missing_edge_in']:.1f} %"),
        ("missing, object interior", lambda s: f"{100 * s['missing_interior']:.1f} %"),
        ("missing, ring outside (1-4 px)", lambda s: f"{100 * s['missing_ring_out']:.1f} %"),
        ("residual vs GT render, median (mm)", lambda s: f"{s['res_median_mm']:+.1f}"),
        ("residual robust sigma (mm)", lambda s: f"{s['res_sigma_mm']:.1f}"),
        ("residual p99 of abs (mm)", lambda s: f"{s['res_p99_mm']:.0f}"),
        ("residual beyond 1 cm / 3 cm", lambda s: f"{100 * s['res_gt_1cm']:.1f} / {100 * s['res_gt_3cm']:.1f} %")]


def table(sums: dict[str, dict]) -> str:
    names = list(sums)
    lines = ["| statistic | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for label, f in ROWS:
        lines.append(f"| {label} | " + " | ".join(f(sums[n]) for n in names) + " |")
    for z0 in Q_BANDS:
        lines.append(f"| depth step at {z0} m (mm) | " + " | ".join(
            f"{sums[n]['quant_step_mm'][str(z0)]:.2f}" if str(z0) in sums[n]["quant_step_mm"] else "-" for n in names) + " |")
    return "\n".join(lines)


def write_png(accs: list[Acc], sums: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(17, 4))
    for a in accs:
        z, r = a.hist_arrays()
        style = dict(lw=2.2, color="k") if a.name == "real" else dict(lw=1.1)
        ax[0].hist(z, bins=np.linspace(0.3, 2.0, 69), density=True, histtype="step", label=a.name, **style)
        ax[1].hist(np.clip(1e3 * r, -60, 60), bins=np.linspace(-60, 60, 121), density=True, histtype="step",
                   label=a.name, **style)
        s = sums[a.name]
        ax[2].plot(np.arange(1, EDGE_BINS + 1), 100 * np.asarray(s["missing_by_edge_distance"]), marker="o", ms=3,
                   label=a.name, **style)
        q = s["quant_step_mm"]
        ax[3].plot([float(k) for k in q], list(q.values()), marker="o", label=a.name, **style)
    zz = np.linspace(0.5, 1.6, 50)
    ax[3].plot(zz, 1e3 * 0.0029 * zz ** 2, "k:", lw=0.8, label="Kinect 1/8 px: 2.9 mm z^2")
    ax[0].set(xlabel="object-pixel depth (m)", ylabel="density", title="distance")
    ax[1].set(xlabel="measured - GT render (mm), clipped to 60", yscale="log", title="residual on object pixels")
    ax[2].set(xlabel="distance inside the object mask (px)", ylabel="missing depth (%)", title="missing vs edge")
    ax[3].set(xlabel="depth (m)", ylabel="step between distinct depths (mm)", title="quantisation")
    for a_ in ax:
        a_.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="real BOP dataset (its models/ are the library)")
    ap.add_argument("--max-frames", type=int, default=None, help="real frames to use (default all)")
    ap.add_argument("--synth", type=int, default=40, help="rendered frames per sensor model")
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--sensors", default="basic,kinect,stereo,tof,mixed")
    ap.add_argument("--like-real", action="store_true", help="renders at the real focal length, size and distances")
    ap.add_argument("--override", default=None,
                    help='JSON of SynthConfig fields for the renders, e.g. \'{"kinect": {"flying_p": 0.5}}\'')
    ap.add_argument("--json", default=None)
    ap.add_argument("--png", default=None, help="histograms (default: next to --json, else none)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    data = Path(args.data)
    lib = load_library(str(data / "models"), with_grasps=False)
    prog = not args.no_progress
    accs = [real_stats(data, lib, args.max_frames, prog)]
    sums = {"real": accs[0].summary()}
    cam = like_real_camera(sums["real"]) if args.like_real else None
    for sensor in [s.strip() for s in args.sensors.split(",") if s.strip()]:
        a = synth_stats(lib, sensor, args.synth, args.seed, cam, prog, json.loads(args.override) if args.override else None)
        accs.append(a)
        sums[a.name] = a.summary()
    print(table(sums))
    png = args.png or (str(Path(args.json).with_suffix(".png")) if args.json else None)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"config": vars(args), "camera_like_real": dataclasses.asdict(cam)
                                               if cam else None, "stats": sums}, indent=2) + "\n")
    if png:
        write_png(accs, sums, Path(png))
        print(f"histograms: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
