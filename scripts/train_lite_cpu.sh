#!/usr/bin/env bash
# The CPU recipe of the shipped `lite` model (models/lite/): generate, train on 2 cores, evaluate.
#
#   bash scripts/train_lite_cpu.sh [RUN_DIR]        # default runs/lite-cpu; rerun to resume any stage
#
# Stages (each resumes where it stopped):
#   1. generate 2000 training and 200 validation images, 640x480, the paper's mix of 5/10/20/30/50
#      bottles and cans, from two seeds;
#   2. fetch the ImageNet EfficientNet-Lite0 weights (scripts/get_efficientnet_lite0.sh);
#   3. train `--model lite` in ten parts, batch 4, lr 2e-4 (backbone 2e-5) but for (g):
#      a. 2 epochs from the ImageNet backbone with matcher s5 (the paper's best scenario), with the
#         paper's rotation MLP on the decoder output (`--rotation-roi-grid 0`);
#      b. 2 epochs from (a)'s last checkpoint with matcher s1 (DETR's box and class cost only), the
#         lr 10x lower in the second. Part (a) alone learns boxes but not directions: with a rotation
#         cost in the matcher, each object is paired with whichever query already points its way,
#         so the rotation head need not read the image (docs/training.md, "The lite model");
#      c. EPOCHS_ROI (4) epochs from (b)'s last checkpoint with matcher s1 and the rotation head on
#         the object's pixels (lite's default, 7x7 samples of the stride-8 map in each box; fresh
#         here, every other weight from (b)), the lr 10x lower in the last. (b)'s MLP head never
#         learnt directions (its loss stayed at the value of predicting none). The decoder's
#         cross-attention becomes deformable attention with DEFORMABLE_POINTS (4, the shipped
#         layout; 0 keeps DETR's attention, the model shipped before 2026-12-25) points per head and
#         map from here on (`--deformable-points`; grown from (b)'s attention; the later parts carry
#         it in their files);
#      d. EPOCHS_ROI2 (4) more epochs from (c)'s last checkpoint, the same schedule again (the lr back
#         up, 10x lower in the last; fresh optimizer state): (c)'s rotation loss was still falling;
#      e. EPOCHS_ROI3 (4) more epochs from (d)'s, the same schedule once more (seed 46);
#      f. EPOCHS_ROI4 (4) more epochs from (e)'s, the same schedule once more (seed 47);
#      g. EPOCHS_LOW (5) more epochs from (f)'s at (f)'s low rate, lr 2e-5 (backbone 2e-6), 10x lower
#         again in the last (seed 48): each part's one low-rate epoch gave most of its gain, and the
#         restarts at 2e-4 undid part of it;
#      h. 2 more epochs from (g)'s last checkpoint on 4000 training images (seed 1; their first 2000
#         are the set above), in the layout the lever ablation found best (docs/training.md): 192
#         queries, 64 of them proposals from the stride-8 map (`--fine-queries 64`), the class head
#         reading the object's pixels (`--class-on-pixels`), IoU-aware classification
#         (`--iou-aware`); lr 2e-4 then 2e-5, seed 52;
#      i. EPOCHS_NMS (2) more epochs from (h)'s last checkpoint on the same 4000 images and schedule,
#         with NMS on the proposals in query selection (`--token-nms-iou 0.6 --fine-nms-iou 0.7`,
#         chosen on the validation set: docs/training.md, "The tokens' NMS in query selection"),
#         seed 53;
#      j. EPOCHS_MORE (2) more epochs from (i)'s last checkpoint on 3000 fresh training images (seed
#         12) with 256 queries, 64 of them from the stride-8 map (`--queries 256`: the tokens' and the
#         cells' query content each grown by repeating its last row), the rest as (i) (its proposals'
#         NMS carried by the file), seed 54; then `detr-pose calibrate` writes the score threshold
#         with the best F1 on the validation set into the shipped checkpoint, with deformable
#         attention after setting the proposals' NMS to 0.5 for tokens and cells (chosen on the
#         validation set: docs/training.md, "The recipe with deformable attention from part (c)");
#      All parts run on the Flex backend: on these 2 cores it measured faster than LibTorch for this
#      network, whose depthwise convolutions LibTorch's CPU backward handles slowly. Each step runs on
#      REPLICAS (2) threads, half the batch each (`--replicas`): Flex alone keeps one core busy. The
#      shipped parts (a)-(d) were trained with one replica, (e)-(g) with two (REPLICAS=1 repeats
#      (a)-(d) bit for bit; two replicas draw other dropout masks, so their runs differ slightly);
#   4. score (j)'s calibrated checkpoint on a test split (200 images, seed 3) and on
#      off-mix bins (42 images of 8/25/40 objects, seed 4), sets never used for training or for
#      choosing a checkpoint (Table 1 s5, the angle of the objects found at IoU 0.5, Fig. 5/6, COCO
#      AP, orientation AP, the breakdown by visibility and object count) beside the PCA baseline on
#      the same images, then the test split again with `--tta flip4` (the image and its three
#      mirrors averaged, 4-5x the inference time).
# EARLY_LAYOUT=1 moves the layout of (h)-(j) to part (c): (c) grows (b)'s file to 256 queries, 64 of
# them from the stride-8 map, with the class head on pixels and the proposals' NMS of (i) (tokens
# 0.6, cells 0.7), and every part from (c) on trains IoU-aware; (h)-(j) keep their data, seeds and
# schedules and change no layout. Unset or 0, the shipped run's lines (the layout from (h) on).
# Measured end to end (sessions 33-34): the same recall and 2 points less COCO AP on the test split
# than the shipped run, so not the default (docs/training.md, "The layout of (h)-(j) from part (c)").
# Override the sizes with TRAIN_IMAGES, TRAIN_IMAGES_LAST, VAL_IMAGES, EPOCHS_S5, EPOCHS_S1, EPOCHS_ROI,
# EPOCHS_ROI2, EPOCHS_ROI3, EPOCHS_ROI4, EPOCHS_LOW, EPOCHS_LAST, EPOCHS_NMS, EPOCHS_MORE, BATCH,
# REPLICAS, DEFORMABLE_POINTS, ADAM_EPSILON (AdamW's epsilon in every part, `--adam-epsilon`; unset,
# train's default 1e-5, burn's, with which the shipped parts trained; DETR's PyTorch runs use 1e-8) (the figures in
# models/lite/README.md are for the defaults). BIN=PATH runs that detr-pose
# binary instead of building target/release/detr-pose (a run that spans sessions keeps one binary).
set -euo pipefail
cd "$(dirname "$0")/.."
run="${1:-runs/lite-cpu}"
train_images="${TRAIN_IMAGES:-2000}"
val_images="${VAL_IMAGES:-200}"
epochs_s5="${EPOCHS_S5:-2}"
epochs_s1="${EPOCHS_S1:-2}"
epochs_roi="${EPOCHS_ROI:-4}"
epochs_roi2="${EPOCHS_ROI2:-4}"
epochs_roi3="${EPOCHS_ROI3:-4}"
epochs_roi4="${EPOCHS_ROI4:-4}"
epochs_low="${EPOCHS_LOW:-5}"
epochs_last="${EPOCHS_LAST:-2}"
epochs_nms="${EPOCHS_NMS:-2}"
epochs_more="${EPOCHS_MORE:-2}"
train_images_last="${TRAIN_IMAGES_LAST:-4000}"
batch="${BATCH:-4}"
replicas="${REPLICAS:-2}"
threads="${THREADS:-2}"
deformable_points="${DEFORMABLE_POINTS:-4}"
deformable=()
(( deformable_points > 0 )) && deformable=(--deformable-points "$deformable_points")
adam=()
[[ -n "${ADAM_EPSILON:-}" ]] && adam=(--adam-epsilon "$ADAM_EPSILON")
# The layout of (h)-(j) from part (c) on (EARLY_LAYOUT=1), or from (h) on (the shipped run).
layout_c=() iou_aware=() queries_last=192
if [[ "${EARLY_LAYOUT:-0}" == 1 ]]; then
    layout_c=(--queries 256 --fine-queries 64 --class-on-pixels --token-nms-iou 0.6 --fine-nms-iou 0.7)
    iou_aware=(--iou-aware)
    queries_last=256
