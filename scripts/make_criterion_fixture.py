#!/usr/bin/env python3
"""Reference numbers for crates/model/src/loss/criterion.rs: DETR's HungarianMatcher and SetCriterion
(facebookresearch/detr models/matcher.py, models/detr.py, util/box_ops.py), re-stated here in
PyTorch with the paper's rotation and visibility terms, on a small fixed random case.

Writes crates/model/tests/data/criterion_reference.json: the inputs (two decoder layers of
predictions for 3 images x 4 queries, one image without objects), the targets, and for four matcher
presets (s4: Euclidean rotation + visibility cost; s3: Manhattan rotation cost; s1; s5) the matches of each
layer, every loss term, the weighted total and its gradients with respect to the final layer's
logits, boxes, rotation and visibility.

Run: .venv-ref/bin/python scripts/make_criterion_fixture.py   (torch 2.9, scipy)
"""

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

OUT = Path(__file__).resolve().parent.parent / "crates/model/tests/data/criterion_reference.json"

NUM_CLASSES = 4  # bottle 1, can 2, box 3; index 0 unused; index 4 = no object
EOS_COEF = 0.1
WEIGHTS = {"w_ce": 1.0, "w_bbox": 5.0, "w_giou": 2.0, "w_rot": 5.0, "w_vis": 1.0}
PRESETS = {
    "s4": {"cost_class": 1.0, "cost_bbox": 5.0, "cost_giou": 2.0, "cost_rot": 1.0, "rot_norm": "l2", "cost_vis": 1.0},
    "s3": {"cost_class": 1.0, "cost_bbox": 5.0, "cost_giou": 2.0, "cost_rot": 1.0, "rot_norm": "l1", "cost_vis": 0.0},
    "s1": {"cost_class": 1.0, "cost_bbox": 5.0, "cost_giou": 2.0, "cost_rot": 0.0, "rot_norm": "l2", "cost_vis": 0.0},
    "s5": {"cost_class": 1.0, "cost_bbox": 5.0, "cost_giou": 2.0, "cost_rot": 5.0, "rot_norm": "l2", "cost_vis": 0.0},
}
FLIP = {1: False, 2: True, 3: True}
BATCH, QUERIES, LAYERS = 3, 4, 2


def box_cxcywh_to_xyxy(b):
    cx, cy, w, h = b.unbind(-1)
    return torch.stack([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)


def box_area(b):
    return (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])


