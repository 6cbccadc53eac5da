"""Compare refiners from Python: ICP, KISS-ICP and the learned refiners (both heads) on the
same hypotheses, in the paired profile and in the refinement-basin study.

Same as the command line::

    cellpose6d profile --dataset DATA --objects LIB --estimators fpfh,gt \\
        --refiners none,icp-p2p,icp-p2l,kiss --out OUT/profile
    cellpose6d profile --dataset DATA --objects builtin --estimators pixelfusion-rgbd \\
        --refiners none,icp-p2p,icp-p2l,kiss,learned,learned-global --out OUT/profile-pixelfusion-rgbd
    cellpose6d profile --study refine-basin --dataset DATA --objects LIB \\
        --refiners none,icp-p2p,icp-p2l,kiss,learned,learned-global --iterations 1,4,16 --out OUT/basin

``learned`` is the dense head (per-point displacements + weighted Kabsch), ``learned-global``
the papers' head (one regressed residual pose); both default to the pixelfusion-rgbd
weights, ``--params`` sets another base estimator (``learned: {base: cgaf-depth}``). Each
learned estimator whose weights are shipped gets its own profile (its hypotheses, refined by
ICP, KISS and its own learned refiners); the basin study runs every learned refiner on the
same perturbed ground-truth poses as ICP and KISS.

Without ``--dataset`` a small synthetic bin-picking set of the built-in parts is generated
first (``cellpose6d synth``). Run: ``python examples/profile_refiners.py [--dataset DIR] [--out DIR]``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from cellpose6d import registry
from cellpose6d.estimate.crops import repo_weights_dir
from cellpose6d.eval.profiling.run import run_profile
from cellpose6d.eval.profiling.spec import ProfileConfig, StageSpec
from cellpose6d.eval.report import key_table, markdown_table
from cellpose6d.eval.study import basin_table, run_basin_study
from cellpose6d.refine.learned import HEAD_NAMES, HEAD_SUFFIX

CLASSICAL = ["none", "icp-p2p", "icp-p2l", "kiss"]


def synthetic_dataset(out: Path, frames: int = 8, seed: int = 1234) -> Path:
    """A few frames of the built-in parts in BOP format (noise on)."""
    from cellpose6d.cli import main as cli

    if cli(["synth", "--objects", "builtin", "--frames", str(frames), "--seed", str(seed), "--out", str(out),
            "--min-parts", "3", "--max-parts", "5", "--width", "320", "--height", "240", "--no-progress"]) != 0:
        raise SystemExit("could not generate the synthetic dataset")
    return out


def learned_refiners(weights_dir: Path) -> dict[str, list[StageSpec]]:
    """{learned estimator with shipped weights: its learned refiners, one StageSpec per head
    whose weights are shipped}, labelled ``learned-<estimator>`` / ``learned-global-<estimator>``."""
    out: dict[str, list[StageSpec]] = {}
    for est in registry.ESTIMATORS:
        if est == "fpfh" or not (weights_dir / f"{est}.pt").is_file():
            continue
        out[est] = [StageSpec(HEAD_NAMES[h], {"base": est}, label=f"{HEAD_NAMES[h]}-{est}")
                    for h in ("dense", "global") if (weights_dir / f"{est}-{HEAD_SUFFIX[h]}.pt").is_file()]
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
    # The shipped learned weights are for the built-in parts only.
    learned = learned_refiners(repo_weights_dir()) if objects == "builtin" else {}

    # 1. Paired profile: FPFH and ground-truth initial poses, each refined by every refiner.
    #    A labelled variant profiles one refiner with other parameters.
    refiners = [StageSpec(n) for n in CLASSICAL] + [StageSpec("icp-p2l", {"max_corr_rel": 0.02},
                                                              label="icp-p2l-tight")]
    cfg = ProfileConfig(dataset=str(dataset), objects=objects, estimators=["fpfh", "gt"], refiners=refiners,
                        masks="gt", max_frames=a.max_frames, seed=0)
    runs = {"profile": run_profile(cfg, out / "profile")}
    # 2. Each learned estimator's hypotheses, refined by ICP, KISS and its own learned refiners.
    for est, specs in learned.items():
        cfg = ProfileConfig(dataset=str(dataset), objects=objects, estimators=[est],
                            refiners=[StageSpec(n) for n in CLASSICAL] + specs, masks="gt",
                            max_frames=a.max_frames, seed=0)
        runs[f"profile-{est}"] = run_profile(cfg, out / f"profile-{est}")
    for name, run in runs.items():
        print(f"\n## {name}\n\n" + markdown_table(key_table(run.summary)))
        for s in run.summary["skipped"]:
            print(f"skipped {s['combination']}: {s['reason']}")
        print("Pareto front:", ", ".join(run.summary["pareto"]))

    # 3. Refinement basin: the same perturbed GT poses for every refiner x iteration budget,
    #    the learned refiners of every learned estimator included.
    base = ProfileConfig(dataset=str(dataset), objects=objects,
                         refiners=[StageSpec(n) for n in CLASSICAL] + [s for v in learned.values() for s in v],
                         iterations=[1, 4, 16], max_frames=min(a.max_frames, 4))
    basin = run_basin_study(base, out / "basin", rot_deg=[0, 10, 20, 40], trans_m=[0.01, 0.03], samples=2)
    print("\n## refinement basin\n\n" + markdown_table(basin_table(basin.summary["study"])))
    print("reports: " + "  ".join(str(out / n / "report.html") for n in [*runs, "basin"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
