#!/usr/bin/env bash
# The paper's experiment end to end (DETR-POSE-2D, Section 5 and Table 1): data in the paper's mix,
# DETR-R50 fine-tuned from the official COCO checkpoint once per matcher scenario s1..s5, each scored
# on a test split with its own matcher, and one report with Table 1 (every column, ours and the
# paper's units) and Fig. 5/6 with a curve per scenario.
#
#   bash scripts/paper_protocol.sh --detr-checkpoint detr-r50-e632da11.pth [--device cuda] [--out DIR]
#   bash scripts/paper_protocol.sh --scale toy            # every step at toy size, a minute on a CPU
#
# Options:
#   --detr-checkpoint PTH  the official facebookresearch/detr DETR-R50 checkpoint (it cannot be
#                          downloaded here; any file `detr-pose train --init` reads). Toy scale
#                          defaults to the small official-layout fixture of
#                          scripts/make_reference_fixtures.py.
#   --scale full|toy       full (default): 9500 training, 500 validation and 500 test bins at 640x480,
#                          `r50`, batch 16, 20 epochs; toy: 8 / 4 / 4 bins of 160x120, the `tiny`
#                          preset's input size, batch 2, one epoch.
#   --device D             passed to train and eval (flex, tch-cpu, tch-cuda, cuda, ...).
#   --out DIR              everything goes here (default runs/paper-protocol-SCALE).
#   --bin PATH             the detr-pose binary (default: target/release/detr-pose, built with the
#                          features --device needs when cargo is there).
#   --shards N             generator processes per split (default: the core count), merged after.
#   --seed S               data seed: train S, validation S+1, test S+2 (`generate --splits`' rule).
#
# The model follows the paper's choices, each an option of ours (docs/design.md, "Deviations"):
# COCO's category ids and 92-way class head kept (`--category-ids coco`, `--class-head coco`),
# the unnormalised visibility (`--visibility-activation none`), modal boxes (`--bbox modal`, as
# BlenderProc writes them), the paper's mix of 5/10/20/30/50 bottles and cans. DETR's optimiser
# settings (lr 1e-4, backbone 1e-5, AdamW 1e-4, clip 0.1). Each scenario keeps the checkpoint with
# the best validation score (best.safetensors); the test split is never used to choose.
#
# Rerun the same command to resume: finished shards, merged splits, runs and reports are kept, a
# stopped training resumes where it stopped. OUT/protocol.md records what ran.
set -euo pipefail
cd "$(dirname "$0")/.."

scale=full
device=""
out=""
bin=""
checkpoint=""
shards=$(nproc)
seed=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --scale) scale="$2"; shift 2 ;;
        --device) device="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        --bin) bin="$2"; shift 2 ;;
        --detr-checkpoint) checkpoint="$2"; shift 2 ;;
        --shards) shards="$2"; shift 2 ;;
        --seed) seed="$2"; shift 2 ;;
        -h|--help) awk 'NR > 1 && /^#/ { print; next } NR > 1 { exit }' "$0"; exit 0 ;;
        *) echo "paper_protocol.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done

case "$scale" in
    full)
        counts=(9500 500 500); size=(--width 640 --height 480); objects=5,10,20,30,50
        model=r50; batch=16; epochs=20 ;;
    toy)
        counts=(8 4 4); size=(--width 160 --height 120); objects=5,10
        model=tiny; batch=2; epochs=1
        checkpoint="${checkpoint:-crates/model/tests/fixtures/notimm.pth}" ;;
    *) echo "paper_protocol.sh: --scale is full or toy, not $scale" >&2; exit 2 ;;
esac
if [[ -z "$checkpoint" ]]; then
    echo "paper_protocol.sh: --detr-checkpoint PTH is required at full scale (the official DETR-R50" \
         "checkpoint, detr-r50-e632da11.pth from facebookresearch/detr; it cannot be downloaded here)" >&2
    exit 2
fi
if [[ ! -f "$checkpoint" ]]; then
    echo "paper_protocol.sh: --detr-checkpoint $checkpoint: no such file" >&2
    exit 2
fi
if ! [[ "$shards" =~ ^[1-9][0-9]*$ ]]; then
    echo "paper_protocol.sh: --shards is a whole number above 0, not $shards" >&2
    exit 2
