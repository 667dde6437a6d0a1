#!/usr/bin/env python3
"""Where a burn Flex training step's time goes: `perf record` of the release `bench_step` example,
its samples grouped as scripts/bench_train_step.py groups PyTorch's ops under PROFILE=1
(convolutions, matrix products, elementwise, reductions, copies and allocation, the optimizer), plus
what only Flex shows as symbols (the autodiff graph, random numbers, the kernel's page faults), by
thread (the calling thread against rayon's workers). Prints figures; asserts nothing.

    cargo build --release -p detr-pose-train --example bench_step
    python3 scripts/profile_step.py [BENCH_STEP ARGS...]      # default: lite 4 320 427 4 1

Needs `perf` (Debian's linux-perf) and perf_event access.
"""
import collections
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target/release/examples/bench_step"

# (group, pattern over the symbol); the first that matches names the group
GROUPS = [
    ("page faults, zeroing, copies (kernel and libc)",
     r"clear_page|page_fault|do_anonymous|memset|memmove|memcpy|__memcpy|__memset|handle_mm|_raw_spin|"
     r"zap_|free_pages|alloc_pages|rmqueue|unmap|mmap|lru|folio"),
    ("allocator (malloc, free)", r"malloc|_int_free|cfree|^free$|realloc|calloc|sysmalloc|arena"),
    ("matrix products (gemm)", r"gemm|matmul|nano_gemm|pack_"),
    ("convolution (forward and backward)",
     r"conv|im2col|col2im|depthwise|conv_plane|weight_grad|input_grad|dot_strided"),
    ("random numbers (dropout masks)", r"rand|chacha|ChaCha|Distribution|sampler|Bernoulli"),
    ("optimizer", r"adam|Adam|optim|clip|grad_norm"),
    ("softmax, reductions", r"softmax|reduce|sum_|_sum|mean|argmax|max_dim|min_dim|topk"),
    ("elementwise (activations, arithmetic, masks)",
     r"binary|unary|zip|elementwise|map_|expf|exp|log|sqrt|mask|clamp|relu|sigmoid|powf|tanh|"
     r"comparison|scalar|portable|simd|macerator"),
    ("copies, layout (Flex)", r"copy|contiguous|slice|cat|gather|scatter|select|permute|strided|"
                              r"to_contiguous|layout|from_iter|extend|repeat|expand|pad"),
    ("autodiff graph", r"burn_autodiff|autodiff|Backward|backward|graph|Node|checkpoint"),
    ("the project (matcher, criterion, model)", r"detr_pose|hungarian|lsap|pathfinding"),
    ("thread wake-ups and waits (kernel)", r"finish_task_switch|schedule|futex|syscall|SYSCALL|"
                                           r"sched_|wake_up|try_to_wake"),
]
# The SIMD loops that Flex's kernels hand to rayon (depthwise convolution planes, elementwise) run on
# the workers as `macerator` dispatch inside a closure: their stack does not name the op.
SIMD_GROUP = "SIMD loops on rayon's workers (depthwise convolution planes, elementwise)"


# Frames that say nothing of the op: SIMD dispatch, closures, rayon's and the standard library's
# plumbing. A sample is named by its first frame, leaf first, that is not one of these.
GENERIC = re.compile(r"^(core::ops::function|core::iter|core::slice|rayon::|rayon_core::|"
                     r"std::|alloc::|<rayon|<core::|<alloc::|<&F|\[unknown\]|__rust|crossbeam)")


def group_of(symbol):
    for group, pattern in GROUPS:
        if re.search(pattern, symbol):
            return group
    return None


def name_sample(frames):
    """(group, symbol) of one sample's stack, leaf first."""
    simd = None
    for symbol in frames:
        if symbol.startswith("macerator::"):
            simd = simd or symbol
            continue
        if GENERIC.match(symbol):
            continue
        group = group_of(symbol)
        if group is not None:
            return group, symbol
    if simd is not None:
        return SIMD_GROUP, simd
    return "other (rayon's plumbing, unnamed closures)", frames[0] if frames else "?"


def samples(script):
    """(thread, frames leaf first) of each sample in `perf script` output."""
    thread, frames = None, []
    for line in script.splitlines():
        if not line.strip():
            if thread is not None:
                yield thread, frames
            thread, frames = None, []
        elif not line.startswith((" ", "\t")):
            head = line.split()
            thread = f"{head[0]} ({head[1]})" if len(head) > 1 else head[0]
        else:
            parts = line.strip().split(" ", 1)
            symbol = parts[1].rsplit(" (", 1)[0] if len(parts) > 1 else "?"
            frames.append(re.sub(r"\+0x[0-9a-f]+$", "", symbol))
    if thread is not None:
        yield thread, frames


def main():
    args = sys.argv[1:] or ["lite", "4", "320", "427", "4", "1"]
    if not BIN.exists():
        sys.exit(f"error: {BIN} not built (cargo build --release -p detr-pose-train --example bench_step)")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "perf.data"
        subprocess.run(["perf", "record", "-q", "-F", "199", "--call-graph", "dwarf,16384", "-o", str(data), "--", str(BIN), *args],
                       check=True, cwd=ROOT)
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "comm,tid,ip,sym"],
                                check=True, capture_output=True, text=True).stdout
    by_group, by_thread, by_symbol = collections.Counter(), collections.Counter(), collections.Counter()
    total = 0
    for thread, frames in samples(script):
        group, symbol = name_sample(frames)
        by_group[group] += 1
        by_thread[thread] += 1
        by_symbol[(symbol, group)] += 1
        total += 1
    if total == 0:
        sys.exit("error: perf recorded no samples")
    print(f"PROFILE bench_step {' '.join(args)}: {total} samples by group")
    for group, n in by_group.most_common():
        print(f"PROFILE {n / total * 100:5.1f} %  {group}")
    print("PROFILE by thread")
    for thread, n in by_thread.most_common():
        print(f"PROFILE {n / total * 100:5.1f} %  {thread}")
    for (symbol, group), n in by_symbol.most_common(20):
        print(f"PROFILE top {n / total * 100:5.1f} %  {symbol[:110]} [{group}]")


if __name__ == "__main__":
    main()
