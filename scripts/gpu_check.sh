#!/usr/bin/env bash
# A self-contained check of detr-pose on one NVIDIA GPU, in under 8 minutes, printing one table:
#   1. the PyTorch reference equality (the Rust tests' 1e-4) on the CUDA device,
#   2. 50 timed `r50` training steps at batch 16 (640x480 bins generated on the spot),
#   3. inference of the shipped `lite` model timed at f32 and bf16,
#   4. the shipped `lite` model's validation eval (recall, COCO AP, Table 1) on the GPU.
#
# Made for a GPU machine with no Rust toolchain and no internet, where a few tens of MiB can be
# brought: build the bundle here, copy the folder there, run it there.
#
#   bash scripts/gpu_check.sh --bundle DIR        # here: DIR/detr-pose.xz (stripped, --features cuda,
#                                                 # CubeCL: NVRTC at run time; 43 MiB), DIR/lib/,
#                                                 # DIR/fixtures/, this script: about 48 MiB
#   bash DIR/gpu_check.sh [--device cuda|tch-cuda] [--bin PATH] [--out DIR]   # there
#
# burn-tch's libtorch pin (2.9.0) refuses a newer PyTorch (2.11, CUDA 13), so the route there is the
# CubeCL `cuda` device, which needs only the NVIDIA driver (libcuda) and NVRTC (a CUDA toolkit, or the
# nvidia-cuda-nvrtc wheel that PyTorch's CUDA builds install). Without a GPU the check says so and
# exits 3; with one but a missing library it names what is missing and exits 3; a check that runs and
# fails is marked FAIL in the table and the exit status is 1.
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
limit_mib=64

die() { echo "gpu_check: $*" >&2; exit 2; }

bundle=""
device=cuda
bin=""
out=""
while [[ $# -gt 0 ]]; do
    case "$1" in
        --bundle) bundle="${2:-}"; [[ -n "$bundle" ]] || die "--bundle needs a folder"; shift 2 ;;
        --device) device="${2:-}"; shift 2 ;;
        --bin) bin="${2:-}"; shift 2 ;;
        --out) out="${2:-}"; shift 2 ;;
        -h|--help) awk 'NR > 1 && /^#/ { print; next } NR > 1 { exit }' "$0"; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
done

# ---- Here: the bundle. ----
if [[ -n "$bundle" ]]; then
    root="$(cd "$here/.." && pwd)"
    [[ -f "$root/Cargo.toml" ]] || die "--bundle runs from the repository (scripts/gpu_check.sh)"
    bash "$root/scripts/setup_cuda.sh" || die "building the cuda binary failed (scripts/setup_cuda.sh)"
    mkdir -p "$bundle/fixtures"
    # Stripped it is about 150 MiB (LLVM, which cubecl-cuda links statically, and the embedded lite
    # model); xz brings it to about 43 MiB. The check unpacks it on the GPU machine (xz, or Python's
    # lzma where xz is missing).
    strip -o "$bundle/detr-pose" "$root/target-cuda/release/detr-pose"
    for f in notimm.pth input.png notimm-reference.safetensors; do
        cp "$root/crates/model/tests/fixtures/$f" "$bundle/fixtures/"
    done
    cp "$0" "$bundle/gpu_check.sh"
    # The shared libraries the binary links beyond glibc (LLVM's libz3, libzstd, libstdc++, ...),
    # which a bare GPU machine may lack; the check puts lib/ on the loader's path.
    mkdir -p "$bundle/lib"
    ldd "$bundle/detr-pose" | awk '/=> \// { print $3 }' | while read -r lib; do
        case "$(basename "$lib")" in
            libc.so*|libm.so*|libdl.so*|libpthread.so*|librt.so*|ld-linux*|libgcc_s.so*) ;;
            *) cp -L "$lib" "$bundle/lib/" ;;
        esac
    done
    rm -f "$bundle/detr-pose.xz"
    xz -9e -T0 "$bundle/detr-pose"
    size=$(du -sm "$bundle" | cut -f1)
    echo "gpu_check: bundle $bundle: ${size} MiB (limit ${limit_mib} MiB)"
    ls -l "$bundle" "$bundle/fixtures" "$bundle/lib"
    if (( size > limit_mib )); then
        echo "gpu_check: the bundle is over ${limit_mib} MiB" >&2
        exit 1
    fi
    exit 0
