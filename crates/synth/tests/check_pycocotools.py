"""Checks a generated annotations.json with pycocotools (run by tests/generate.rs).

Usage: python check_pycocotools.py DATASET_DIR
Every annotation's RLE must decode (pycocotools.mask.decode) to a mask of the image's size whose
pixel count equals `area`, and re-encoding that mask must give the same compressed string.
Prints one line per problem and exits 1 if there is any; prints a summary and exits 0 otherwise.
"""
import sys

import numpy as np
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO


def main(dataset_dir):
    path = f"{dataset_dir}/annotations.json"
    coco = COCO(path)
    problems = 0
    for ann in coco.loadAnns(coco.getAnnIds()):
        image = coco.loadImgs(ann["image_id"])[0]
        rle = {"size": ann["segmentation"]["size"], "counts": ann["segmentation"]["counts"].encode()}
        decoded = mask_utils.decode(rle)
        if decoded.shape != (image["height"], image["width"]):
            print(f"annotation {ann['id']}: mask shape {decoded.shape}")
            problems += 1
            continue
        area = int(decoded.sum())
        if area != ann["area"] or int(mask_utils.area(rle)) != ann["area"]:
            print(f"annotation {ann['id']}: decoded area {area}, annotated {ann['area']}")
            problems += 1
        again = mask_utils.encode(np.asfortranarray(decoded))["counts"].decode()
        if again != ann["segmentation"]["counts"]:
            print(f"annotation {ann['id']}: re-encoded string differs")
            problems += 1
        # annToMask goes through the same path COCO tools use.
        if int(coco.annToMask(ann).sum()) != ann["area"]:
            print(f"annotation {ann['id']}: annToMask area differs")
            problems += 1
    count = len(coco.getAnnIds())
    if problems:
        sys.exit(1)
    print(f"pycocotools: {count} masks decode to their areas and re-encode identically")


if __name__ == "__main__":
    main(sys.argv[1])
