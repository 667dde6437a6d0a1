#!/usr/bin/env python3
"""Where a model's angle error comes from: detection or direction.

For every ground-truth object with a defined direction (axis_px >= 10), takes the detection of the same
class with the highest IoU (scores at least --score) and reports, per IoU band, how many objects have such a
detection and the mean angle error of those (flip-symmetric classes: the better of v and -v). A rotation head
that has learnt directions shows small errors at high IoU even while detection is weak; the Table 1 mean
(Hungarian pairs over all queries) mixes both. Plain Python, no packages.

    python3 scripts/angle_by_localisation.py --data DIR --detections REPORT/detections.json [--score 0.0]
"""
import argparse
import json
import math
from collections import defaultdict


def iou(a, b):
    ax0, ay0, aw, ah = a
    bx0, by0, bw, bh = b
    ix = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    iy = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = ix * iy
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def angle_deg(pred, truth, flip):
    n = math.hypot(*pred)
    if n == 0:
        return 90.0 if flip else 180.0
    c = (pred[0] * truth[0] + pred[1] * truth[1]) / (n * math.hypot(*truth))
    c = max(-1.0, min(1.0, c))
    if flip:
        c = abs(c)
    return math.degrees(math.acos(c))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--detections", required=True)
    p.add_argument("--score", type=float, default=0.0)
    p.add_argument("--axis-px-min", type=float, default=10.0)
    a = p.parse_args()
    data = json.load(open(f"{a.data}/annotations.json"))
    flip = {c["id"]: c.get("symmetry") == "flip" for c in data["categories"]}
    dets = defaultdict(list)
    for d in json.load(open(a.detections)):
        if d["score"] >= a.score and d.get("rotation") is not None:
            dets[(d["image_id"], d["category_id"])].append(d)
    bands = [(0.75, 1.01), (0.5, 0.75), (0.3, 0.5), (0.0, 0.3)]
    sums = {b: [0, 0.0] for b in bands}
    total = 0
    for g in data["annotations"]:
        if g["axis_px"] < a.axis_px_min:
            continue
        total += 1
        best = max(dets[(g["image_id"], g["category_id"])], key=lambda d: iou(d["bbox"], g["bbox"]), default=None)
        o = iou(best["bbox"], g["bbox"]) if best else 0.0
        for lo, hi in bands:
            if lo <= o < hi:
                s = sums[(lo, hi)]
                s[0] += 1
                if best:
                    s[1] += angle_deg(best["rotation"], g["rotation"], flip[g["category_id"]])
    print(f"{total} objects with a defined direction; best same-class detection by IoU (score >= {a.score})")
    print(f"{'IoU band':>12} {'objects':>8} {'share':>6} {'mean angle error (deg)':>23}")
    for (lo, hi), (n, s) in sums.items():
        mean = f"{s / n:.2f}" if n else "-"
        print(f"{lo:>5.2f}-{min(hi, 1.0):<5.2f} {n:>8} {n / max(total, 1):>6.1%} {mean:>23}")


if __name__ == "__main__":
    main()
