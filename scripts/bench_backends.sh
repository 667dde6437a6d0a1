#!/usr/bin/env bash
# Side-by-side CPU benchmark of every compiled backend against PyTorch, in one run (figures, not tests):
#   - DETR-R50 inference (random weights, batch norm folded) at 480x640: PyTorch, burn flex, burn tch;
#   - one training step (forward, Hungarian matching, full loss with auxiliary terms, backward,
#     clipping, AdamW) of the r50, lite-detr and tiny presets: PyTorch, burn flex, burn tch; and of
#     the project's own lite layout (stride-16 tokens, query selection, the rotation head on pixels),
#     which PyTorch's side has no model of: burn only.
# The tch column needs scripts/setup_tch.sh's .venv-ref (torch 2.9.0); without it only flex and PyTorch run.
#
#   bash scripts/bench_backends.sh [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
steps="${1:-4}"
cargo build --release -p detr-pose-model -p detr-pose-train --example bench_forward --example bench_step
backends=(flex)
if [[ -x .venv-ref/bin/python ]]; then
  torch_dir=$(.venv-ref/bin/python -c "import os, torch; print(os.path.dirname(torch.__file__))")
  LIBTORCH_USE_PYTORCH=1 PATH="$PWD/.venv-ref/bin:$PATH" \
    RUSTFLAGS="${RUSTFLAGS:-} -C link-arg=-Wl,-rpath,$torch_dir/lib" \
    cargo build --release --target-dir target-tch --features detr-pose-model/tch,detr-pose-train/tch \
      -p detr-pose-model -p detr-pose-train --example bench_forward --example bench_step
  backends+=(tch)
else
  echo "no .venv-ref: PyTorch and tch columns skipped (run scripts/setup_tch.sh)" >&2
fi
bin() { if [[ "$1" == flex ]]; then echo "target/release/examples/$2"; else echo "target-tch/release/examples/$2"; fi; }

echo "== DETR-R50 inference, 480x640, batch 1"
if [[ -x .venv-ref/bin/python ]]; then
  extra=()
  [[ " ${backends[*]} " == *" tch "* ]] && extra=(--backend "tch=$(bin tch bench_forward)")
  .venv-ref/bin/python scripts/bench_forward.py --sizes 480x640 --iters 3 --rounds 1 --threads 2 \
    --rust-bin "$(bin flex bench_forward)" "${extra[@]}"
else
  DETR_POSE_DEVICE=flex "$(bin flex bench_forward)" --sizes 480x640 --iters 3 | grep RESULT
fi

echo "== training step (seconds per step; batch, input)"
printf '%-9s %-16s %10s %10s %10s\n' preset input pytorch flex tch
for spec in "r50 1 480 640" "lite-detr 4 320 427" "lite 4 320 427" "tiny 2 160 213"; do
  read -r preset batch h w <<<"$spec"
  py=-
  if [[ -x .venv-ref/bin/python && $preset != lite ]]; then
    py=$(.venv-ref/bin/python scripts/bench_train_step.py "$preset" "$batch" "$h" "$w" "$steps" | awk '/^RESULT/{print $7}')
  fi
  cols=()
  for b in flex tch; do
    if [[ " ${backends[*]} " == *" $b "* ]]; then
      cols+=("$(DETR_POSE_DEVICE=$b "$(bin "$b" bench_step)" "$preset" "$batch" "$h" "$w" "$steps" | awk '/^RESULT/{print $7}')")
    else
      cols+=(-)
    fi
  done
  printf '%-9s %-16s %10s %10s %10s\n' "$preset" "${batch}x${h}x${w}" "$py" "${cols[0]}" "${cols[1]}"
done
