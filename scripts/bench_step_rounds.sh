#!/usr/bin/env bash
# Interleaved rounds of `bench_step` binaries and PyTorch's same step (figures, not tests): for each
# round, each argument in turn (a binary, or `torch` for PyTorch 2.9 of .venv-ref), printing the
# median step (s), the whole run's user and system CPU, and the steal ticks during it. Machines
# drift; read each round as ratios.
#
#   ROUNDS=4 STEPS=6 SHAPE="lite 4 320 427" bash scripts/bench_step_rounds.sh BIN [BIN...] torch
#
# SHAPE is bench_step's preset, batch, height and width (default "lite 4 320 427"); every binary
# runs one replica on the default threads.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${ROUNDS:-2}
steps=${STEPS:-10}
read -r -a shape <<<"${SHAPE:-lite 4 320 427}"
[[ $# -gt 0 ]] || { echo "usage: bench_step_rounds.sh BIN [BIN...] (a BIN named torch: PyTorch)" >&2; exit 2; }
for r in $(seq 1 "$rounds"); do
  for b in "$@"; do
    steal0=$(awk '/^cpu /{print $9}' /proc/stat)
    if [[ $b == torch ]]; then
      out=$( { /usr/bin/time -f "user %U sys %S" .venv-ref/bin/python scripts/bench_train_step.py "${shape[@]}" "$steps"; } 2>&1)
    else
      out=$( { /usr/bin/time -f "user %U sys %S" "$b" "${shape[@]}" "$steps" 1; } 2>&1)
    fi
    steal1=$(awk '/^cpu /{print $9}' /proc/stat)
    echo "round $r $b $(echo "$out" | awk '/^RESULT/{print $7}') $(echo "$out" | grep '^user') steal $((steal1 - steal0))"
  done
done