fi
out="${out:-runs/paper-protocol-$scale}"
device_args=()
[[ -n "$device" ]] && device_args=(--device "$device")
if [[ -z "$bin" ]]; then
    features=()
    case "$device" in
        cuda*) features=(--features cuda) ;;
        tch*) features=(--features tch) ;;
    esac
    if command -v cargo >/dev/null; then
        cargo build --release -p detr-pose "${features[@]}"
    fi
    bin=target/release/detr-pose
fi
if [[ ! -x "$bin" ]]; then
    echo "paper_protocol.sh: no detr-pose binary at $bin (build one, or pass --bin)" >&2
    exit 2
fi

data="$out/data"
mkdir -p "$data/shards"
started=$(date +%s)
log() { echo "[paper_protocol $(( $(date +%s) - started )) s] $*"; }

# 1. Data: each split from its own seed, generated as SHARDS processes of one thread each (the same
#    images as one process; `generate` resumes a stopped shard), then merged.
names=(train val test)
for i in 0 1 2; do
    name=${names[$i]}
    images=${counts[$i]}
    split_seed=$(( seed + i ))
    if [[ -f "$data/$name/annotations.json" ]]; then
        log "$name: kept ($data/$name)"
        continue
    fi
    n=$(( shards < images ? shards : images ))
    pids=()
    parts=()
    for (( k = 0; k < n; k++ )); do
        part="$data/shards/$name-$k"
        parts+=("$part")
        "$bin" generate --out "$part" --images "$images" --shard "$k/$n" \
            --seed "$split_seed" "${size[@]}" --objects "$objects" --classes bottle,can \
            --category-ids coco --bbox modal --threads 1 >"$part.log" 2>&1 &
        pids+=($!)
    done
    for (( k = 0; k < n; k++ )); do
        if ! wait "${pids[$k]}"; then
            echo "paper_protocol.sh: generating ${parts[$k]} failed:" >&2
            cat "${parts[$k]}.log" >&2
            exit 1
        fi
    done
    "$bin" merge --out "$data/$name" "${parts[@]}"
    log "$name: $images bins, seed $split_seed, $n shards merged into $data/$name"
done

# 2. One fine-tune per matcher scenario, each resumable.
for scenario in s1 s2 s3 s4 s5; do
    run="$out/runs/$scenario"
    if [[ -f "$run/state.json" ]]; then
        start=(--resume)
    else
        start=(--init "$checkpoint")
    fi
    "$bin" train --model "$model" --train "$data/train" --val "$data/val" --out "$run" "${start[@]}" \
        --class-head coco --visibility-activation none --matcher "$scenario" \
        --epochs "$epochs" --batch-size "$batch" --seed 42 "${device_args[@]}"
    log "trained $scenario"
    # Scored on the test split; eval pairs with the matcher the run trained with (its config.json).
    "$bin" eval --weights "$run/best.safetensors" --data "$data/test" --out "$run/eval-test" \
        --label "$scenario" "${device_args[@]}"
done

# 3. Table 1 and Fig. 5/6 of all five, re-scored from their saved detections, each with its matcher.
"$bin" eval --predictions "$out/runs/s1/eval-test/detections.json" --data "$data/test" \
    --matcher s1 --label s1 --out "$out/table1" \
    --compare "$out/runs/s2/eval-test" "$out/runs/s3/eval-test" "$out/runs/s4/eval-test" \
    "$out/runs/s5/eval-test"

{
    echo "# The paper's protocol, scale $scale"
    echo
    echo "- commit: $(git rev-parse --short HEAD 2>/dev/null || echo unknown); finished $(date -u +%FT%TZ)"
    echo "- binary: $bin; device: ${device:-default}; $(nproc) cores"
    echo "- data: train ${counts[0]} (seed $seed), validation ${counts[1]} (seed $(( seed + 1 ))), test ${counts[2]} (seed $(( seed + 2 ))); ${size[*]}; objects $objects; bottle, can; COCO ids; modal boxes; $shards shards per split"
    echo "- model: --model $model --init $checkpoint --class-head coco --visibility-activation none; batch $batch; $epochs epochs; seed 42"
    echo "- checkpoints: each run's best.safetensors (validation); reported on test"
    echo "- seconds: $(( $(date +%s) - started ))"
    echo
    echo "Table 1 and Fig. 5/6: table1/report.md; each scenario's report: runs/sK/eval-test/."
} > "$out/protocol.md.tmp"
mv "$out/protocol.md.tmp" "$out/protocol.md"
log "done: $out/table1/report.md"
sed -n '/^## Table 1/,/^## /p' "$out/table1/report.md"
