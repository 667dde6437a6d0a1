#!/usr/bin/env bash
# The LibTorch side of the test suite (not in .ci/run: building libtorch-linked tests from a cold cache
# does not fit its 30 minutes on 2 cores). Builds with `--features tch` against the pinned torch 2.9.0
# of .venv-ref (scripts/setup_tch.sh makes it) and runs, on the `tch` device:
#   - the reference-equality tests of the model (DETR kinds, EfficientNet-Lite0 against timm), 1e-4;
#   - the convolution's output and gradients against PyTorch (crates/model/tests/conv_grad.rs: the
#     vendored burn-tch's aten::convolution_backward), 14 cases;
#   - one tiny model's two training steps on flex and on tch: same losses within 1e-4.
#   - the fused AdamW on tch (vendor/burn-tch's at::_fused_adamw_) against burn's AdamW, four steps.
#
#   bash scripts/test_tch.sh
set -euo pipefail
cd "$(dirname "$0")/.."
[[ -x .venv-ref/bin/python ]] || { echo "error: no .venv-ref; run scripts/setup_tch.sh first" >&2; exit 1; }
torch_dir=$(.venv-ref/bin/python -c "import os, torch; print(os.path.dirname(torch.__file__))")
export LIBTORCH_USE_PYTORCH=1
export PATH="$PWD/.venv-ref/bin:$PATH"
export RUSTFLAGS="${RUSTFLAGS:-} -C link-arg=-Wl,-rpath,$torch_dir/lib"
export DETR_POSE_LITE0_WEIGHTS="${DETR_POSE_LITE0_WEIGHTS:-$(bash scripts/get_efficientnet_lite0.sh | tail -n 1)}"
args=(--release --target-dir target-tch --features tch)
DETR_POSE_TEST_DEVICE=tch cargo test "${args[@]}" -p detr-pose-model --test reference --test efficientnet -- --nocapture
DETR_POSE_TEST_DEVICE=tch cargo test "${args[@]}" -p detr-pose-model --test conv_grad -- --nocapture convolution_gradients_match_pytorch
cargo test "${args[@]}" -p detr-pose-train --test backends --test adamw -- --nocapture
