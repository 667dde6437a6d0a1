#!/usr/bin/env python3
"""Reference outputs and gradients of multi-scale deformable attention from PyTorch, for the
decoder's deformable cross-attention (crates/model/src/nn/deformable_attention.rs; test:
crates/model/tests/deformable_attention.rs).

The sampling core is Deformable DETR's (Zhu et al., ICLR 2021, eq. 3): every head of every query
reads P points on each of L value maps, bilinearly, with zeros outside the map (grid_sample with
`align_corners=False`, `padding_mode="zeros"`, the way the paper's PyTorch core samples), and sums
them with its attention weights. Written here from the equation with `F.grid_sample`, not copied.

Two kinds of case, each drawn from a seeded normal distribution with an upstream gradient G and
L = sum(out * G):
- "core": value [b, S, H, dh] (the levels' rows concatenated), locations [b, q, H, L, P, 2] in
  [0, 1] of each level (some outside it, to reach the zero padding), weights [b, q, H, L, P];
  stores out [b, q, H * dh] and dL/dvalue, dL/dlocations, dL/dweights.
- "module": the whole attention (value projection, sampling offsets and attention weights from
  the query, the box-form locations ref_xy + offset / P * ref_wh / 2, softmax over a head's L * P
  points, output projection), from the query [b, q, d], reference boxes [b, q, 4] (cx, cy, w, h)
  in [0, 1] and the levels' input rows [b, S, d], with the four linear layers' weights stored;
  stores out [b, q, d] and dL/dquery, dL/dinput.

Writes crates/model/tests/data/deformable_reference.json.

Run: .venv-ref/bin/python scripts/make_deformable_fixture.py   (torch 2.9)
"""

import json
from pathlib import Path

import torch
import torch.nn.functional as F

OUT = Path(__file__).resolve().parent.parent / "crates/model/tests/data/deformable_reference.json"


def sample(value, shapes, loc, weights):
    """value [b, S, H, dh], shapes [(h, w)] per level, loc [b, q, H, L, P, 2] (x, y in [0, 1] of
    each level), weights [b, q, H, L, P] -> [b, q, H * dh]."""
    b, _, heads, dh = value.shape
    _, q, _, levels, points, _ = loc.shape
    per_level = value.split([h * w for h, w in shapes], dim=1)
    out = value.new_zeros(b * heads, dh, q)
    for level, (h, w) in enumerate(shapes):
        v = per_level[level].permute(0, 2, 3, 1).reshape(b * heads, dh, h, w)
        grid = (2 * loc[:, :, :, level] - 1).permute(0, 2, 1, 3, 4).reshape(b * heads, q, points, 2)
        s = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        wl = weights[:, :, :, level].permute(0, 2, 1, 3).reshape(b * heads, 1, q, points)
        out = out + (s * wl).sum(-1)
    return out.reshape(b, heads * dh, q).transpose(1, 2)


def flat(t):
    return [round(float(x), 9) for x in t.detach().reshape(-1).tolist()]


def core_case(name, seed, b, q, heads, dh, shapes, points):
    g = torch.Generator().manual_seed(seed)
    levels = len(shapes)
    tokens = sum(h * w for h, w in shapes)
    value = torch.randn(b, tokens, heads, dh, generator=g, dtype=torch.float64).requires_grad_()
    # Locations from -0.2 to 1.2: some points sit past the border, where samples fade to zero.
    loc = (torch.rand(b, q, heads, levels, points, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2)
    loc.requires_grad_()
    weights = torch.rand(b, q, heads, levels, points, generator=g, dtype=torch.float64)
    weights.requires_grad_()
    out = sample(value, shapes, loc, weights)
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (out * grad).sum().backward()
    return {
        "name": name,
        "kind": "core",
        "batch": b, "queries": q, "heads": heads, "head_dim": dh, "points": points,
        "shapes": [list(s) for s in shapes],
        "value": flat(value), "locations": flat(loc), "weights": flat(weights),
        "grad_out": flat(grad), "out": flat(out),
        "grad_value": flat(value.grad), "grad_locations": flat(loc.grad),
        "grad_weights": flat(weights.grad),
    }


def module_case(name, seed, b, q, d, heads, shapes, points):
    g = torch.Generator().manual_seed(seed)
    levels = len(shapes)
    tokens = sum(h * w for h, w in shapes)
    dt = torch.float64
    randn = lambda *s, scale=1.0: torch.randn(*s, generator=g, dtype=dt) * scale
    query = randn(b, q, d).requires_grad_()
    inputs = randn(b, tokens, d).requires_grad_()
    centre = torch.rand(b, q, 2, generator=g, dtype=dt) * 0.8 + 0.1
    size = torch.rand(b, q, 2, generator=g, dtype=dt) * 0.5 + 0.05
    reference = torch.cat([centre, size], -1)
    # Linear layers as y = x W^T + b (PyTorch's layout; stored so).
    layers = {
        "value_proj": (randn(d, d, scale=d ** -0.5), randn(d, scale=0.1)),
        "sampling_offsets": (randn(heads * levels * points * 2, d, scale=0.3 * d ** -0.5),
                             randn(heads * levels * points * 2, scale=0.5)),
        "attention_weights": (randn(heads * levels * points, d, scale=d ** -0.5),
                              randn(heads * levels * points, scale=0.1)),
        "output_proj": (randn(d, d, scale=d ** -0.5), randn(d, scale=0.1)),
    }
    lin = lambda x, key: F.linear(x, *layers[key])
    dh = d // heads
    value = lin(inputs, "value_proj").reshape(b, tokens, heads, dh)
    offsets = lin(query, "sampling_offsets").reshape(b, q, heads, levels, points, 2)
    weights = F.softmax(lin(query, "attention_weights").reshape(b, q, heads, levels * points), -1)
    weights = weights.reshape(b, q, heads, levels, points)
    loc = reference[:, :, None, None, None, :2] + offsets / points * reference[:, :, None, None, None, 2:] * 0.5
    out = lin(sample(value, shapes, loc, weights), "output_proj")
    grad = torch.randn(out.shape, generator=g, dtype=dt)
    (out * grad).sum().backward()
    return {
        "name": name,
        "kind": "module",
        "batch": b, "queries": q, "d_model": d, "heads": heads, "points": points,
        "shapes": [list(s) for s in shapes],
        "query": flat(query), "inputs": flat(inputs), "reference": flat(reference),
        "layers": {k: {"weight": flat(w), "bias": flat(bias)} for k, (w, bias) in layers.items()},
        "grad_out": flat(grad), "out": flat(out),
        "grad_query": flat(query.grad), "grad_inputs": flat(inputs.grad),
    }


def main():
    cases = [
        core_case("one_level", 1, 1, 3, 2, 4, [(5, 7)], 3),
        core_case("two_levels", 2, 2, 4, 2, 3, [(6, 8), (3, 4)], 2),
        core_case("one_row_and_column", 3, 1, 2, 1, 2, [(1, 5), (4, 1)], 4),
        module_case("module_two_levels", 4, 2, 3, 16, 4, [(4, 6), (2, 3)], 2),
    ]
    payload = {"torch": torch.__version__, "cases": cases}
    OUT.write_text(json.dumps(payload, separators=(",", ":")) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(cases)} cases)")


if __name__ == "__main__":
    main()
