#!/usr/bin/env python3
"""PyTorch's AdamW on one tensor for the fused AdamW's test (crates/train/tests/adamw.rs): three
steps of `torch.optim.AdamW` (single-tensor loop, `foreach=False`), in float64, from the same
parameters with the same gradients, once with DETR's epsilon 1e-8 and once with burn's 1e-5.
The gradients are small (1e-7 to 1e-3, as a global-norm clip of 0.1 leaves them), where the two
epsilons give different steps.

    .venv-ref/bin/python scripts/make_adamw_fixture.py    # writes crates/train/tests/data/adamw_reference.json
"""
import json
from pathlib import Path

import torch

OUT = Path(__file__).resolve().parent.parent / "crates/train/tests/data/adamw_reference.json"
N, STEPS, LR, WD = 64, 3, 1e-3, 1e-4


def main():
    gen = torch.Generator().manual_seed(7)
    start = (torch.rand(N, generator=gen, dtype=torch.float64) * 2 - 1).float().double()
    # magnitudes spread over 1e-7 .. 1e-3, random signs
    scale = 10 ** (-7 + 4 * torch.rand(STEPS, N, generator=gen, dtype=torch.float64))
    sign = torch.where(torch.rand(STEPS, N, generator=gen, dtype=torch.float64) < 0.5, -1.0, 1.0)
    grads = (scale * sign).float().double()
    cases = []
    for eps in (1e-8, 1e-5):
        p = torch.nn.Parameter(start.clone())
        opt = torch.optim.AdamW([p], lr=LR, betas=(0.9, 0.999), eps=eps, weight_decay=WD,
                                foreach=False)
        for step in range(STEPS):
            p.grad = grads[step].clone()
            opt.step()
        state = opt.state[p]
        cases.append({"epsilon": eps, "param": p.detach().tolist(),
                      "moment_1": state["exp_avg"].tolist(), "moment_2": state["exp_avg_sq"].tolist()})
    doc = {"source": "scripts/make_adamw_fixture.py", "torch": torch.__version__, "lr": LR,
           "weight_decay": WD, "start": start.tolist(), "grads": grads.tolist(), "cases": cases}
    OUT.write_text(json.dumps(doc) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
