"""The graph `training/export.py` writes: the same function as `RefineNet` (eval mode),
rewritten so that tract, the pure-Rust backend, runs it faster (issue 14,
services/refine/PROFILE.md). Training keeps the plain `RefineNet`; the exporter checks this
module against it (onnxruntime on the exported graph vs PyTorch on `RefineNet`), and the
Rust numerics test checks tract against `RefineNet`'s outputs.

The rewrites, each exact in real arithmetic (float32 results differ by rounding only):
- **bottleneck before sampling.** A stage's bottleneck is a linear map of the four levels'
  features sampled at the vertices. Bilinear sampling is linear too, so the map can be
  applied first, to each whole feature map as a 1x1 convolution with that level's columns
  of the bottleneck weight, and the `hidden`-channel results sampled and summed. The
  vertex path then gathers 32 channels per level instead of 32-256 and the 480-wide
  product per vertex disappears.
- **zero-padding masks by arithmetic.** For an integer-valued corner coordinate q on an
  axis of n pixels, clamp(q + 1, 0, 1) * clamp(n - q, 0, 1) is 1 inside and 0 outside:
  the same 0/1 as the comparisons, And and Cast of `sample_bilinear`, in fewer and
  fusable operators (`sample_bilinear(..., arithmetic_masks=True)`).
- **separable stem max-pool.** MaxPool(3, stride 2, pad 1) = a 3x1/2 pool, then a 1x3/2
  pool (a maximum over a box is the maximum of the row maxima; both pad with -inf).
"""

import torch
import torch.nn.functional as F
from torch import nn

from .model import project, sample_bilinear


class SeparableMaxPool(nn.Module):
    """MaxPool2d(3, 2, 1) as a 3x1/2 pool, then a 1x3/2 pool."""

    def forward(self, x):
        x = F.max_pool2d(x, (3, 1), (2, 1), (1, 0))
        return F.max_pool2d(x, (1, 3), (1, 2), (0, 1))


class TractGraph(nn.Module):
    """`RefineNet`'s function in tract-friendly form; shares the network's parameters."""

    def __init__(self, net):
        super().__init__()
        self.net = net
        self.stem_pool = SeparableMaxPool()

    def forward(self, image, vertices, camera):
        net = self.net
        stem = net.backbone.stem  # conv, batch norm, ReLU, max-pool
        x = self.stem_pool(stem[2](stem[1](stem[0](image))))
        fmaps = []
        for layer in net.backbone.layers:
            x = layer(x)
            fmaps.append(x)
        v = vertices
        prev = None
        out = []
        for stage in net.stages:
            uv = project(v, camera)
            pre = stage.bottleneck.bias
            start = 0
            for m in fmaps:
                c = m.shape[1]
                weight = stage.bottleneck.weight[:, start : start + c, None, None]
                pre = pre + sample_bilinear(F.conv2d(m, weight), uv, arithmetic_masks=True)
                start += c
            off, prev = stage.after_bottleneck(pre, v, prev, net.neighbours)
            v = v + off
            out.append(v)
        return out


# What the exported graph is, in the model's metadata (`terrainmesh.graph`) and manifest.
GRAPH = (
    "export_graph.TractGraph/1: bottleneck applied per level before sampling, arithmetic "
    "zero-padding masks, separable stem max-pool (same function as RefineNet)"
)
