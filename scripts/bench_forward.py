#!/usr/bin/env python3
"""Full-size DETR-R50 forward on CPU: PyTorch (Hugging Face DetrForObjectDetection) against the burn port
(crates/model/examples/bench_forward.rs) on the same weights, interleaved in one run. Prints seconds per
image for each size and the ratio burn / PyTorch. A benchmark, not a test: figures only.

Extends shared/probes/framework-bench/pytorch_bench.py from backbone + encoder to the whole network.
Weights: the random DETR-R50 of `scripts/make_reference_fixtures.py --full` (.cache/reference-full/timm),
made first if missing. Versions: scripts/requirements-ref.txt.

    .venv-ref/bin/python scripts/bench_forward.py [--sizes 480x640,800x1066] [--iters 3] [--rounds 2]
        [--threads N] [--rust-bin target/release/examples/bench_forward]
        [--backend DEVICE=BINARY ...]   # more burn columns, e.g. tch=target-tch/release/examples/bench_forward

The Rust binary is built with `cargo build --release -p detr-pose-model --example bench_forward` when
missing, unless --rust-bin names another. (Until session 35 the default was the dev build, which took
2.2x the release build's time at 480x640 on a Zen 5: 0.98 s against 0.43-0.45 s per image in one
session, PyTorch 0.47-0.58 s beside them; the model crate's own code is not only orchestration.)
"""

import argparse
import os
import re
import statistics
import subprocess
import sys
import time

import torch
from transformers import DetrForObjectDetection

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def torch_times(model, sizes, iters):
    out = {}
    with torch.inference_mode():
        for h, w in sizes:
            pixels = torch.randn(1, 3, h, w)
            mask = torch.ones(1, h, w, dtype=torch.long)
            times = []
            for it in range(iters + 1):
                t0 = time.perf_counter()
                model(pixel_values=pixels, pixel_mask=mask)
                if it > 0:
                    times.append(time.perf_counter() - t0)
            out[(h, w)] = statistics.median(times)
    return out


def rust_times(binary, weights, sizes, iters, device="flex"):
    spec = ",".join(f"{h}x{w}" for h, w in sizes)
    cmd = [binary, "--weights", weights, "--sizes", spec, "--iters", str(iters)]
    env = dict(os.environ, DETR_POSE_DEVICE=device)
    text = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
    out = {}
    for m in re.finditer(rf"RESULT burn-{re.escape(device)} (\d+)x(\d+) s_per_img=([0-9.]+)", text):
        out[(int(m.group(1)), int(m.group(2)))] = float(m.group(3))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="480x640,800x1066")
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--weights", default=os.path.join(ROOT, ".cache/reference-full/timm"))
    parser.add_argument("--backend", action="append", default=[],
                        help="DEVICE=BINARY: another burn column (the binary built with that backend)")
    parser.add_argument("--rust-bin", default=os.path.join(ROOT, "target/release/examples/bench_forward"))
    args = parser.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    if not os.path.isdir(args.weights):
        subprocess.run([sys.executable, os.path.join(ROOT, "scripts/make_reference_fixtures.py"), "--full"],
                       check=True)
    if not os.path.exists(args.rust_bin):
        subprocess.run(["cargo", "build", "--release", "-p", "detr-pose-model", "--example", "bench_forward"],
                       check=True, cwd=ROOT)
    torch.set_num_threads(args.threads)
    model = DetrForObjectDetection.from_pretrained(args.weights).eval()
    print(f"DEVICE CPU, {os.cpu_count()} cores; torch {torch.__version__} threads {args.threads}; "
          f"burn Flex (rayon); weights {args.weights}")
    backends = [("flex", args.rust_bin)] + [tuple(b.split("=", 1)) for b in args.backend]
    py = {s: [] for s in sizes}
    rs = {(name, s): [] for name, _ in backends for s in sizes}
    for _ in range(args.rounds):
        for s, t in torch_times(model, sizes, args.iters).items():
            py[s].append(t)
        for name, binary in backends:
            for s, t in rust_times(binary, args.weights, sizes, args.iters, name).items():
                rs[(name, s)].append(t)
    header = f"{'size (HxW)':>12} {'pytorch s/img':>14}"
    for name, _ in backends:
        header += f" {name + ' s/img':>12} {name + '/pytorch':>13}"
    print(header)
    for s in sizes:
        p = statistics.median(py[s])
        line = f"{s[0]:>5}x{s[1]:<6} {p:>14.3f}"
        for name, _ in backends:
            r = statistics.median(rs[(name, s)])
            line += f" {r:>12.3f} {r / p:>13.2f}"
        print(line)


if __name__ == "__main__":
    main()