fi

bin="${BIN:-}"
if [[ -z "$bin" ]]; then
    cargo build --release -p detr-pose
    bin=target/release/detr-pose
fi
mkdir -p "$run"
started=$(date +%s)
stamp() { echo "[$(( $(date +%s) - started )) s] $*"; }

stamp "generating $train_images training and $val_images validation images"
"$bin" generate --out "$run/train" --images "$train_images" --seed 1 --threads "$threads"
"$bin" generate --out "$run/val" --images "$val_images" --seed 2 --threads "$threads"

weights="$(bash scripts/get_efficientnet_lite0.sh | tail -n 1)"

# train_part OUT START... -- ARGS...: one part of the recipe into $run/OUT, on $run/train (or on
# $part_data when the caller sets it). A fresh part starts with START (--backbone-weights PTH, or
# --init CKPT and the flags that change the file's layout); a part whose state.json exists resumes
# instead. ARGS carry the part's --lr and --lr-backbone.
train_part() {
    local out="$run/$1" start=()
    shift
    while [[ "$1" != "--" ]]; do start+=("$1"); shift; done
    shift
    [[ -f "$out/state.json" ]] && start=(--resume)
    "$bin" train --model lite --train "${part_data:-$run/train}" --val "$run/val" --out "$out" \
        "${start[@]}" --batch-size "$batch" --replicas "$replicas" --workers 2 "${adam[@]}" "$@"
}

