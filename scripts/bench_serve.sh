#!/usr/bin/env bash
# Figures, not a test: `detr-pose serve` driven by the oha load generator at concurrency 1, 4 and 16,
# beside `predict`'s per-image time, all in one run on this machine. Prints throughput, p50/p95/p99
# latency, errors, the mean batch size and the service's peak resident memory.
#   bash scripts/bench_serve.sh                 # 30 s per concurrency
#   DURATION=60s MAX_BATCH=8 bash scripts/bench_serve.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DURATION="${DURATION:-30s}"
MAX_BATCH="${MAX_BATCH:-4}"
OHA_VERSION="${OHA_VERSION:-1.10.0}"
OHA=.cache/oha/bin/oha
if [ ! -x "$OHA" ]; then
  echo "installing oha $OHA_VERSION into .cache/oha (once)" >&2
  cargo install --quiet --locked oha --version "$OHA_VERSION" --root .cache/oha
fi
cargo build --release --locked --quiet
BIN="$PWD/target/release/detr-pose"
WORK="$(mktemp -d)"
trap 'kill "${SERVER:-}" 2>/dev/null || true; rm -rf "$WORK"' EXIT
"$BIN" generate --out "$WORK/data" --images 21 --objects 20 --seed 101 >/dev/null 2>&1
IMAGE="$WORK/data/images/000000.png"

# predict's per-image time: 21 images minus 1 image, over 20 (the model load cancels out).
seconds() { local s; s=$(date +%s.%N); "$@" >/dev/null 2>&1; echo "$(date +%s.%N) - $s" | bc; }
one=$(seconds "$BIN" predict --out "$WORK/p1" "$IMAGE")
all=$(seconds "$BIN" predict --out "$WORK/p21" "$WORK"/data/images/*.png)
PREDICT_MS=$(echo "($all - $one) * 1000 / 20" | bc -l)

"$BIN" serve --bind 127.0.0.1:0 --max-batch "$MAX_BATCH" --queue 256 2>"$WORK/serve.log" &
SERVER=$!
for _ in $(seq 600); do
  ADDRESS=$(grep -o 'listening on http://[0-9.:]*' "$WORK/serve.log" | head -1 | sed 's|listening on ||' || true)
  [ -n "$ADDRESS" ] && curl -sf "$ADDRESS/readyz" >/dev/null && break
  sleep 0.2
done
[ -n "${ADDRESS:-}" ] || { cat "$WORK/serve.log" >&2; exit 1; }

for c in 1 4 16; do
  "$OHA" -z "$DURATION" -c "$c" -m POST -T image/png -D "$IMAGE" --no-tui --output-format json \
    "$ADDRESS/v1/detect" > "$WORK/oha-$c.json"
  curl -s "$ADDRESS/metrics" > "$WORK/metrics-$c.txt"
done
PEAK_KIB=$(awk '/VmHWM/ {print $2}' "/proc/$SERVER/status")
kill -TERM "$SERVER"; wait "$SERVER" || true; SERVER=

python3 - "$WORK" "$PREDICT_MS" "$PEAK_KIB" "$MAX_BATCH" <<'PY'
import json, re, sys
work, predict_ms, peak_kib, max_batch = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
def metric(text, name):
    m = re.search(rf"^{re.escape(name)} ([0-9.e+-]+)$", text, re.M)
    return float(m.group(1)) if m else 0.0
print(f"CPU: {cpu}; 2 threads; max batch {max_batch}; predict per image {predict_ms:.0f} ms (same run)")
print("| concurrency | requests/s | p50 ms | p95 ms | p99 ms | non-200 | cut at the end | mean batch | service inference ms | p50 / predict |")
print("|---|---|---|---|---|---|---|---|---|---|")
previous = {"count": 0.0, "sum": 0.0, "seconds": 0.0}
base = None
for c in (1, 4, 16):
    o = json.load(open(f"{work}/oha-{c}.json"))
    summary, pct = o["summary"], o["latencyPercentiles"]
    codes = o.get("statusCodeDistribution", {})
    non_200 = sum(v for k, v in codes.items() if k != "200")
    # oha aborts the requests still in flight when the duration ends: not the service's errors.
    cut = sum(o.get("errorDistribution", {}).values())
    text = open(f"{work}/metrics-{c}.txt").read()
    count, total = metric(text, "detr_pose_batch_size_count"), metric(text, "detr_pose_batch_size_sum")
    seconds = metric(text, "detr_pose_inference_seconds_sum")
    batches = max(count - previous["count"], 1)
    batch = (total - previous["sum"]) / batches
    inference_ms = (seconds - previous["seconds"]) * 1000 / batches
    previous = {"count": count, "sum": total, "seconds": seconds}
    rps = summary["requestsPerSec"]
    base = base or rps
    p50 = pct["p50"] * 1000
    print(f"| {c} | {rps:.2f} ({rps / base:.2f}x) | {p50:.0f} | {pct['p95'] * 1000:.0f} | {pct['p99'] * 1000:.0f} "
          f"| {non_200} | {cut} | {batch:.2f} | {inference_ms:.0f} | {p50 / predict_ms:.3f} |")
print(f"peak resident memory of the service: {peak_kib / 1024:.0f} MiB")
PY
