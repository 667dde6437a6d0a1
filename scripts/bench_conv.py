#!/usr/bin/env python3
"""The convolutions of a DETR-R50 training step, Flex against PyTorch, one at a time: runs the
release `bench_conv` example (crates/model/examples/bench_conv.rs) for Flex's figures and times the
same shapes in PyTorch (the forward as `F.conv2d`, the two gradients as `aten::convolution_backward`
with one output each, as autograd calls it), same thread count, one process after the other. Prints
both side by side and the step's totals (each layer times its count); asserts nothing.

    cargo build --release -p detr-pose-model --example bench_conv
    .venv-ref/bin/python scripts/bench_conv.py [HEIGHT WIDTH [REPS [ROUNDS]]]   # 480 640 5 1

Each round runs Flex, then PyTorch. BIN=PATH times another bench_conv binary (a build before a
change, say): with BIN2=PATH too, both binaries run in each round.
"""
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parent.parent
THREADS = int(os.environ.get("THREADS", "2"))


def flex_rows(binary, height, width, reps):
    env = dict(os.environ, RAYON_NUM_THREADS=str(THREADS))
    out = subprocess.run([binary, str(height), str(width), str(reps)], check=True, env=env,
                         capture_output=True, text=True).stdout
    rows = []
    for line in out.splitlines():
        if not line.startswith("CONV "):
            continue
        f = line[5:].split("|")
        seconds = [None if v == "-" else float(v) for v in f[9:12]]
        rows.append({"name": f[0], "count": int(f[1]), "shape": tuple(int(v) for v in f[2:9]),
                     "flex": seconds})
    if not rows:
        sys.exit(f"error: {binary} printed no CONV lines")
    return rows


def median_s(reps, fn):
    fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def torch_times(row, reps):
    c_in, c_out, k, stride, pad, h, w = row["shape"]
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(1, c_in, h, w, generator=gen) * 2 - 1
    weight = torch.rand(c_out, c_in, k, k, generator=gen) * 2 - 1
    g = torch.rand_like(F.conv2d(x, weight, None, stride, pad)) * 2 - 1
    flex = row["flex"]

    def grad(mask):
        return lambda: torch.ops.aten.convolution_backward(
            g, x, weight, None, [stride] * 2, [pad] * 2, [1, 1], False, [0, 0], 1, mask)

    with torch.no_grad():
        forward = median_s(reps, lambda: F.conv2d(x, weight, None, stride, pad))
        input_grad = None if flex[1] is None else median_s(reps, grad([True, False, False]))
        weight_grad = None if flex[2] is None else median_s(reps, grad([False, True, False]))
    return [forward, input_grad, weight_grad]


def fmt(s):
    return "-" if s is None else f"{s * 1000:.1f}"


def main():
    args = sys.argv[1:]
    height, width = (int(args[0]), int(args[1])) if len(args) >= 2 else (480, 640)
    reps = int(args[2]) if len(args) >= 3 else 5
    rounds = int(args[3]) if len(args) >= 4 else 1
    binaries = [os.environ.get("BIN", str(ROOT / "target/release/examples/bench_conv"))]
    if os.environ.get("BIN2"):
        binaries.append(os.environ["BIN2"])
    torch.set_num_threads(THREADS)
    print(f"BENCH_CONV ResNet-50 convolutions at {height}x{width}, batch 1, {THREADS} threads, "
          f"median of {reps}, {rounds} round(s); ms per call; torch {torch.__version__}")
    for r in range(rounds):
        flex = [flex_rows(b, height, width, reps) for b in binaries]
        rows = flex[0]
        for row in rows:
            row["torch"] = torch_times(row, reps)
        labels = [f"flex{'' if i == 0 else i + 1}" for i in range(len(binaries))]
        print(f"BENCH_CONV round {r + 1}: " + "; ".join(f"{l} = {b}" for l, b in zip(labels, binaries)))
        head = "| conv | n | " + " | ".join(
            f"{l} fwd / dx / dW" for l in labels) + " | torch fwd / dx / dW | " + " | ".join(
            f"{l}/torch" for l in labels) + " |"
        print(head)
        print("|" + "---|" * (3 + 2 * len(labels)))
        totals = {l: [0.0, 0.0, 0.0] for l in labels + ["torch"]}
        for i, row in enumerate(rows):
            cells, sums = [], []
            for l, f in zip(labels, flex):
                t = f[i]["flex"]
                cells.append(" / ".join(fmt(s) for s in t))
                sums.append(sum(s for s in t if s is not None))
            tt = row["torch"]
            torch_sum = sum(s for s in tt if s is not None)
            for l, f in zip(labels, flex):
                for j, s in enumerate(f[i]["flex"]):
                    totals[l][j] += row["count"] * (s or 0.0)
            for j, s in enumerate(tt):
                totals["torch"][j] += row["count"] * (s or 0.0)
            print(f"| {row['name']} | {row['count']} | " + " | ".join(cells) + " | "
                  + " / ".join(fmt(s) for s in tt) + " | "
                  + " | ".join(f"{s / torch_sum:.2f}" for s in sums) + " |")
        for l in labels + ["torch"]:
            t = totals[l]
            ratio = "" if l == "torch" else "  (%.2fx torch)" % (sum(t) / sum(totals["torch"]))
            print(f"BENCH_CONV step total {l}: forward {t[0]:.3f} s, input grad {t[1]:.3f} s, "
                  f"weight grad {t[2]:.3f} s, all {sum(t):.3f} s{ratio}")


if __name__ == "__main__":
    main()