stamp "training lite: $epochs_s5 epochs with matcher s5, batch $batch"
train_part model --backbone-weights "$weights" -- \
    --epochs "$epochs_s5" --lr-drop 100 --matcher s5 --seed 42 --lr 2e-4 --lr-backbone 2e-5 \
    --rotation-roi-grid 0

stamp "training lite: $epochs_s1 more epochs with matcher s1"
train_part model-s1 --init "$run/model/last.safetensors" -- \
    --epochs "$epochs_s1" --lr-drop 1 --matcher s1 --seed 43 --lr 2e-4 --lr-backbone 2e-5 \
    --rotation-roi-grid 0

# pixel_part OUT FROM EPOCHS SEED LR LR_BACKBONE [FLAGS...]: parts (c)-(g), matcher s1 with the
# rotation head on pixels, EPOCHS epochs from FROM's last checkpoint at LR (backbone LR_BACKBONE),
# 10x lower in the last epoch; FLAGS go to train as they are.
pixel_part() {
    local epochs="$3"
    train_part "$1" --init "$run/$2/last.safetensors" -- \
        --epochs "$epochs" --lr-drop $(( epochs > 1 ? epochs - 1 : 1 )) --matcher s1 --seed "$4" \
        --lr "$5" --lr-backbone "$6" "${@:7}"
}

