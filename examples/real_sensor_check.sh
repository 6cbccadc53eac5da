#!/usr/bin/env bash
# Real-sensor check in one command (docs/real_sensor.md, "One-command recipe").
#
#   examples/real_sensor_check.sh MODELS_DIR DATASET_DIR OUT_DIR
#
# 1. renders FRAMES synthetic bin scenes of the meshes in MODELS_DIR (a BOP models folder) with
#    randomised looks and the mixed depth-sensor model (`cellpose6d synth --randomised`);
# 2. trains the depth-only pixel-wise fusion network on those renders only (never on DATASET_DIR);
# 3. predicts every frame of the BOP dataset DATASET_DIR with its ground-truth masks: the trained
#    network, coarse-to-fine ICP, FPFH + RANSAC as the verified second opinion;
# 4. scores the estimates against the dataset's ground truth.
#
# Writes OUT_DIR/results.csv (BOP results format), OUT_DIR/train/pixelfusion-depth.pt (the weights
# + manifest, log and loss curve), OUT_DIR/pipeline.yaml, OUT_DIR/scores.json; the renders stay in
# OUT_DIR/synth. A finished step is reused when the script runs again on the same OUT_DIR.
# Deterministic: the same arguments and settings give the same weights and results.
#
# Settings (environment; the defaults fit about 60 min on 2 CPU cores, docs/real_sensor.md):
#   FRAMES=600 EPOCHS=8 SEED=0 THREADS=2 MAX_FRAMES= (predict only the first N frames)
#   CELLPOSE6D=cellpose6d PYTHON=python (the commands to run)
set -euo pipefail

if [ "$#" -ne 3 ]; then
    echo "usage: $0 MODELS_DIR DATASET_DIR OUT_DIR" >&2
    exit 2
fi
MODELS_DIR=$1
DATASET_DIR=$2
OUT_DIR=$3
FRAMES=${FRAMES:-600}
EPOCHS=${EPOCHS:-8}
SEED=${SEED:-0}
THREADS=${THREADS:-2}
MAX_FRAMES=${MAX_FRAMES:-}
CELLPOSE6D=${CELLPOSE6D:-cellpose6d}
PYTHON=${PYTHON:-python}
HERE=$(cd "$(dirname "$0")" && pwd)

if [ ! -f "$MODELS_DIR/models_info.json" ]; then
    echo "error: $MODELS_DIR has no models_info.json; expected a BOP models folder" >&2
    exit 2
fi
if [ ! -d "$DATASET_DIR" ]; then
    echo "error: $DATASET_DIR is not a folder; expected a BOP dataset with ground truth" >&2
    exit 2
fi
mkdir -p "$OUT_DIR"
t0=$(date +%s)
step() { echo "[real_sensor_check $(( $(date +%s) - t0 )) s] $*"; }

# Training frames come from their own seed range (1000 + SEED), never from DATASET_DIR.
if [ ! -f "$OUT_DIR/synth/synth_config.json" ]; then
    step "rendering $FRAMES frames of $MODELS_DIR (randomised looks, mixed sensor)"
    rm -rf "$OUT_DIR/synth"
    "$CELLPOSE6D" synth --objects "$MODELS_DIR" --frames "$FRAMES" --seed $((1000 + SEED)) --randomised \
        --out "$OUT_DIR/synth"
fi

WEIGHTS="$OUT_DIR/train/pixelfusion-depth.pt"
if [ ! -f "$OUT_DIR/train/manifest.json" ]; then  # written when the training has finished
    step "training pixelfusion-depth, $EPOCHS epochs"
    rm -rf "$OUT_DIR/train"
    "$CELLPOSE6D" train --estimator pixelfusion-depth --objects "$MODELS_DIR" --data "$OUT_DIR/synth" \
        --epochs "$EPOCHS" --no-refiner --threads "$THREADS" --check-frames 0 --seed "$SEED" --out "$OUT_DIR/train"
fi

cat > "$OUT_DIR/pipeline.yaml" <<EOF
# written by examples/real_sensor_check.sh: the network trained on renders, coarse-to-fine ICP,
# the second opinion (flips, look-alike turns, mask variants, then FPFH + RANSAC) for parts whose
# refined pose the camera sees through (> 30 % of pixels) or that verify below 0.6
estimator: {name: pixelfusion-depth, params: {weights: $(cd "$(dirname "$WEIGHTS")" && pwd)/pixelfusion-depth.pt}}
refiner: icp-multiscale
fallback_estimator: fpfh
fallback_max_violation: 0.3
num_threads: $THREADS
EOF

step "predicting $DATASET_DIR with ground-truth masks"
"$CELLPOSE6D" predict --dataset "$DATASET_DIR" --objects "$MODELS_DIR" --masks gt --config "$OUT_DIR/pipeline.yaml" \
    --out "$OUT_DIR/results.csv" --overwrite ${MAX_FRAMES:+--max-frames "$MAX_FRAMES"}

step "scoring"
"$PYTHON" "$HERE/../benchmarks/score_results.py" "$OUT_DIR/results.csv" --dataset "$DATASET_DIR" \
    --objects "$MODELS_DIR" --json "$OUT_DIR/scores.json" ${MAX_FRAMES:+--max-frames "$MAX_FRAMES"}
step "done: $OUT_DIR/results.csv, $WEIGHTS, $OUT_DIR/scores.json"