fi

# ---- There: the check. ----
out="${out:-${TMPDIR:-/tmp}/detr-pose-gpu-check}"
fixtures="$here/fixtures"
[[ -d "$fixtures" ]] || fixtures="$here/../crates/model/tests/fixtures"

if ! command -v nvidia-smi >/dev/null 2>&1; then
    echo "gpu_check: no NVIDIA GPU here (nvidia-smi not found): nothing to check" >&2
    exit 3
fi
gpu=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -1)
if [[ -z "$gpu" ]]; then
    echo "gpu_check: nvidia-smi lists no GPU: nothing to check" >&2
    exit 3
fi

if [[ -z "$bin" && ! -e "$here/detr-pose" && -f "$here/detr-pose.xz" ]]; then
    # The bundle's compressed binary, unpacked once next to the check's files.
    mkdir -p "$out/bin"
    bin="$out/bin/detr-pose"
    if [[ ! -x "$bin" ]]; then
        if command -v xz >/dev/null 2>&1; then
            xz -dc "$here/detr-pose.xz" >"$bin.tmp"
        else
            python3 -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' \
                "$here/detr-pose.xz" "$bin.tmp"
        fi && chmod +x "$bin.tmp" && mv "$bin.tmp" "$bin"
    fi
fi
bin="${bin:-$here/detr-pose}"

