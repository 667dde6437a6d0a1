#!/usr/bin/env python3
"""Reference outputs and gradients of a 2-D convolution from PyTorch, for the patches of burn's CPU
backend (vendor/README.md; test: crates/model/tests/conv_grad.rs).

Each case draws x, W, b and an upstream gradient G from a seeded normal distribution, computes
y = conv2d(x, W, b) and L = sum(y * G), and stores y, dL/dW, dL/dx and dL/db (y checks the
patched forward of strided depthwise and narrow convolutions, src/ops/conv.rs). The cases cover the
shapes the project's networks have (a narrow ResNet stem, EfficientNet's depthwise layers with
stride 1 and 2, 1x1 projections) and the options around them (channel multipliers, groups,
dilation, padding on one side only, TensorFlow's one-sided "same" padding at stride 2), kept small so the file stays a few tens of kB.

Writes crates/model/tests/data/conv_grad_reference.json.

Run: .venv-ref/bin/python scripts/make_conv_grad_fixture.py   (torch 2.9)
"""

import json
from pathlib import Path

import torch
import torch.nn.functional as F

OUT = Path(__file__).resolve().parent.parent / "crates/model/tests/data/conv_grad_reference.json"

# name, x shape [B, C_in, H, W], weight shape [C_out, C_in / groups, KH, KW], stride, padding as
# (top, bottom, left, right), dilation, groups
CASES = [
    ("stem_stride2", [4, 3, 9, 10], [16, 3, 7, 7], 2, (3, 3, 3, 3), 1, 1),
    ("depthwise_5x5", [2, 6, 9, 10], [6, 1, 5, 5], 1, (2, 2, 2, 2), 1, 6),
    ("depthwise_stride2", [2, 6, 9, 10], [6, 1, 3, 3], 2, (1, 1, 1, 1), 1, 6),
    ("channel_multiplier", [2, 3, 8, 9], [6, 1, 3, 3], 1, (1, 1, 1, 1), 1, 3),
    ("grouped_dilated", [2, 4, 8, 9], [6, 2, 3, 3], 1, (0, 0, 0, 0), 2, 2),
    ("pointwise", [3, 8, 5, 6], [5, 8, 1, 1], 1, (0, 0, 0, 0), 1, 1),
    ("pointwise_stride2", [2, 8, 7, 6], [5, 8, 1, 1], 2, (0, 0, 0, 0), 1, 1),
    ("dense_dilated", [2, 3, 8, 9], [4, 3, 3, 3], 1, (2, 2, 2, 2), 2, 1),
    ("one_sided_padding", [2, 3, 8, 8], [4, 3, 4, 4], 1, (1, 2, 1, 2), 1, 1),
    # rows longer than the kernel's 16 lanes
    ("depthwise_long_rows", [1, 2, 5, 70], [2, 1, 3, 3], 1, (1, 1, 1, 1), 1, 2),
    ("depthwise_long_rows_stride2", [1, 2, 5, 75], [2, 1, 5, 5], 2, (2, 2, 2, 2), 1, 2),
    ("wide_stride3", [1, 10, 9, 11], [12, 10, 3, 3], 3, (1, 1, 1, 1), 1, 1),
    # TensorFlow's "same" padding at stride 2, one-sided on an even side, as EfficientNet-Lite's
    # stage starts have it: Flex's depthwise path pads these by bounds (appended last, so the
    # earlier cases draw the same numbers)
    ("depthwise_same_stride2", [2, 6, 10, 9], [6, 1, 3, 3], 2, (0, 1, 1, 1), 1, 6),
    ("depthwise_same_5x5_stride2", [1, 4, 12, 11], [4, 1, 5, 5], 2, (1, 2, 2, 2), 1, 4),
]


def flat(t):
    """Values as f32 would print them: every input is an f32 value, so the test reads it exactly."""
    return [float(f"{v:.9g}") for v in t.detach().float().reshape(-1).tolist()]


def draw(shape, gen):
    """Seeded normal values, rounded to f32 (what the test feeds burn), held in f64."""
    return torch.randn(shape, generator=gen, dtype=torch.float64).float().double()


def main():
    gen = torch.Generator().manual_seed(2026)
    cases = []
    for name, x_shape, w_shape, stride, pad, dilation, groups in CASES:
        x = draw(x_shape, gen).requires_grad_(True)
        w = draw(w_shape, gen).requires_grad_(True)
        b = draw([w_shape[0]], gen).requires_grad_(True)
        top, bottom, left, right = pad
        padded = F.pad(x, (left, right, top, bottom))
        y = F.conv2d(padded, w, b, stride=stride, dilation=dilation, groups=groups)
        g = draw(y.shape, gen)
        # The gradients are computed in f64 from the f32 inputs: the test's f32 result differs from
        # them by its own rounding only.
        (y * g).sum().backward()
        cases.append(
            {
                "name": name,
                "x_shape": x_shape,
                "weight_shape": w_shape,
                "out_shape": list(y.shape),
                "stride": stride,
                "padding": list(pad),
                "dilation": dilation,
                "groups": groups,
                "x": flat(x),
                "weight": flat(w),
                "bias": flat(b),
                "upstream": flat(g),
                "output": flat(y),
                "grad_weight": flat(w.grad),
                "grad_x": flat(x.grad),
                "grad_bias": flat(b.grad),
            }
        )
    OUT.write_text(json.dumps({"torch": torch.__version__, "cases": cases}, separators=(",", ":")) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(cases)} cases)")


if __name__ == "__main__":
    main()
