#!/usr/bin/env bash
# The commands behind the figures in docs/benchmarks.md (run from the repo root with the venv
# active). Each writes its report under out/; nothing here is needed by the tests. Steps that
# read ../shared/data need the shared dev data dir (real YCB-Video frames and meshes).
set -euo pipefail
# 1. Benchmark data: 120 generated bin frames, 3-8 parts, noise on, seed 9001 (never used in
#    development or training; training used seed 1000, development 0-7, 123, 321, 2024).
cellpose6d synth --objects builtin --frames 120 --seed 9001 --min-parts 3 --max-parts 8 --out out/bench_synth
# 2. Paired profile, GT masks, every metric (VSD on): classical + learned estimators, every
#    refiner, ICP from GT; its summary.json `overhead` is the synthetic profiler-overhead figure.
cellpose6d profile --dataset out/bench_synth --objects builtin --masks gt --max-frames 100 \
  --estimators fpfh,gt,pixelfusion-rgbd,pixelfusion-depth,cgaf-rgbd \
  --refiners none,icp-p2p,icp-p2l,icp-multiscale,kiss,learned,chain --out out/prof_synth
# 2c. Profiler overhead on 6 YCB-Video frames, metrics in-process vs in a worker process.
python benchmarks/profile_overhead.py --dataset ../shared/data/ycbv --max-frames 6 --repeats 3 --metric-workers 0,1
# 3. Same frames, classical segmenter (cell geometry from the frames' hand-eye pose).
cellpose6d profile --dataset out/bench_synth --objects builtin --masks auto --no-bop --max-frames 30 \
  --cell calibration/example_cell.yaml --estimators fpfh,pixelfusion-rgbd --refiners none,icp-p2l \
  --out out/prof_synth_auto
# 4. Real YCB-Video frames (GT masks, YCB meshes as the library); per-refiner CPU times and
#    per-object accuracy; legacy vs tensor Open3D ICP.
cellpose6d profile --dataset ../shared/data/ycbv --objects ../shared/data/ycbv/models --masks gt \
  --estimators fpfh,gt --refiners none,icp-p2p,icp-p2l,icp-multiscale,kiss --out out/prof_ycbv
python benchmarks/refiners_ycbv.py --per-object
python benchmarks/icp_api.py --runs 15
# 5. Learned estimators: initial / learned refiner M=1,2,4 / ICP, paired, vs FPFH (seed 777 frames).
python benchmarks/learned_accuracy.py --estimators pixelfusion-rgbd pixelfusion-depth --icp icp-multiscale \
  --frames 100 --seed 777 --fpfh --threads 1 --json out/learned_accuracy_pf.json
python benchmarks/learned_accuracy.py --estimators cgaf-rgbd cgaf-depth --icp icp-multiscale \
  --frames 100 --seed 777 --threads 1 --json out/learned_accuracy_cgaf.json
# 5a. Whole pipelines (GT masks): learned + ICP with and without the verification-gated FPFH fallback, vs FPFH + ICP.
python benchmarks/hybrid_accuracy.py --frames 100 --seed 777 --taus 0.1 0.2 0.3 0.5 --threads 1 --json out/hybrid.json
# 5c. Colour-edge verification: flips of the true pose, and the product default with / without the edge term.
python benchmarks/edge_verify.py --frames 40 --seed 4242 --pipeline-frames 20 --pipeline-seed 4343 \
  --weights 0.25 0.5 0.75 --margins 0.05 0.1 0.2 --weight 0.5 --margin 0.1 \
  --variants '[{"tau_px":4,"search_px":6},{"tau_px":4,"search_px":0,"blur_px":0},{"tau_px":4,"search_px":0},{"tau_px":6,"search_px":6}]' \
  --json out/edge_verify.json
# 5b. Latency of the networks and the learned refiner on the idle machine.
python benchmarks/learned_latency.py --threads 2 --repeats 20
python benchmarks/cgaf_latency.py --threads 2 --runs 30
# 6. Grasp-ready precision/recall against exact fcl queries on GT poses.
python benchmarks/grasp_filter.py --frames 100 --seed 7
# 6b. Synthetic data throughput.
python benchmarks/synth_throughput.py --frames 40 --runs 3
# 7. Real-sensor check of the learned depth-only network: trained on synthetic renders of the YCB-V meshes only.
cellpose6d train --estimator pixelfusion-depth --objects ../shared/data/ycbv/models --synth 400 --epochs 10 --no-refiner \
  --threads 2 --check-frames 0 --seed 0 --out out/train/ycbv-depth
printf 'ycbv-depth:\n  stage: pixelfusion-depth\n  params: {weights: out/train/ycbv-depth/pixelfusion-depth.pt}\n' \
  > out/ycbv_depth_params.yaml
cellpose6d profile --dataset ../shared/data/ycbv --objects ../shared/data/ycbv/models --masks gt --no-bop \
  --estimators ycbv-depth --params out/ycbv_depth_params.yaml --refiners none,icp-multiscale,icp-p2p --out out/prof_ycbv_depth
# 7b. The same network continued on 1200 new frames, profiled the same way.
cellpose6d train --estimator pixelfusion-depth --objects ../shared/data/ycbv/models --synth 1200 --synth-seed 1001 \
  --init out/train/ycbv-depth/pixelfusion-depth.pt --epochs 4 --no-refiner --threads 1 --check-frames 0 --seed 0 \
  --out out/train/ycbv-depth-2
printf 'ycbv-depth:\n  stage: pixelfusion-depth\n  params: {weights: out/train/ycbv-depth-2/pixelfusion-depth.pt}\n' \
  > out/ycbv_depth_2_params.yaml
cellpose6d profile --dataset ../shared/data/ycbv --objects ../shared/data/ycbv/models --masks gt --no-bop \
  --estimators ycbv-depth --params out/ycbv_depth_2_params.yaml --refiners none,icp-multiscale,icp-p2p --out out/prof_ycbv_depth_2
