#!/usr/bin/env bash
# The C allocator's settings side by side (issue 21; figures, not tests), in one run, rounds
# interleaved: one `lite` training step (batch 4, 320x427, 1 and 2 replicas) and the shipped model's
# inference at 320x427, and with R50=1 also the `r50` training step (batch 1, 480x640) and DETR-R50
# inference (random weights, 480x640), each
#   - with glibc's defaults (DETR_POSE_MALLOC=system),
#   - with the tuning every detr-pose binary applies at start (crates/model/src/allocator.rs),
#   - with that tuning and transparent huge pages for the heap (GLIBC_TUNABLES=glibc.malloc.hugetlb=1,
#     read at process start; measured, not set anywhere);
# with each run's minor page faults (GNU time), and PyTorch's steps (2 threads) as the anchor when
# scripts/setup_tch.sh's .venv-ref is there.
#
#   bash scripts/bench_allocator.sh [ROUNDS] [STEPS]
#   SETTINGS="system tuned" REPLICAS=1 INFER=0 bash scripts/bench_allocator.sh 5 5   # one row, closely
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-3}"
steps="${2:-5}"
cargo build --release --locked -p detr-pose-model -p detr-pose-train --example bench_forward --example bench_step
step=target/release/examples/bench_step
forward=target/release/examples/bench_forward
lite=models/lite/detr-pose-lite.safetensors
read -r -a settings <<<"${SETTINGS:-system tuned tuned+thp}"
read -r -a replica_counts <<<"${REPLICAS:-1 2}"
torch=0
[[ -x .venv-ref/bin/python ]] && torch=1

# The seconds of the last RESULT line on stdin: its median (a step's seconds, or an image's for
# inference).
result_seconds() {
  grep '^RESULT' | tail -n 1 | sed -E 's/.*(median |s_per_img=)([0-9.]+).*/\2/'
}

declare -A seconds faults
# Runs "$@" under allocator setting $2 and appends its seconds and GNU time's minor page faults to
# the row "$1 $2".
record() {
  local work="$1" setting="$2"
  shift 2
  local env=(env -u GLIBC_TUNABLES -u DETR_POSE_MALLOC)
  case "$setting" in
    system) env+=(DETR_POSE_MALLOC=system) ;;
    tuned+thp) env+=(GLIBC_TUNABLES=glibc.malloc.hugetlb=1) ;;
  esac
  local out
  out=$("${env[@]}" /usr/bin/time -f "FAULTS %R" "$@" 2>&1)
  seconds["$work $setting"]+="$(result_seconds <<<"$out") "
  faults["$work $setting"]+="$(grep '^FAULTS' <<<"$out" | awk '{print $2}') "
}

for round in $(seq 1 "$rounds"); do
  for setting in "${settings[@]}"; do
    for replicas in "${replica_counts[@]}"; do
      record "step$replicas" "$setting" "$step" lite 4 320 427 "$steps" "$replicas"
    done
    if [[ "${INFER:-1}" == 1 ]]; then
      record infer "$setting" "$forward" --weights "$lite" --sizes 320x427 --iters 40
    fi
    if [[ "${R50:-0}" == 1 ]]; then
      record r50step "$setting" "$step" r50 1 480 640 3 1
      record r50infer "$setting" "$forward" --sizes 480x640 --iters 3
    fi
  done
  # PyTorch in the same round (2 threads, its own allocator): the anchor.
  if [[ "$torch" == 1 ]]; then
    seconds["torchlite"]+="$(.venv-ref/bin/python scripts/bench_train_step.py lite 4 320 427 "$steps" |
      result_seconds) "
    if [[ "${R50:-0}" == 1 ]]; then
      seconds["torchr50"]+="$(.venv-ref/bin/python scripts/bench_train_step.py r50 1 480 640 3 |
        result_seconds) "
    fi
  fi
  echo "round $round of $rounds done" >&2
done

echo "| work | allocator | s (each round) | minor page faults per run (each round) |"
echo "|---|---|---|---|"
works=()
for replicas in "${replica_counts[@]}"; do works+=("step$replicas"); done
[[ "${INFER:-1}" == 1 ]] && works+=(infer)
[[ "${R50:-0}" == 1 ]] && works+=(r50step r50infer)
for work in "${works[@]}"; do
  for setting in "${settings[@]}"; do
    case "$work" in
      step1) label="lite step, 1 replica" ;;
      step*) label="lite step, ${work#step} replicas" ;;
      infer) label="lite inference (s / image)" ;;
      r50step) label="r50 step, batch 1, 480x640" ;;
      r50infer) label="DETR-R50 inference, 480x640 (s / image)" ;;
    esac
    echo "| $label | $setting | ${seconds["$work $setting"]% } | ${faults["$work $setting"]% } |"
  done
done
if [[ "$torch" == 1 ]]; then
  echo "| lite step | PyTorch 2 threads | ${seconds["torchlite"]% } | |"
  [[ "${R50:-0}" == 1 ]] && echo "| r50 step | PyTorch 2 threads | ${seconds["torchr50"]% } | |"
fi
lscpu | grep 'Model name' || true