# The libraries the device opens at run time, looked for where the loader and PyTorch keep them.
missing=()
find_lib() {
    local name="$1"
    ldconfig -p 2>/dev/null | grep -q "$name" && return 0
    local dir
    for dir in ${LD_LIBRARY_PATH:+${LD_LIBRARY_PATH//:/ }} /usr/lib/x86_64-linux-gnu /usr/local/cuda/lib64 /usr/lib64; do
        compgen -G "$dir/$name*" >/dev/null && return 0
    done
    return 1
}
find_lib libcuda.so || missing+=("libcuda.so (the NVIDIA driver's user-space library)")
if [[ "$device" == cuda* ]] && ! find_lib libnvrtc.so; then
    # PyTorch's CUDA wheels bring NVRTC as a Python package: put its folder on the loader's path.
    nvrtc=""
    if command -v python3 >/dev/null 2>&1; then
        nvrtc=$(python3 - <<'EOF' 2>/dev/null
import glob, os, site
roots = site.getsitepackages() + [site.getusersitepackages()]
hits = [p for r in roots for p in glob.glob(os.path.join(r, "nvidia", "**", "libnvrtc.so*"), recursive=True)]
print(os.path.dirname(sorted(hits)[0]) if hits else "")
EOF
)
    fi
    if [[ -n "$nvrtc" ]]; then
        export LD_LIBRARY_PATH="$nvrtc${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    else
        missing+=("libnvrtc.so (NVRTC: a CUDA toolkit, or pip's nvidia-cuda-nvrtc)")
    fi
fi
# The bundle's libraries for detr-pose only (python3 and nvidia-smi keep the system's).
libpath="${LD_LIBRARY_PATH:-}"
[[ -d "$here/lib" ]] && libpath="$here/lib${libpath:+:$libpath}"
dp() { LD_LIBRARY_PATH="$libpath" "$bin" "$@"; }

if [[ ! -x "$bin" ]]; then
    missing+=("the detr-pose binary at $bin (make it with --bundle, or pass --bin)")
elif ! started=$(dp --version 2>&1); then
    missing+=("what the binary needs to start ($(echo "$started" | tail -n 1))")
fi
[[ -f "$fixtures/notimm.pth" ]] || missing+=("the reference fixtures in $fixtures")
if (( ${#missing[@]} > 0 )); then
    echo "gpu_check: GPU $gpu found, but missing: $(IFS=';'; echo "${missing[*]}")" >&2
    exit 3
fi

mkdir -p "$out"
cd "$out" || die "cannot enter $out"
rows=()
failed=0
row() { rows+=("| $1 | $2 |"); }
last_line() { tail -n 1 "$1" 2>/dev/null; }
now() { date +%s.%N; }
seconds() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", b - a }'; }
threads=$(nproc)

# 1. Reference equality on the device.
if dp forward --weights "$fixtures/notimm.pth" --image "$fixtures/input.png" --no-resize \
    --out raw.safetensors --reference "$fixtures/notimm-reference.safetensors" --max-diff 1e-4 \
    --device "$device" >reference.log 2>&1; then
    row "reference equality ($device, 1e-4)" "pass: $(grep -o 'pred_logits [^,]*' reference.log)"
else
    row "reference equality ($device, 1e-4)" "FAIL: $(last_line reference.log)"
    failed=1
fi

# 2. 50 r50 training steps at batch 16, from random weights (the timing does not depend on them).
dp generate --out train --images 800 --seed 1 --threads "$threads" >generate.log 2>&1 &&
    dp generate --out val --images 100 --seed 2 --threads "$threads" >>generate.log 2>&1 ||
    { row "data" "FAIL: $(last_line generate.log)"; failed=1; }
rm -rf r50-run
if [[ -d val ]]; then
    start=$(now)
    if dp train --model r50 --train train --val val --out r50-run --epochs 1 --batch-size 16 \
        --workers "$threads" --device "$device" >train.log 2>&1; then
        wall=$(seconds "$start" "$(now)")
        rate=$(python3 -c "import json,sys; r = json.loads(open(sys.argv[1]).readline())['images_per_s']; print('%.3f s/step (%.2f images/s)' % (16 / r, r))" \
            r50-run/metrics.jsonl 2>/dev/null || echo "see $out/r50-run/metrics.jsonl")
        row "r50 training, batch 16, 50 steps" "$rate; ${wall} s with validation and checkpoints"
    else
        row "r50 training, batch 16, 50 steps" "FAIL: $(last_line train.log)"
        failed=1
    fi
fi

# 3. Inference of the shipped lite model: 1 and 50 images, the difference per image (start-up out).
if [[ -d val ]]; then
    images=(val/images/0000{00..49}.png)
    for precision in f32 bf16; do
        t0=$(now)
        ok=1
        dp predict "${images[0]}" --out "predict-$precision-1" --device "$device" \
            --precision "$precision" >"predict-$precision.log" 2>&1 || ok=0
        t1=$(now)
        dp predict "${images[@]}" --out "predict-$precision-50" --device "$device" \
            --precision "$precision" >>"predict-$precision.log" 2>&1 || ok=0
        t2=$(now)
        if (( ok )); then
            per=$(awk -v a="$t0" -v b="$t1" -v c="$t2" 'BEGIN { printf "%.4f", ((c - b) - (b - a)) / 49 }')
            row "lite inference, $precision" "$per s/image (50 images, start-up excluded)"
        else
            row "lite inference, $precision" "FAIL: $(last_line "predict-$precision.log")"
            failed=1
        fi
    done
fi

# 4. The shipped lite model's validation eval on the device.
if [[ -d val ]]; then
    if dp eval --data val --out lite-eval --device "$device" --matcher s5 >eval.log 2>&1; then
        summary=$(python3 - lite-eval/metrics.json <<'EOF' 2>/dev/null
import json, sys
m = json.load(open(sys.argv[1]))
t = m["angle_error_deg"]
print("recall %.3f, COCO AP %.3f / AP50 %.3f, Table 1 s5 bottle %.2f / can %.2f deg"
      % (m["localised"]["recall"], m["coco"]["AP"], m["coco"]["AP50"], t["bottle"], t["can"]))
EOF
)
        row "lite validation eval (100 bins, seed 2)" "${summary:-see $out/lite-eval/report.md}"
    else
        row "lite validation eval (100 bins, seed 2)" "FAIL: $(last_line eval.log)"
        failed=1
    fi
fi

echo
echo "detr-pose GPU check: $gpu; device $device; $(date -u +%FT%TZ); files in $out"
echo
echo "| check | result |"
echo "|---|---|"
printf '%s\n' "${rows[@]}"
exit "$failed"
