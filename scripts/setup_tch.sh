#!/usr/bin/env bash
# Builds detr-pose with the LibTorch backend (`--features tch`: fast CPU, and CUDA through `tch-cuda`).
#
# burn 0.22.1 -> burn-tch -> tch 0.22 / torch-sys 0.22, which demands PyTorch exactly 2.9.0. The registry's
# torch 2.9.0 wheel (the CUDA 12.8 build, ~6.8 GB with its nvidia-* wheels) is the libtorch we link: torch-sys
# finds it through the venv's python (LIBTORCH_USE_PYTORCH=1), so nothing is downloaded at build time.
# The binary needs libtorch's shared libraries at run time: this script bakes their folder in as an rpath,
# and prints the LD_LIBRARY_PATH to use if you build another way.
#
#   bash scripts/setup_tch.sh            # venv (.venv-ref, shared with the reference scripts) + release build
#   target-tch/release/detr-pose forward --device tch ...
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv-ref/bin/python ]; then
  python3 -m venv .venv-ref
fi
.venv-ref/bin/python -m pip install --quiet --disable-pip-version-check -r scripts/requirements-ref.txt
torch_dir=$(.venv-ref/bin/python -c "import os, torch; print(os.path.dirname(torch.__file__))")
version=$(.venv-ref/bin/python -c "import torch; print(torch.__version__.split('+')[0])")
if [ "$version" != "2.9.0" ]; then
  echo "error: .venv-ref has torch $version; burn-tch 0.22.1 needs exactly 2.9.0" >&2
  exit 1
fi
export LIBTORCH_USE_PYTORCH=1
export PATH="$PWD/.venv-ref/bin:$PATH"
export RUSTFLAGS="${RUSTFLAGS:-} -C link-arg=-Wl,-rpath,$torch_dir/lib"
cargo build --release -p detr-pose --features tch --target-dir target-tch
cat <<EON
built target-tch/release/detr-pose with the tch backend (rpath: $torch_dir/lib)
to build or run by hand:
  export LIBTORCH_USE_PYTORCH=1 PATH="$PWD/.venv-ref/bin:\$PATH"
  export LD_LIBRARY_PATH="$torch_dir/lib"     # only if the binary has no rpath
EON
