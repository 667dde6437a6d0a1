#!/usr/bin/env bash
# Figures, not a test: the same scenes rendered by the ray caster and by Blender Cycles at two sample
# counts, 640x480, side by side in one run on this machine: seconds per image (one worker, Blender on
# every core) and each stage's share; then a contact sheet of the three renders, a row each.
#   bash scripts/bench_cycles.sh                       # 4 images, 16 and 64 samples
#   IMAGES=8 SAMPLES="32 128" OUT=docs bash scripts/bench_cycles.sh
#   SPEC=examples/objects/objects.toml bash scripts/bench_cycles.sh   # the example meshes
set -euo pipefail
cd "$(dirname "$0")/.."
IMAGES="${IMAGES:-4}"
SAMPLES="${SAMPLES:-16 64}"
OUT="${OUT:-$(mktemp -d)}"
bash scripts/setup_blender.sh
cargo build --release --locked --quiet -p detr-pose
BIN="$PWD/target/release/detr-pose"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
classes=()
[ -n "${SPEC:-}" ] && classes=(--objects-spec "$SPEC")
common=(--images "$IMAGES" --objects 10,20,30,50 --seed 31 --threads 1 "${classes[@]}")
echo "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; $IMAGES images of 640x480"
printf '%-22s %s\n' "renderer" "time per image and stages (generate's own line)"
"$BIN" generate --out "$WORK/raycast" "${common[@]}" | tail -n 1 | sed 's/^/raycast                /'
rows=(--data "$WORK/raycast")
for s in $SAMPLES; do
  "$BIN" generate --out "$WORK/cycles-$s" "${common[@]}" --renderer cycles --cycles-samples "$s" \
    | tail -n 1 | sed "s/^/cycles, $s samples     /"
  rows+=(--data "$WORK/cycles-$s")
done
"$BIN" sheet "${rows[@]}" --images "$IMAGES" --plain --out "$OUT/raycast_vs_cycles.jpg" >/dev/null
echo "sheet (rows: raycast, then cycles at $SAMPLES samples): $OUT/raycast_vs_cycles.jpg"
