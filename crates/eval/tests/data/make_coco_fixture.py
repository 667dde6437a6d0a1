"""Makes the COCO AP fixture of crates/eval/tests/coco_pycocotools.rs and its pycocotools reference.

Usage (from the repository root, in the venv of `bash scripts/setup_python.sh`, pycocotools 2.0.11):
    .venv/bin/python crates/eval/tests/data/make_coco_fixture.py crates/eval/tests/data/coco_fixture
    .venv/bin/python crates/eval/tests/data/make_coco_fixture.py --reference-only DIR

Writes DIR/annotations.json (a COCO+pose dataset of 24 images 640x480 with small, medium and large
bottles, cans and boxes), DIR/predictions.json (jittered, dropped, duplicated, mislabelled and spurious
detections with distinct scores, seed 7) and DIR/pycocotools.json: pycocotools' 12 bbox `stats`.
With --reference-only it only recomputes
pycocotools.json from the existing files (the test does this when DETR_POSE_PYTHON names a Python).
"""

import contextlib
import io
import json
import math
import random
import sys
from pathlib import Path


def make(out: Path) -> None:
    rng = random.Random(7)
    width, height = 640, 480
    images, annotations, detections = [], [], []
    categories = [
        {"id": 1, "name": "bottle", "symmetry": "none"},
        {"id": 2, "name": "can", "symmetry": "flip"},
        {"id": 3, "name": "box", "symmetry": "flip"},
    ]
    ann_id = 1
    for image_id in range(1, 25):
        images.append({"id": image_id, "file_name": f"{image_id - 1:06d}.png", "width": width, "height": height})
        for _ in range(rng.randint(0, 9)):
            side = rng.choice([12.0, 24.0, 40.0, 70.0, 120.0, 200.0])
            w = round(side * rng.uniform(0.5, 1.5), 2)
            h = round(side * rng.uniform(0.5, 1.5), 2)
            x = round(rng.uniform(0, width - w), 2)
            y = round(rng.uniform(0, height - h), 2)
            angle = rng.uniform(-math.pi, math.pi)
            category = rng.randint(1, 3)
            annotations.append({
                "id": ann_id, "image_id": image_id, "category_id": category, "bbox": [x, y, w, h],
                "area": round(w * h * rng.uniform(0.4, 1.0), 2), "iscrowd": 0,
                "rotation": [math.cos(angle), math.sin(angle)], "axis_px": round(max(w, h), 2),
                "visibility": round(rng.uniform(0.05, 1.0), 3),
            })
            ann_id += 1
            copies = rng.choices([0, 1, 2], weights=[0.15, 0.7, 0.15])[0]
            for _ in range(copies):
                jitter = lambda v, s: v + rng.gauss(0.0, s)
                dw = max(1.0, jitter(w, 0.08 * w))
                dh = max(1.0, jitter(h, 0.08 * h))
                dx = min(max(0.0, jitter(x, 0.08 * w)), width - dw)
                dy = min(max(0.0, jitter(y, 0.08 * h)), height - dh)
                label = category if rng.random() > 0.1 else rng.randint(1, 3)
                detections.append({"image_id": image_id, "category_id": label,
                                   "bbox": [round(v, 2) for v in (dx, dy, dw, dh)],
                                   "rotation": [math.cos(angle + 0.1), math.sin(angle + 0.1)],
                                   "visibility": 0.5})
        for _ in range(rng.randint(0, 3)):
            w, h = rng.uniform(10, 150), rng.uniform(10, 150)
            detections.append({"image_id": image_id, "category_id": rng.randint(1, 3),
                               "bbox": [round(rng.uniform(0, width - w), 2), round(rng.uniform(0, height - h), 2),
                                        round(w, 2), round(h, 2)],
                               "rotation": [1.0, 0.0], "visibility": 0.5})
    scores = rng.sample(range(1, 100000), len(detections))
    for det, score in zip(detections, scores):
        det["score"] = score / 100000.0
    out.mkdir(parents=True, exist_ok=True)
    (out / "annotations.json").write_text(json.dumps(
        {"images": images, "annotations": annotations, "categories": categories}, indent=1))
    (out / "predictions.json").write_text(json.dumps(detections, indent=1))


def reference(out: Path) -> dict:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(out / "annotations.json"))
        dt = gt.loadRes(str(out / "predictions.json"))
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return {"pycocotools": "2.0.11", "stats": [float(v) for v in ev.stats]}


if __name__ == "__main__":
    args = sys.argv[1:]
    reference_only = "--reference-only" in args
    args = [a for a in args if a != "--reference-only"]
    folder = Path(args[0])
    if not reference_only:
        make(folder)
    result = reference(folder)
    if reference_only:
        print(json.dumps(result))
    else:
        (folder / "pycocotools.json").write_text(json.dumps(result, indent=1) + "\n")
