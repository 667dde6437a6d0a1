#!/usr/bin/env bash
# A real `lite` training run timed, binaries side by side (figures, not tests): for each of ROUNDS
# rounds and each `detr-pose` binary given, one epoch fine-tuning the shipped checkpoint with the
# recipe's flags of its last part (256 queries as shipped, IoU-aware, matcher s1, batch 4 on 2
# replicas) on TRAIN, validated on VAL; prints the epoch line (training images/s, loader waits) and
# the wall time with the validation.
#
#   TRAIN=DIR VAL=DIR ROUNDS=2 bash scripts/bench_train_run.sh BIN [BIN...]
set -euo pipefail
cd "$(dirname "$0")/.."
: "${TRAIN:?TRAIN=a generated dataset to train on}" "${VAL:?VAL=a generated dataset to validate on}"
[[ $# -gt 0 ]] || { echo "usage: TRAIN=DIR VAL=DIR bench_train_run.sh BIN [BIN...]" >&2; exit 2; }
for round in $(seq 1 "${ROUNDS:-2}"); do
  for bin in "$@"; do
    out=$(mktemp -d)
    t0=$(date +%s.%N)
    "$bin" train --model lite --train "$TRAIN" --val "$VAL" --out "$out/run" \
      --init models/lite/detr-pose-lite.safetensors --epochs 1 --matcher s1 --seed 55 \
      --lr 2e-4 --lr-backbone 2e-5 --iou-aware --batch-size 4 --replicas 2 --workers 2 \
      2>&1 | grep -E "^epoch" | tail -1
    t1=$(date +%s.%N)
    echo "round $round $bin wall $(echo "$t1 - $t0" | bc) s"
    rm -rf "$out"
  done
done
