"""PyTorch side of the training-step benchmark: Hugging Face DETR (random weights, timm-free ResNet) at the
`r50` preset or at the `tiny` preset's architecture (bottleneck ResNet stem 16, widths 8/16/32/64 x4, one
block a stage, d 64, 8 heads, 2+2 layers, ffn 128, 20 queries),
one training step = forward + DETR's Hungarian loss with auxiliary losses + backward + clip-norm 0.1 + AdamW,
on the same batch shape as `cargo run --release -p detr-pose-train --example bench_step -- r50 B H W`.
Prints figures; asserts nothing. Run in .venv-ref (scripts/requirements-ref.txt).

    .venv-ref/bin/python scripts/bench_train_step.py [r50|lite|tiny] [batch] [height] [width] [steps]
"""
import math
import statistics
import sys
import time

import torch
from transformers import DetrConfig, DetrForObjectDetection, ResNetConfig

torch.set_num_threads(2)
torch.manual_seed(0)
preset = sys.argv[1] if len(sys.argv) > 1 else "r50"
batch = int(sys.argv[2]) if len(sys.argv) > 2 else 2
height = int(sys.argv[3]) if len(sys.argv) > 3 else 800
width = int(sys.argv[4]) if len(sys.argv) > 4 else 1066
steps = int(sys.argv[5]) if len(sys.argv) > 5 else 4

if preset == "lite":
    # The `lite` preset: timm's tf_efficientnet_lite0 (random weights, frozen batch norm as Hugging Face
    # DETR makes every timm backbone), d 128, 8 heads, 3+3 layers, ffn 512, 64 queries.
    config = DetrConfig(use_timm_backbone=True, use_pretrained_backbone=False, backbone="tf_efficientnet_lite0",
                        num_labels=4, auxiliary_loss=True, d_model=128, encoder_layers=3, decoder_layers=3,
                        encoder_ffn_dim=512, decoder_ffn_dim=512, encoder_attention_heads=8,
                        decoder_attention_heads=8, num_queries=64)
elif preset == "tiny":
    backbone = ResNetConfig(embedding_size=16, hidden_sizes=[32, 64, 128, 256], depths=[1, 1, 1, 1],
                            layer_type="bottleneck", out_features=["stage4"])
    config = DetrConfig(use_timm_backbone=False, use_pretrained_backbone=False, backbone=None,
                        backbone_config=backbone, num_labels=4, auxiliary_loss=True, d_model=64,
                        encoder_layers=2, decoder_layers=2, encoder_ffn_dim=128, decoder_ffn_dim=128,
                        encoder_attention_heads=8, decoder_attention_heads=8, num_queries=20)
else:
    config = DetrConfig(use_timm_backbone=False, use_pretrained_backbone=False, num_labels=4,
                        auxiliary_loss=True, backbone="resnet50", backbone_config=None)
model = DetrForObjectDetection(config)
model.train()
optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
pixels = torch.randn(batch, 3, height, width)
mask = torch.ones(batch, height, width, dtype=torch.long)
labels = []
for b in range(batch):
    n = 10
    f = torch.tensor([(k + b) / n for k in range(n)])
    boxes = torch.stack([0.1 + 0.8 * f, torch.full((n,), 0.5), torch.full((n,), 0.1), torch.full((n,), 0.2)], 1)
    labels.append({"class_labels": torch.tensor([1 + k % 2 for k in range(n)]), "boxes": boxes})

print(f"device cpu ({torch.get_num_threads()} threads); HF DETR {preset}; batch {batch} at {height}x{width}")
times = []
for i in range(steps):
    started = time.perf_counter()
    out = model(pixel_values=pixels, pixel_mask=mask, labels=labels)
    optimizer.zero_grad()
    out.loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
    optimizer.step()
    seconds = time.perf_counter() - started
    print(f"step {i}: {seconds:.3f} s, loss {out.loss.item():.4f}")
    if i > 0:
        times.append(seconds)
median = statistics.median(times) if times else math.nan
print(f"RESULT pytorch {preset} train step median {median:.3f} s ({median / batch:.3f} s per image)")
