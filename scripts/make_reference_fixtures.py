#!/usr/bin/env python3
"""Reference fixtures for the Rust DETR port (crates/model/tests/reference.rs).

Builds random-weight Hugging Face `DetrForObjectDetection` models, writes their weights in the three
checkpoint kinds docs/design.md names, and the reference outputs of a fixed two-image batch (the second image
padded, so the padding mask is exercised).

Pinned versions (scripts/requirements-ref.txt): torch==2.9.0, transformers==4.57.6, timm==1.0.22,
safetensors==0.8.0, numpy==2.4.6, pillow==13.0.0. Run by hand:

    .venv-ref/bin/python scripts/make_reference_fixtures.py            # small models -> crates/model/tests/fixtures/
    .venv-ref/bin/python scripts/make_reference_fixtures.py --full     # DETR-R50 size -> .cache/reference-full/

Written per model NAME (`timm`: timm ResNet backbone names; `notimm`: transformers ResNet backbone names):
    NAME/config.json + NAME/model.safetensors   the Hugging Face folder
    NAME.pth                                     the same weights in the official facebookresearch/detr
                                                 layout ({"model": state_dict}, q/k/v merged into in_proj)
    NAME-reference.safetensors                   pred_logits [2, Q, C+1], pred_boxes [2, Q, 4] (cx, cy, w, h)
and once: input.png (the first image, RGB), input.safetensors: pixel_values [2, 3, H, W] (ImageNet
normalised), pixel_mask [2, H, W] (float32, 1 = real pixel, 0 = padding, as Hugging Face takes it).

Weights are random but not Hugging Face's init (std 0.02 everywhere would shrink activations to nothing):
fan-in scaled normals, random biases, and random frozen batch-norm statistics and LayerNorm affines, so
every tensor the port reads changes the outputs.
"""

import argparse
import json
import os
from collections import OrderedDict

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from transformers import DetrConfig, DetrForObjectDetection, ResNetConfig

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def detr_config(full: bool, timm: bool) -> DetrConfig:
    """Small (fixtures) or DETR-R50-sized config, with either backbone naming."""
    if full:
        sizes = dict(d_model=256, encoder_layers=6, decoder_layers=6, encoder_attention_heads=8,
                     decoder_attention_heads=8, encoder_ffn_dim=2048, decoder_ffn_dim=2048,
                     num_queries=100, num_labels=91)
        depths, widths = [3, 4, 6, 3], [64, 128, 256, 512]
    else:
        sizes = dict(d_model=32, encoder_layers=2, decoder_layers=2, encoder_attention_heads=8,
                     decoder_attention_heads=8, encoder_ffn_dim=64, decoder_ffn_dim=64,
                     num_queries=20, num_labels=4)
        depths, widths = [2, 1, 1, 1], [8, 16, 32, 64]
    if timm:
        # timm's ResNet takes layers/channels as model kwargs; its plain stem is always 64 wide.
        return DetrConfig(use_timm_backbone=True, backbone="resnet50", use_pretrained_backbone=False,
                          backbone_kwargs={"layers": tuple(depths), "channels": tuple(widths),
                                           "out_indices": (4,)},
                          **sizes)
    backbone = ResNetConfig(embedding_size=64, hidden_sizes=[4 * w for w in widths], depths=depths,
                            layer_type="bottleneck", out_features=["stage4"])
    return DetrConfig(use_timm_backbone=False, backbone_config=backbone, use_pretrained_backbone=False,
                      **sizes)


def randomise(model: torch.nn.Module, seed: int) -> None:
    """Fan-in scaled random weights; random frozen-BN statistics and LayerNorm affines."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            shape = t.shape
            if "running_mean" in name:
                t.copy_(torch.randn(shape, generator=g) * 0.1)
            elif "running_var" in name:
                t.copy_(torch.rand(shape, generator=g) * 1.5 + 0.5)
            elif t.dim() == 1 and ("normalization" in name or ".bn" in name or "downsample.1" in name):
                if name.endswith("weight"):
                    t.copy_(torch.rand(shape, generator=g) * 0.5 + 0.3)
                else:
                    t.copy_(torch.randn(shape, generator=g) * 0.1)
            elif t.dim() == 1 and "norm" in name and name.endswith("weight"):
                t.copy_(torch.rand(shape, generator=g) + 0.5)
            elif t.dim() == 1:
                t.copy_(torch.randn(shape, generator=g) * 0.1)
            elif "query_position_embeddings" in name:
                t.copy_(torch.randn(shape, generator=g))
            else:
                fan_in = int(np.prod(shape[1:]))
                t.copy_(torch.randn(shape, generator=g) / np.sqrt(fan_in))


def official_state_dict(hf: "OrderedDict[str, torch.Tensor]", timm: bool) -> "OrderedDict[str, torch.Tensor]":
    """Rename Hugging Face keys to facebookresearch/detr's and merge q/k/v into in_proj."""
    out = OrderedDict()
    pending = {}
    for key, t in hf.items():
        k = key
        if k.startswith("model.backbone.conv_encoder.model."):
            k = k[len("model.backbone.conv_encoder.model."):]
            if not timm:
                k = (k.replace("embedder.embedder.convolution", "conv1")
                      .replace("embedder.embedder.normalization", "bn1"))
                if k.startswith("encoder.stages."):
                    parts = k.split(".")  # encoder stages S layers I (layer K | shortcut) kind param
                    stage, block = int(parts[2]), parts[4]
                    rest = parts[5:]
                    if rest[0] == "shortcut":
                        sub = {"convolution": "downsample.0", "normalization": "downsample.1"}[rest[1]]
                    else:
                        conv = int(rest[1]) + 1
                        sub = {"convolution": f"conv{conv}", "normalization": f"bn{conv}"}[rest[2]]
                    k = f"layer{stage + 1}.{block}.{sub}.{rest[-1]}"
            k = "backbone.0.body." + k
        elif k.startswith("model.input_projection"):
            k = k.replace("model.input_projection", "input_proj")
        elif k.startswith("model.query_position_embeddings"):
            k = k.replace("model.query_position_embeddings", "query_embed")
        elif k.startswith("class_labels_classifier"):
            k = k.replace("class_labels_classifier", "class_embed")
        elif k.startswith("bbox_predictor"):
            k = k.replace("bbox_predictor", "bbox_embed")
        elif k.startswith("model.decoder.layernorm"):
            k = k.replace("model.decoder.layernorm", "transformer.decoder.norm")
        elif k.startswith("model.encoder.layers.") or k.startswith("model.decoder.layers."):
            decoder = k.startswith("model.decoder")
            k = "transformer." + k[len("model."):]
            k = k.replace("encoder_attn_layer_norm", "norm2")
            k = k.replace("self_attn_layer_norm", "norm1")
            k = k.replace("final_layer_norm", "norm3" if decoder else "norm2")
            k = k.replace("encoder_attn.", "multihead_attn.")
            k = k.replace("fc1", "linear1").replace("fc2", "linear2")
            for proj in ("q_proj", "k_proj", "v_proj"):
                if f".{proj}." in k:
                    base, kind = k.split(f".{proj}.")
                    pending.setdefault((base, kind), {})[proj] = t
                    k = None
                    break
            if k is None:
                entry = pending[(base, kind)]
                if len(entry) == 3:
                    merged = torch.cat([entry["q_proj"], entry["k_proj"], entry["v_proj"]], 0)
                    out[f"{base}.in_proj_{kind}"] = merged.clone()
                continue
        else:
            raise KeyError(f"unmapped key {key}")
        out[k] = t.clone()
    return out


