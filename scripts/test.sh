#!/usr/bin/env bash
# The README's test command: sets up what the tests need on a fresh machine, then runs every test.
# - a Python venv (.venv) with pycocotools, used by the tests that compare against the reference tools;
# - the workspace tests (pure Rust, Flex backend).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_python.sh
export DETR_POSE_PYTHON="$PWD/.venv/bin/python"
cargo test --workspace --locked "$@"
