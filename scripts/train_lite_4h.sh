#!/usr/bin/env bash
# Issue 18's candidate recipe for the `lite` model: one schedule from the ImageNet backbone, sized for
# the issue's budget of 4 hours on 2 cores, with the layout the lever ablation kept (docs/training.md,
# "Lever ablation"): 128 queries, IoU-aware classification, the rotation head on pixels, and the larger
# input (384x512) that found more of the visible objects.
#
#   bash scripts/train_lite_4h.sh [RUN_DIR]        # default runs/lite-4h; rerun to resume any stage
#
# Stages (each resumes where it stopped; a stopped training resumes bit for bit):
#   1. generate TRAIN_IMAGES (4000) training and VAL_IMAGES (200) validation images, 640x480, the
#      paper's mix of 5/10/20/30/50 bottles and cans, seeds 1 and 2 (the first 2000 training images
#      are scripts/train_lite_cpu.sh's training set);
#   2. fetch the ImageNet EfficientNet-Lite0 weights (scripts/get_efficientnet_lite0.sh);
#   3. train `--model lite` from them in one run: EPOCHS (5) epochs, batch 4 on 2 replicas, lr 2e-4
#      (backbone 2e-5), 10x lower after LR_DROP (4) epochs, matcher s1 (DETR's class and box costs;
#      a rotation cost lets each object pick the query that already points its way, so the rotation
#      head would not learn to read the image: docs/training.md, "The lite model"), seed 42, short
#      side SHORT_SIDE (384), QUERIES (128) queries, `--iou-aware`;
#   4. choose the pick list's score threshold of its last checkpoint (after the lr drop) on the
#      validation split (`detr-pose calibrate`: the F1-maximising one; IoU-aware scores sit on an
#      IoU scale, where predict's 0.7 keeps a fraction of the objects) into RUN/lite-4h.safetensors;
#   5. score that on the test split (200 images, seed 3) and the off-mix bins (42 images of 8/25/40
#      objects, seed 4), sets never used for training or for choosing a checkpoint or threshold,
#      beside the shipped model on the same images (`--compare`).
# Every stage prints the seconds since the script started, so the log is the recipe's wall time.
set -euo pipefail
cd "$(dirname "$0")/.."
run="${1:-runs/lite-4h}"
train_images="${TRAIN_IMAGES:-4000}"
val_images="${VAL_IMAGES:-200}"
epochs="${EPOCHS:-5}"
lr_drop="${LR_DROP:-4}"
short_side="${SHORT_SIDE:-384}"
queries="${QUERIES:-128}"
batch="${BATCH:-4}"
replicas="${REPLICAS:-2}"
threads="${THREADS:-2}"

cargo build --release --locked -p detr-pose
bin=target/release/detr-pose
mkdir -p "$run"
started=$(date +%s)
stamp() { echo "[$(( $(date +%s) - started )) s] $*"; }

stamp "generating $train_images training and $val_images validation images"
"$bin" generate --out "$run/train" --images "$train_images" --seed 1 --threads "$threads"
"$bin" generate --out "$run/val" --images "$val_images" --seed 2 --threads "$threads"

weights="$(bash scripts/get_efficientnet_lite0.sh | tail -n 1)"

out="$run/model"
# A fresh run names the query count; a resumed one takes it (and every other shape) from state.json.
start=(--backbone-weights "$weights" --queries "$queries")
[[ -f "$out/state.json" ]] && start=(--resume)
stamp "training lite from the ImageNet backbone: $epochs epochs at short side $short_side, $queries queries"
"$bin" train --model lite --train "$run/train" --val "$run/val" --out "$out" "${start[@]}" \
    --epochs "$epochs" --lr-drop "$lr_drop" --lr 2e-4 --lr-backbone 2e-5 --matcher s1 --seed 42 \
    --short-side "$short_side" --iou-aware \
    --batch-size "$batch" --replicas "$replicas" --workers 2

stamp "choosing the score threshold on the validation split"
"$bin" calibrate --weights "$out/last.safetensors" --data "$run/val" --out "$run/lite-4h.safetensors"

"$bin" generate --out "$run/test" --images 200 --seed 3 --threads "$threads"
"$bin" generate --out "$run/offmix" --images 42 --objects 8,25,40 --seed 4 --threads "$threads"
stamp "evaluating on the test split and the off-mix bins, beside the shipped model"
for set in test offmix; do
    "$bin" eval --weights models/lite/detr-pose-lite.safetensors --data "$run/$set" --matcher s5 \
        --out "$run/report-shipped-$set" --label shipped
    "$bin" eval --weights "$run/lite-4h.safetensors" --data "$run/$set" --matcher s5 \
        --out "$run/report-$set" --label lite-4h --compare "$run/report-shipped-$set"
done
stamp "done: $run/report-{test,offmix} (Table 1, Fig. 5/6, COCO AP, recall, breakdown), $out/loss_curve.png"