# late_part OUT DATA FROM EPOCHS SEED [START...] [-- FLAGS...]: parts (h)-(j), IoU-aware with
# matcher s1 on $run/DATA, EPOCHS epochs from FROM's last checkpoint at 2e-4 (backbone 2e-5), 10x
# lower in the last epoch; START (the layout's changes) applies to a fresh start only, FLAGS always.
late_part() {
    local out="$1" data="$2" from="$3" epochs="$4" seed="$5" start=()
    shift 5
    while (( $# )) && [[ "$1" != "--" ]]; do start+=("$1"); shift; done
    (( $# )) && shift
    part_data="$run/$data" train_part "$out" --init "$run/$from/last.safetensors" "${start[@]}" -- \
        --epochs "$epochs" --lr-drop $(( epochs > 1 ? epochs - 1 : 1 )) --matcher s1 --seed "$seed" \
        --lr 2e-4 --lr-backbone 2e-5 --iou-aware "$@"
}

stamp "training lite: $epochs_roi more epochs with matcher s1 and the rotation head on pixels${deformable[*]:+ (${deformable[*]})}"
pixel_part model-roi model-s1 "$epochs_roi" 44 2e-4 2e-5 "${deformable[@]}" "${layout_c[@]}" \
    "${iou_aware[@]}"
stamp "training lite: $epochs_roi2 more epochs, the schedule of the last part again"
pixel_part model-roi2 model-roi "$epochs_roi2" 45 2e-4 2e-5 "${iou_aware[@]}"
stamp "training lite: $epochs_roi3 more epochs, the same schedule once more"
pixel_part model-roi3 model-roi2 "$epochs_roi3" 46 2e-4 2e-5 "${iou_aware[@]}"
stamp "training lite: $epochs_roi4 more epochs, the same schedule a fourth time"
pixel_part model-roi4 model-roi3 "$epochs_roi4" 47 2e-4 2e-5 "${iou_aware[@]}"
stamp "training lite: $epochs_low more epochs at the low rate"
pixel_part model-low model-roi4 "$epochs_low" 48 2e-5 2e-6 "${iou_aware[@]}"

stage_last() {
    stamp "training lite: $epochs_last more epochs on $train_images_last images, $queries_last queries (64 from the stride-8 map), class on pixels, IoU-aware"
    "$bin" generate --out "$run/train-last" --images "$train_images_last" --seed 1 --threads "$threads"
    late_part model-last train-last model-low "$epochs_last" 52 --queries "$queries_last" -- \
        --fine-queries 64 --class-on-pixels
}
stage_last

stage_nms() {
    stamp "training lite: $epochs_nms more epochs with NMS on the proposals in query selection"
    late_part model-nms train-last model-last "$epochs_nms" 53 --token-nms-iou 0.6 --fine-nms-iou 0.7
}
stage_nms

stage_more() {
    stamp "training lite: $epochs_more more epochs on 3000 fresh images with 256 queries"
    "$bin" generate --out "$run/train-more" --images 3000 --seed 12 --threads "$threads"
    late_part model-more train-more model-nms "$epochs_more" 54 --queries 256
    stamp "choosing the score threshold on the validation set"
    local nms=()
    (( deformable_points > 0 )) && nms=(--token-nms-iou 0.5 --fine-nms-iou 0.5)
    "$bin" calibrate --weights "$run/model-more/last.safetensors" --data "$run/val" "${nms[@]}" \
        --out "$run/detr-pose-lite.safetensors"
}
stage_more
shipped="$run/detr-pose-lite.safetensors"

# Reported figures come from sets never used for training or for choosing a checkpoint: the test
# split (seed 3, the training mix) and off-mix bins (seed 4, 8/25/40 objects). The validation set
# (seed 2) only watches the training.
"$bin" generate --out "$run/test" --images "$val_images" --seed 3 --threads "$threads"
"$bin" generate --out "$run/offmix" --images 42 --objects 8,25,40 --seed 4 --threads "$threads"
stamp "evaluating on the test split and the off-mix bins"
for set in test offmix; do
    "$bin" baseline pca --data "$run/$set" --out "$run/pca-$set.json"
    "$bin" eval --predictions "$run/pca-$set.json" --data "$run/$set" --out "$run/report-pca-$set" \
        --label pca
    "$bin" eval --weights "$shipped" --data "$run/$set" --matcher s5 \
        --out "$run/report-lite-$set" --label lite --compare "$run/report-pca-$set"
done
"$bin" eval --weights "$shipped" --tta flip4 --data "$run/test" --matcher s5 \
    --out "$run/report-lite-flip4-test" --label "lite, flip4" \
    --compare "$run/report-lite-test" "$run/report-pca-test"
stamp "done: $run/report-lite-{test,offmix} and $run/report-lite-flip4-test (Table 1, Fig. 5/6, COCO AP, \
breakdown), $run/model*/loss_curve.png"
