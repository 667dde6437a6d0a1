#!/usr/bin/env bash
# One arm of the lite model's lever ablation (issue 18) at a fixed budget: fine-tune the shipped
# checkpoint for two epochs on 1000 training images (lr 2e-4, backbone 2e-5, 10x lower in the
# second; matcher s1; batch 4 on two replicas), then score its last checkpoint on the test split
# and on bins with object counts outside the training mix. Every arm gets the same data, seed and
# schedule; only ARGS differ.
#
#   bash scripts/ablate_lite.sh ARM [TRAIN FLAGS...]
#   bash scripts/ablate_lite.sh baseline
#   bash scripts/ablate_lite.sh denoising --denoising 100
#
# Data (made once, under runs/, each set resumes): train 1000 images seed 1 (the first half of the
# recipe's training set), validation 100 images seed 2 (the trainer's per-epoch check only),
# test 200 images seed 3 (the paper's 5/10/20/30/50 mix; reported), off-mix 42 images seed 4 with
# 8/25/40 objects (reported beside it). Seeds 3 and 4 are never used for training or for choosing a
# checkpoint. Rerun the same command to resume a stopped arm. BIN=PATH runs that detr-pose binary
# instead of building target/release/detr-pose (arms that must not pick up later source changes).
# BBOX=modal makes and uses the same sets with modal boxes (`generate --bbox modal`, folders suffixed
# -modal): the arm trains and is scored on the visible pixels' boxes.
set -euo pipefail
cd "$(dirname "$0")/.."
arm="${1:?usage: ablate_lite.sh ARM [TRAIN FLAGS...]}"
shift
threads="${THREADS:-2}"
bin="${BIN:-}"
if [[ -z "$bin" ]]; then
    cargo build --release -p detr-pose
    bin=target/release/detr-pose
fi
data=runs/dn-ablation
sets=runs/eval-sets
bbox="${BBOX:-amodal}"
suffix=""
[[ "$bbox" == amodal ]] || suffix="-$bbox"
gen=(--threads "$threads" --bbox "$bbox")
"$bin" generate --out "$data/train1k$suffix" --images 1000 --seed 1 "${gen[@]}"
"$bin" generate --out "$data/val100$suffix" --images 100 --seed 2 "${gen[@]}"
"$bin" generate --out "$sets/test$suffix" --images 200 --seed 3 "${gen[@]}"
"$bin" generate --out "$sets/offmix$suffix" --images 42 --objects 8,25,40 --seed 4 "${gen[@]}"

out="$data/$arm"
start=(--init models/lite/detr-pose-lite.safetensors)
[[ -f "$out/state.json" ]] && start=(--resume)
started=$(date +%s)
"$bin" train --model lite --train "$data/train1k$suffix" --val "$data/val100$suffix" --out "$out" "${start[@]}" \
    --epochs 2 --lr-drop 1 --lr 2e-4 --lr-backbone 2e-5 --matcher s1 --seed 50 \
    --batch-size 4 --replicas 2 --workers 2 "$@"
echo "[$(( $(date +%s) - started )) s] trained $arm"
for set in test offmix; do
    "$bin" eval --weights "$out/last.safetensors" --data "$sets/$set$suffix" --out "$out/eval-$set" \
        --label "$arm" --matcher s5
done