def generalized_box_iou(a, b):
    """Pairwise GIoU [n, m] of xyxy boxes (DETR util/box_ops.py)."""
    area_a, area_b = box_area(a), box_area(b)
    lt = torch.max(a[:, None, :2], b[:, :2])
    rb = torch.min(a[:, None, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b - inter
    iou = inter / union
    lt = torch.min(a[:, None, :2], b[:, :2])
    rb = torch.max(a[:, None, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    enclosing = wh[..., 0] * wh[..., 1]
    return iou - (enclosing - union) / enclosing


@torch.no_grad()
def match(layer, targets, cost):
    """DETR's HungarianMatcher plus the rotation and visibility cost terms."""
    probs = layer["logits"].softmax(-1)
    out = []
    for b, t in enumerate(targets):
        if len(t["labels"]) == 0:
            out.append([])
            continue
        labels = torch.tensor(t["labels"])
        tb = torch.tensor(t["boxes"]).reshape(-1, 4)
        tr = torch.tensor(t["rotation"]).reshape(-1, 2)
        tv = torch.tensor(t["visibility"])
        flip = torch.tensor(t["flip"])
        c = -cost["cost_class"] * probs[b][:, labels]
        c = c + cost["cost_bbox"] * torch.cdist(layer["boxes"][b], tb, p=1)
        c = c - cost["cost_giou"] * generalized_box_iou(box_cxcywh_to_xyxy(layer["boxes"][b]), box_cxcywh_to_xyxy(tb))
        p = 1 if cost["rot_norm"] == "l1" else 2
        direct = torch.cdist(layer["rotation"][b], tr, p=p)
        opposite = torch.cdist(layer["rotation"][b], -tr, p=p)
        rot = torch.where(flip[None, :], torch.minimum(direct, opposite), direct)
        c = c + cost["cost_rot"] * rot
        c = c + cost["cost_vis"] * (layer["visibility"][b][:, 0][:, None] - tv[None, :]).abs()
        rows, cols = linear_sum_assignment(c.numpy())
        out.append([[int(r), int(k)] for r, k in zip(rows, cols)])
    return out


def layer_losses(layer, targets, matches, num_boxes):
    """SetCriterion's loss_labels and loss_boxes, plus Huber rotation and visibility losses."""
    empty_weight = torch.ones(NUM_CLASSES + 1)
    empty_weight[-1] = EOS_COEF
    target_classes = torch.full((BATCH, QUERIES), NUM_CLASSES, dtype=torch.int64)
    src_idx, tgt = [], {"boxes": [], "rotation": [], "visibility": [], "flip": []}
    for b, pairs in enumerate(matches):
        for q, j in pairs:
            target_classes[b, q] = targets[b]["labels"][j]
            src_idx.append((b, q))
            tgt["boxes"].append(targets[b]["boxes"][4 * j : 4 * j + 4])
            tgt["rotation"].append(targets[b]["rotation"][2 * j : 2 * j + 2])
            tgt["visibility"].append([targets[b]["visibility"][j]])
            tgt["flip"].append(targets[b]["flip"][j])
    ce = F.cross_entropy(layer["logits"].transpose(1, 2), target_classes, empty_weight)
    bi = torch.tensor([b for b, _ in src_idx])
    qi = torch.tensor([q for _, q in src_idx])
    src_boxes = layer["boxes"][bi, qi]
    tgt_boxes = torch.tensor(tgt["boxes"])
    bbox = F.l1_loss(src_boxes, tgt_boxes, reduction="none").sum() / num_boxes
    giou = (1 - torch.diag(generalized_box_iou(box_cxcywh_to_xyxy(src_boxes), box_cxcywh_to_xyxy(tgt_boxes)))).sum() / num_boxes
    src_rot = layer["rotation"][bi, qi]
    tgt_rot = torch.tensor(tgt["rotation"])
    direct = F.huber_loss(src_rot, tgt_rot, reduction="none", delta=1.0).sum(-1)
    opposite = F.huber_loss(src_rot, -tgt_rot, reduction="none", delta=1.0).sum(-1)
    rot = torch.where(torch.tensor(tgt["flip"]), torch.minimum(direct, opposite), direct).sum() / num_boxes
    vis = F.huber_loss(layer["visibility"][bi, qi], torch.tensor(tgt["visibility"]), reduction="none", delta=1.0).sum() / num_boxes
    return {"ce": ce, "bbox": bbox, "giou": giou, "rotation": rot, "visibility": vis}


def flat(t):
    return [round(float(x), 7) for x in t.detach().reshape(-1)]


def main():
    g = torch.Generator().manual_seed(20261213)
    layers = []
    for _ in range(LAYERS):
        layers.append(
            {
                "logits": torch.randn(BATCH, QUERIES, NUM_CLASSES + 1, generator=g) * 2.0,
                "boxes": torch.sigmoid(torch.randn(BATCH, QUERIES, 4, generator=g) * 0.8),
                # Spread beyond the Huber delta so both branches are exercised.
                "rotation": torch.randn(BATCH, QUERIES, 2, generator=g) * 1.2,
                "visibility": torch.sigmoid(torch.randn(BATCH, QUERIES, 1, generator=g)),
            }
        )
    # Round the inputs to what the JSON stores, so Rust sees exactly these numbers.
    for layer in layers:
        for k in layer:
            layer[k] = torch.tensor(flat(layer[k])).reshape(layer[k].shape)
    # Image 0: a bottle and a can; image 1: empty; image 2: a can and a box.
    labels = [[1, 2], [], [2, 3]]
    targets = []
    for lab in labels:
        n = len(lab)
        cxcy = torch.rand(n, 2, generator=g) * 0.6 + 0.2
        wh = torch.rand(n, 2, generator=g) * 0.3 + 0.05
        angle = torch.rand(n, generator=g) * 6.2831853 - 3.1415927
        rot = torch.stack([angle.cos(), angle.sin()], -1)
        targets.append(
            {
                "labels": lab,
                "boxes": flat(torch.cat([cxcy, wh], -1)),
                "rotation": flat(rot),
                "visibility": flat(torch.rand(n, generator=g)),
                "flip": [FLIP[c] for c in lab],
            }
        )
    # Image 2's can is predicted exactly as -v by a confident query of the final layer, which the
    # flip-aware matcher and loss must treat as exact.
    final = layers[-1]
    final["rotation"][2, 1] = -torch.tensor(targets[2]["rotation"][0:2])
    final["boxes"][2, 1] = torch.tensor(targets[2]["boxes"][0:4])
    num_boxes = max(sum(len(t["labels"]) for t in targets), 1)

    cases = []
    for name, cost in PRESETS.items():
        leaves = {k: v.clone().requires_grad_(True) for k, v in layers[-1].items()}
        graph_layers = layers[:-1] + [leaves]
        total = torch.zeros(())
        per_layer = []
        for layer in graph_layers:
            m = match(layer, targets, cost)
            losses = layer_losses(layer, targets, m, num_boxes)
            total = total + WEIGHTS["w_ce"] * losses["ce"] + WEIGHTS["w_bbox"] * losses["bbox"] + WEIGHTS["w_giou"] * losses["giou"]
            total = total + WEIGHTS["w_rot"] * losses["rotation"] + WEIGHTS["w_vis"] * losses["visibility"]
            per_layer.append({"matches": m, **{k: float(v.detach()) for k, v in losses.items()}})
        total.backward()
        cases.append(
            {
                "preset": name,
                "matcher": cost,
                "layers": per_layer,
                "total": float(total.detach()),
                "grad_final": {k: flat(v.grad) for k, v in leaves.items()},
            }
        )

    doc = {
        "note": "made by scripts/make_criterion_fixture.py (torch %s, scipy); layers are aux first, final last" % torch.__version__,
        "num_classes": NUM_CLASSES,
        "eos_coef": EOS_COEF,
        "weights": WEIGHTS,
        "batch": BATCH,
        "queries": QUERIES,
        "num_boxes": num_boxes,
        "layers": [{k: flat(v) for k, v in layer.items()} for layer in layers],
        "targets": targets,
        "cases": cases,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {OUT}")
    for c in cases:
        print(c["preset"], "total", c["total"], "final", {k: round(v, 5) for k, v in c["layers"][-1].items() if k != "matches"})


if __name__ == "__main__":
    main()