def fixed_images(full: bool):
    """Two RGB images (uint8 HxWx3): a smooth pattern with shapes, and a smaller crop to be padded."""
    h, w = (480, 640) if full else (96, 128)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r = 0.5 + 0.5 * np.sin(x / w * 6.0 + y / h * 2.0)
    gch = 0.5 + 0.5 * np.cos(y / h * 5.0 - x / w)
    b = ((x - w * 0.6) ** 2 + (y - h * 0.4) ** 2 < (h * 0.2) ** 2).astype(np.float32)
    img = np.stack([r, gch, 0.2 + 0.6 * b], -1)
    img[int(h * 0.6):int(h * 0.85), int(w * 0.1):int(w * 0.35)] = [0.9, 0.1, 0.2]
    first = (img * 255.0).round().astype(np.uint8)
    # Small enough that padding survives the stride-32 nearest downsampling of the mask
    # (96x128 -> 57x70: the last feature row and column are padding).
    second = first[: int(h * 0.6), : int(w * 0.55)][::-1].copy()
    return first, second


def batch(first: np.ndarray, second: np.ndarray):
    """ImageNet-normalised [2, 3, H, W] batch, second image top-left and zero-padded, with its mask."""
    h, w, _ = first.shape
    values = np.zeros((2, 3, h, w), dtype=np.float32)
    mask = np.zeros((2, h, w), dtype=np.float32)
    for i, img in enumerate((first, second)):
        ih, iw, _ = img.shape
        norm = (img.astype(np.float32) / 255.0 - MEAN) / STD
        values[i, :, :ih, :iw] = norm.transpose(2, 0, 1)
        mask[i, :ih, :iw] = 1.0
    return torch.from_numpy(values), torch.from_numpy(mask)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="DETR-R50 size, written to .cache/reference-full/")
    parser.add_argument("--out", help="output folder (default: fixtures, or .cache/reference-full with --full)")
    args = parser.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = args.out or os.path.join(root, ".cache/reference-full" if args.full else "crates/model/tests/fixtures")
    os.makedirs(out, exist_ok=True)
    torch.manual_seed(0)

    first, second = fixed_images(args.full)
    Image.fromarray(first).save(os.path.join(out, "input.png"))
    values, mask = batch(first, second)
    save_file({"pixel_values": values.contiguous(), "pixel_mask": mask.contiguous()},
              os.path.join(out, "input.safetensors"))

    names = [("timm", True)] if args.full else [("timm", True), ("notimm", False)]
    for seed, (name, timm) in enumerate(names):
        model = DetrForObjectDetection(detr_config(args.full, timm)).eval()
        randomise(model, seed + 1)
        folder = os.path.join(out, name)
        model.save_pretrained(folder, safe_serialization=True)
        sd = OrderedDict((k, v.detach().clone()) for k, v in model.state_dict().items())
        torch.save({"model": official_state_dict(sd, timm)}, os.path.join(out, f"{name}.pth"))
        with torch.no_grad():
            result = model(pixel_values=values, pixel_mask=mask.long())
        save_file({"pred_logits": result.logits.contiguous(), "pred_boxes": result.pred_boxes.contiguous()},
                  os.path.join(out, f"{name}-reference.safetensors"))
        print(f"{name}: {sum(v.numel() for v in sd.values())} values, logits {tuple(result.logits.shape)}, "
              f"|logits| max {result.logits.abs().max().item():.3f}")
    with open(os.path.join(out, "README.md"), "w") as f:
        f.write("Made by scripts/make_reference_fixtures.py" + (" --full" if args.full else "") +
                " (torch 2.9.0, transformers 4.57.6, timm 1.0.22); see its docstring for the contents.\n")


if __name__ == "__main__":
    main()
