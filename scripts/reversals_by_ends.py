#!/usr/bin/env python3
"""Where a model's reversed bottles are: by which ends are visible, and, for those with both ends in
view, by how well the box that found them fits (IoU with the true box) and by objects in the bin.
Figures only; eval's breakdown (`by_visible_ends`, crates/eval/src/visible_ends.rs) computes the
first grouping the same way.

    .venv/bin/python scripts/reversals_by_ends.py DATA_DIR DETECTIONS.json

DETECTIONS.json is eval's detections.json (COCO results plus `rotation`). Matching as eval's "found":
detections by score, each claims the unclaimed object of its class with the highest IoU >= 0.5.
An end is visible when at least a quarter of 12 points on the outer part of its half of the
projected axis lie in the object's visible mask (pose's projected centre, annotation's heading).
"""
import json
import sys
from collections import defaultdict

import numpy as np
from pycocotools import mask as mask_utils

BOTTLE = 1
AXIS_PX_MIN = 10.0


def iou(a, b):
    iw = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = iw * ih
    return inter / (a[2] * a[3] + b[2] * b[3] - inter + 1e-12)


def end_visible(annotation, camera, mask, sign):
    t = annotation["pose"]["t"]
    centre = np.array([camera["fx"] * t[0] / t[2] + camera["cx"], camera["fy"] * t[1] / t[2] + camera["cy"]])
    u = np.array(annotation["rotation"]) * sign
    perp = np.array([-u[1], u[0]])
    length = annotation["axis_px"]
    seen = 0
    for along in (0.30, 0.36, 0.42, 0.48):
        for across in (-0.06, 0.0, 0.06):
            x, y = np.rint(centre + length * (along * u + across * perp)).astype(int)
            seen += 0 <= y < mask.shape[0] and 0 <= x < mask.shape[1] and bool(mask[y, x])
    return seen >= 0.25 * 12


def main(data_dir, detections_path):
    data = json.load(open(f"{data_dir}/annotations.json"))
    cameras = {image["id"]: image["camera"] for image in data["images"]}
    truth = defaultdict(list)
    for annotation in data["annotations"]:
        truth[annotation["image_id"]].append(annotation)
    detections = defaultdict(list)
    for detection in json.load(open(detections_path)):
        detections[detection["image_id"]].append(detection)
    found = []  # (ends visible, box IoU, objects in the image, reversed)
    for image, objects in truth.items():
        claimed = set()
        for det in sorted(detections[image], key=lambda d: -d["score"]):
            best, index = 0.5, None
            for i, obj in enumerate(objects):
                if i not in claimed and obj["category_id"] == det["category_id"]:
                    overlap = iou(det["bbox"], obj["bbox"])
                    if overlap >= best:
                        best, index = overlap, i
            if index is None:
                continue
            claimed.add(index)
            obj = objects[index]
            if obj["category_id"] != BOTTLE or obj["axis_px"] < AXIS_PX_MIN:
                continue
            mask = mask_utils.decode(obj["segmentation"])
            ends = (end_visible(obj, cameras[image], mask, 1.0), end_visible(obj, cameras[image], mask, -1.0))
            reversed_ = float(np.dot(det["rotation"], obj["rotation"])) < 0
            found.append((ends, best, len(objects), reversed_))

    def line(label, rows):
        n = len(rows)
        r = sum(row[3] for row in rows)
        print(f"{label}: {n} found bottles, {r} reversed ({100 * r / max(n, 1):.1f} %)")

    line("all", found)
    names = {(True, True): "both ends", (True, False): "neck only", (False, True): "base only", (False, False): "neither end"}
    for key, name in names.items():
        line(f"  {name}", [row for row in found if row[0] == key])
    both = [row for row in found if row[0] == (True, True)]
    for low, high in [(0.5, 0.6), (0.6, 0.7), (0.7, 0.8), (0.8, 0.9), (0.9, 1.01)]:
        line(f"  both ends, box IoU {low}-{min(high, 1.0)}", [row for row in both if low <= row[1] < high])
    for low, high in [(0, 15), (15, 25), (25, 35), (35, 1000)]:
        line(f"  both ends, {low}-{high if high < 1000 else ''} objects in the bin", [row for row in both if low <= row[2] < high])


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
