#!/usr/bin/env python3
"""Reference outputs of ImageNet EfficientNet-Lite0 for the Rust port (crates/model/tests/efficientnet.rs).

The weights are the PyPI package's efficientnet-lite0-57934424.pth (scripts/get_efficientnet_lite0.sh),
in lukemelas EfficientNet-PyTorch names. They are loaded in order into timm's `tf_efficientnet_lite0`
(TensorFlow "SAME" padding, ReLU6, no squeeze-excite, batch-norm eps 1e-3), whose tensors come in the
same order with the same shapes; the script checks that pairing shape by shape.

Pinned versions: scripts/requirements-ref.txt (torch 2.9.0, timm 1.0.22, scikit-image 0.26.0 for the photo).

    .venv-ref/bin/python scripts/make_lite0_reference.py [--weights PTH]

Writes crates/model/tests/fixtures/lite0-reference.safetensors:
    chelsea          [1, 3, 224, 224]  scikit-image's `chelsea` photo, bilinear to 224x224, (x - 0.5) / 0.5
    chelsea_features [1, 320, 7, 7]    the last block's output (stride 32, before conv_head)
    chelsea_logits   [1, 1000]         ImageNet logits
    odd              [2, 3, 97, 130]   random input of odd and even sides (asymmetric SAME padding)
    odd_features     [2, 320, 4, 5]
"""

import argparse
import os
import subprocess

import numpy as np
import timm
import torch
from PIL import Image
from safetensors.torch import save_file
from skimage import data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_lite0(weights: str) -> torch.nn.Module:
    model = timm.create_model("tf_efficientnet_lite0", pretrained=False).eval()
    source = torch.load(weights, map_location="cpu")
    target = model.state_dict()
    assert len(source) == len(target), (len(source), len(target))
    mapped = {}
    for (src_key, src), (dst_key, dst) in zip(source.items(), target.items()):
        assert src.shape == dst.shape, f"{src_key} {tuple(src.shape)} vs {dst_key} {tuple(dst.shape)}"
        mapped[dst_key] = src
    model.load_state_dict(mapped)
    return model


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--weights", default=None)
    parser.add_argument("--out", default=os.path.join(ROOT, "crates/model/tests/fixtures/lite0-reference.safetensors"))
    args = parser.parse_args()
    weights = args.weights or subprocess.check_output(
        ["bash", os.path.join(ROOT, "scripts/get_efficientnet_lite0.sh")], text=True).strip().splitlines()[-1]
    model = load_lite0(weights)

    photo = Image.fromarray(data.chelsea()).convert("RGB").resize((224, 224), Image.BILINEAR)
    x = torch.from_numpy(np.asarray(photo, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
    x = ((x - 0.5) / 0.5).contiguous()
    torch.manual_seed(0)
    odd = torch.randn(2, 3, 97, 130)
    with torch.no_grad():
        features = model.forward_features(x)  # conv_head + bn2 included in timm: take the blocks' output
        blocks = model.blocks(model.bn1(model.conv_stem(x)))
        logits = model(x)
        odd_features = model.blocks(model.bn1(model.conv_stem(odd)))
    del features
    probs = logits.softmax(-1)
    top = int(probs.argmax())
    print(f"chelsea: top-1 class {top} p {float(probs[0, top]):.3f}; features {tuple(blocks.shape)}; "
          f"odd features {tuple(odd_features.shape)}")
    save_file({"chelsea": x, "chelsea_features": blocks.contiguous(), "chelsea_logits": logits.contiguous(),
               "odd": odd, "odd_features": odd_features.contiguous()}, args.out)
    print(f"wrote {args.out} ({os.path.getsize(args.out)} bytes)")


if __name__ == "__main__":
    main()
