"""PyTorch side of the training-step benchmark: Hugging Face DETR (random weights, timm-free ResNet) at the
`r50` preset or at the `tiny` preset's architecture (bottleneck ResNet stem 16, widths 8/16/32/64 x4, one
block a stage, d 64, 8 heads, 2+2 layers, ffn 128, 20 queries),
one training step = forward + DETR's Hungarian loss with auxiliary losses + backward + clip-norm 0.1 + AdamW,
on the same batch shape as `cargo run --release -p detr-pose-train --example bench_step -- r50 B H W`.
Prints figures; asserts nothing. Run in .venv-ref (scripts/requirements-ref.txt).

    .venv-ref/bin/python scripts/bench_train_step.py [r50|lite|lite-detr|tiny] [batch] [height] [width] [steps]
    PROFILE=1 .venv-ref/bin/python scripts/bench_train_step.py lite 4 320 427 5

`lite` and `lite-detr` are one model here, DETR's layout on EfficientNet-Lite0 (stride-32 tokens,
learnt queries): bench_step's `lite-detr`. bench_step's `lite` is the project's layout (stride-16
tokens, query selection, the rotation head on the object's pixels), which does more work a step.

With PROFILE=1 the steps after the first run under torch.profiler, and the script prints where the
step's time went: each ATen op's self time on the calling thread, grouped (convolutions, matrix
products, elementwise, reductions, copies and allocation, the optimizer, the rest), the share of the
step outside any op (Python, the Hungarian matcher's SciPy, the autograd engine), and the top ops.
The figures for docs/benchmarks.md's breakdown beside Flex's `perf` profile.
"""
import math
import os
import re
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

if preset in ("lite", "lite-detr"):
    # The `lite` preset in DETR's own layout (bench_step's `lite-detr`; its `lite` is the project's
    # layout, stride-16 tokens, query selection and the rotation head on pixels, which this model does
    # not have): timm's tf_efficientnet_lite0 (random weights, frozen batch norm as Hugging Face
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


def trained_backbone_parameter(name):
    """Whether the project trains this backbone parameter (crates/train/src/optim.rs, `freeze_untrained`):
    DETR's `train_backbone` rule, every ResNet stage but the stem and the first (HF names `stages.1..3`),
    EfficientNet-Lite's blocks past stride 4 (timm's `blocks.2` on; the stem and `blocks.0`, `blocks.1`
    frozen). Hugging Face's own rule (transformers 4.57, modeling_detr.py `DetrConvEncoder`) looks for
    `stage.1` in names that read `stages.1`, so it freezes the whole ResNet, and it freezes nothing of a
    timm EfficientNet; either would time a different step from the project's."""
    if preset in ("lite", "lite-detr"):
        return re.match(r"blocks\.[2-9]", name) is not None
    return re.match(r"encoder\.stages\.[1-3]\.", name) is not None


backbone_model = model.model.backbone.conv_encoder.model
for name, parameter in backbone_model.named_parameters():
    parameter.requires_grad_(trained_backbone_parameter(name))
trained = sum(p.numel() for p in backbone_model.parameters() if p.requires_grad)
everything = sum(p.numel() for p in backbone_model.parameters())
optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
pixels = torch.randn(batch, 3, height, width)
mask = torch.ones(batch, height, width, dtype=torch.long)
labels = []
for b in range(batch):
    n = 10
    f = torch.tensor([(k + b) / n for k in range(n)])
    boxes = torch.stack([0.1 + 0.8 * f, torch.full((n,), 0.5), torch.full((n,), 0.1), torch.full((n,), 0.2)], 1)
    labels.append({"class_labels": torch.tensor([1 + k % 2 for k in range(n)]), "boxes": boxes})

print(f"device cpu ({torch.get_num_threads()} threads); HF DETR {preset}; batch {batch} at {height}x{width}; "
      f"backbone parameters trained {trained} of {everything}")
profile = os.environ.get("PROFILE") == "1"
profiler = None
# (group, pattern over the op name); the first that matches names the group
GROUPS = [
    ("convolution (forward and backward)", r"conv|mkldnn_convolution|slow_conv|thnn_conv"),
    ("matrix products (linear, attention)", r"addmm|\bmm\b|aten::mm|bmm|matmul|linear|baddbmm"),
    ("optimizer and clipping", r"_foreach|adamw|lerp|clip_grad|linalg_vector_norm|^norm$"),
    ("softmax, reductions", r"softmax|^sum$|^mean$|^(max|min|amax|amin|argmax|argmin)$|topk|cumsum|^prod$|^var|^std"),
    ("copies, layout, allocation", r"copy|contiguous|clone|empty|zeros|ones|fill|cat|stack|index|gather|"
                                    r"scatter|select|slice|view|reshape|permute|transpose|expand|"
                                    r"pad|narrow|split|chunk|unbind|as_strided|_to_copy|^to$|resize|"
                                    r"masked|where|nonzero|repeat|flip|^t$"),
    ("elementwise (activations, arithmetic, dropout, batch norm)", r"add|sub|mul|div|relu|hardtanh|clamp|"
                                    r"sigmoid|exp|log|sqrt|pow|neg|abs|dropout|bernoulli|rand|"
                                    r"batch_norm|layer_norm|native_layer_norm|gelu|threshold|sign|"
                                    r"^(ge|gt|le|lt|eq|ne)$|rsub|reciprocal|tanh|erf|atan|cos|sin"),
]


def group_of(name):
    short = name.removeprefix("aten::")
    for group, pattern in GROUPS:
        if re.search(pattern, short):
            return group
    return "other ops"


times = []
for i in range(steps):
    if profile and i == 1:
        profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
        profiler.__enter__()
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
if profiler is not None:
    profiler.__exit__(None, None, None)
    wall_us = sum(times) * 1e6
    events = [e for e in profiler.key_averages() if e.key.startswith("aten::")]
    by_group = {}
    for e in events:
        group = group_of(e.key)
        by_group[group] = by_group.get(group, 0.0) + e.self_cpu_time_total
    in_ops = sum(by_group.values())
    print(f"PROFILE {len(times)} steps, {wall_us / 1e6:.3f} s of wall time; self time of ATen ops on the "
          f"calling thread {in_ops / 1e6:.3f} s")
    for group, us in sorted(by_group.items(), key=lambda kv: -kv[1]):
        print(f"PROFILE {us / wall_us * 100:5.1f} %  {group}")
    print(f"PROFILE {max(wall_us - in_ops, 0.0) / wall_us * 100:5.1f} %  outside ATen ops (Python, the matcher's "
          f"SciPy, the autograd engine, the profiler)")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:15]:
        print(f"PROFILE top {e.self_cpu_time_total / wall_us * 100:5.1f} %  {e.key} ({e.count // len(times)} "
              f"calls a step) [{group_of(e.key)}]")
