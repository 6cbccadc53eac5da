"""Compare refiners from Python: the paired profile and the refinement-basin study.

Same as the command line::

    cellpose6d profile --dataset DATA --objects LIB --estimators fpfh,gt \\
        --refiners none,icp-p2p,icp-p2l,kiss --out OUT/profile
    cellpose6d profile --study refine-basin --dataset DATA --objects LIB \\
        --refiners none,icp-p2p,icp-p2l,kiss --iterations 1,2,4,8,16,32 --out OUT/basin

Without ``--dataset`` a small synthetic bin-picking set of the built-in parts is generated
first (``cellpose6d synth``). Run: ``python examples/profile_refiners.py [--dataset DIR] [--out DIR]``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from cellpose6d.eval.profiling.run import run_profile
from cellpose6d.eval.profiling.spec import ProfileConfig, StageSpec
from cellpose6d.eval.report import key_table, markdown_table
from cellpose6d.eval.study import basin_table, run_basin_study


def synthetic_dataset(out: Path, frames: int = 8, seed: int = 1234) -> Path:
    """A few frames of the built-in parts in BOP format (noise on)."""
    from cellpose6d.cli import main as cli

    if cli(["synth", "--objects", "builtin", "--frames", str(frames), "--seed", str(seed), "--out", str(out),
            "--min-parts", "3", "--max-parts", "5", "--width", "320", "--height", "240", "--no-progress"]) != 0:
        raise SystemExit("could not generate the synthetic dataset")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default=None, help="BOP dataset (default: generate a synthetic one)")
    ap.add_argument("--objects", default=None, help="object library (default: builtin / DATASET/models)")
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    ap.add_argument("--max-frames", type=int, default=8)
    a = ap.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix="cellpose6d-profile-"))
    if a.dataset is None:
        dataset, objects = synthetic_dataset(out / "data"), a.objects or "builtin"
    else:
        dataset = Path(a.dataset)
        objects = a.objects or (str(dataset / "models") if (dataset / "models").is_dir() else "builtin")

    # 1. Paired profile: FPFH and ground-truth initial poses, each refined by every refiner.
    #    A labelled variant profiles one refiner with other parameters.
    refiners = [StageSpec("none"), StageSpec("icp-p2p"), StageSpec("icp-p2l"), StageSpec("kiss"),
                StageSpec("icp-p2l", {"max_corr_rel": 0.02}, label="icp-p2l-tight")]
    cfg = ProfileConfig(dataset=str(dataset), objects=objects, estimators=["fpfh", "gt"], refiners=refiners,
                        masks="gt", max_frames=a.max_frames, seed=0)
    run = run_profile(cfg, out / "profile")
    print(markdown_table(key_table(run.summary)))
    for s in run.summary["skipped"]:
        print(f"skipped {s['combination']}: {s['reason']}")
    print("Pareto front:", ", ".join(run.summary["pareto"]))

    # 2. Refinement basin: the same perturbed GT poses for every refiner x iteration budget.
    base = ProfileConfig(dataset=str(dataset), objects=objects, refiners=["none", "icp-p2p", "icp-p2l", "kiss"],
                         iterations=[1, 4, 16], max_frames=min(a.max_frames, 4))
    basin = run_basin_study(base, out / "basin", rot_deg=[0, 10, 20, 40], trans_m=[0.01, 0.03], samples=2)
    print(markdown_table(basin_table(basin.summary["study"])))
    print(f"reports: {out / 'profile' / 'report.html'}  {out / 'basin' / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
