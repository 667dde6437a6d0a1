#!/usr/bin/env bash
# A class-head phase on a trained `lite` checkpoint (issue 18: the class decision that costs 8-9
# points of recall, docs/training.md "Where the objects are lost"). Everything but the class heads
# is frozen (`--train-only class`), so whatever the phase changes in recall comes from the class
# decision alone: one epoch on the 4000 training images (seed 1) at short side 320, lr 2e-4,
# IoU-aware targets, matcher s1, batch 4 on two replicas, seed 53; then the score threshold chosen on
# the 200 validation images (seed 2), the test split (seed 3) and off-mix bins (seed 4) scored, and
# the proposal-recall table on the test split.
#
#   bash scripts/class_phase.sh ARM BASE [TRAIN FLAGS...]
#   bash scripts/class_phase.sh pixels runs/long/q128-iou-4k-2ep/last.safetensors --class-on-pixels
#   bash scripts/class_phase.sh control runs/long/q128-iou-4k-2ep/last.safetensors
#
# The control arm trains the plain class head alone for the same steps, so an arm's gain over it is
# the pixels' and not one more epoch of the class head. Rerun the same command to resume a stopped
# arm with its flags (the model's shape then comes from the run, not from BASE). Runs in
# runs/class-phase/ARM.
set -euo pipefail
cd "$(dirname "$0")/.."
arm="${1:?usage: class_phase.sh ARM BASE [TRAIN FLAGS...]}"
base="${2:?usage: class_phase.sh ARM BASE [TRAIN FLAGS...]}"
shift 2
threads="${THREADS:-2}"
cargo build --release --locked -p detr-pose
cargo build --release --locked -p detr-pose-app --example proposal_recall
bin=target/release/detr-pose
data=runs/long
sets=runs/eval-sets
"$bin" generate --out "$data/train4k" --images 4000 --seed 1 --threads "$threads"
"$bin" generate --out "$data/val200" --images 200 --seed 2 --threads "$threads"
"$bin" generate --out "$sets/test" --images 200 --seed 3 --threads "$threads"
"$bin" generate --out "$sets/offmix" --images 42 --objects 8,25,40 --seed 4 --threads "$threads"

out="runs/class-phase/$arm"
start=(--init "$base")
[[ -f "$out/state.json" ]] && start=(--resume)
started=$(date +%s)
"$bin" train --model lite --train "$data/train4k" --val "$data/val200" --out "$out" "${start[@]}" \
    --train-only class --epochs 1 --lr 2e-4 --lr-backbone 2e-5 --iou-aware --matcher s1 --seed 53 \
    --short-side 320 --batch-size 4 --replicas 2 --workers 2 "$@"
echo "[$(( $(date +%s) - started )) s] trained $arm"
"$bin" calibrate --weights "$out/last.safetensors" --data "$data/val200" --out "$out/calibrated.safetensors"
for set in test offmix; do
    "$bin" eval --weights "$out/calibrated.safetensors" --data "$sets/$set" --out "$out/eval-$set" \
        --label "$arm" --matcher s5
done
target/release/examples/proposal_recall "$out/calibrated.safetensors" "$sets/test" \
    > "$out/proposal-recall-test.md"
echo "[$(( $(date +%s) - started )) s] done: $out/eval-{test,offmix}, $out/proposal-recall-test.md"
