"""Writes pillow_resize.json: Pillow's BILINEAR resize of small synthetic RGB images, the reference that
crates/dataset/src/image.rs's resize_bilinear must reproduce byte for byte.

Run by hand: python3 -m venv venv && venv/bin/pip install pillow==11.3.0 && venv/bin/python make_pillow_resize.py
The input pixel at (x, y), channel c is (x * 37 + y * 91 + c * 53 + x * y * 7) % 256 (the test rebuilds it).
"""
import json
import os

import PIL
from PIL import Image

CASES = [((23, 17), (11, 8)), ((23, 17), (40, 31)), ((23, 17), (30, 9)), ((23, 17), (23, 5)),
         ((64, 48), (107, 80)), ((64, 48), (13, 10)), ((7, 3), (3, 2))]

def source(w, h):
    img = Image.new("RGB", (w, h))
    img.putdata([tuple((x * 37 + y * 91 + c * 53 + x * y * 7) % 256 for c in range(3))
                 for y in range(h) for x in range(w)])
    return img

out = {"pillow": PIL.__version__, "cases": []}
for (w, h), (ow, oh) in CASES:
    resized = source(w, h).resize((ow, oh), Image.BILINEAR)
    out["cases"].append({"input": [w, h], "output": [ow, oh], "rgb_hex": resized.tobytes().hex()})
path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pillow_resize.json")
with open(path, "w") as f:
    json.dump(out, f)
    f.write("\n")
