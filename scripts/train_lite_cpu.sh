#!/usr/bin/env bash
# The CPU recipe of the shipped `lite` model (models/lite/): generate, train on 2 cores, evaluate.
#
#   bash scripts/train_lite_cpu.sh [RUN_DIR]        # default runs/lite-cpu; rerun to resume any stage
#
# Stages (each resumes where it stopped):
#   1. generate 2000 training and 200 validation images, 640x480, the paper's mix of 5/10/20/30/50
#      bottles and cans, from two seeds;
#   2. fetch the ImageNet EfficientNet-Lite0 weights (scripts/get_efficientnet_lite0.sh);
#   3. train `--model lite` (Flex backend: on these 2 cores it measured faster than LibTorch for the
#      lite network, whose depthwise convolutions LibTorch's CPU backward handles slowly);
#   4. score best.safetensors on the validation set (Table 1 s5, Fig. 5/6, COCO AP, orientation AP)
#      beside the PCA baseline on the same images.
# Override the sizes with TRAIN_IMAGES, VAL_IMAGES, EPOCHS, BATCH (the figures in models/lite/README.md
# are for the defaults).
set -euo pipefail
cd "$(dirname "$0")/.."
run="${1:-runs/lite-cpu}"
train_images="${TRAIN_IMAGES:-2000}"
val_images="${VAL_IMAGES:-200}"
epochs="${EPOCHS:-5}"
batch="${BATCH:-4}"
threads="${THREADS:-2}"

cargo build --release -p detr-pose
bin=target/release/detr-pose
mkdir -p "$run"
started=$(date +%s)
stamp() { echo "[$(( $(date +%s) - started )) s] $*"; }

stamp "generating $train_images training and $val_images validation images"
"$bin" generate --out "$run/train" --images "$train_images" --seed 1 --threads "$threads"
"$bin" generate --out "$run/val" --images "$val_images" --seed 2 --threads "$threads"

weights="$(bash scripts/get_efficientnet_lite0.sh | tail -n 1)"

stamp "training lite for $epochs epochs, batch $batch"
resume=()
[[ -f "$run/model/state.json" ]] && resume=(--resume)
"$bin" train --model lite --train "$run/train" --val "$run/val" --out "$run/model" \
    "${resume[@]}" ${resume[@]+} $([[ ${#resume[@]} -eq 0 ]] && echo --backbone-weights "$weights") \
    --epochs "$epochs" --batch-size "$batch" --lr 2e-4 --lr-backbone 2e-5 --lr-drop 4 \
    --matcher s5 --seed 42 --workers 2

stamp "evaluating"
"$bin" baseline pca --data "$run/val" --out "$run/pca.json"
"$bin" eval --predictions "$run/pca.json" --data "$run/val" --out "$run/report-pca" --label pca
"$bin" eval --weights "$run/model/best.safetensors" --data "$run/val" --out "$run/report-lite" \
    --label lite --compare "$run/report-pca"
stamp "done: $run/report-lite (Table 1, Fig. 5/6, COCO AP), $run/model/loss_curve.png"
