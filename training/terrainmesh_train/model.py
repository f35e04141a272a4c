"""The refinement network: a ResNet-18-shaped backbone trained from scratch on 6 input
channels, bilinear vertex-image association on its four feature levels, and two stages of
three Mesh R-CNN graph convolutions that each predict a full 3D offset per vertex.

Everything here exports to plain ONNX operators (Conv, MaxPool, Gather, Floor, MatMul...),
so the pure-Rust tract backend runs it: the bilinear sampling is written with Gather
instead of GridSample, and the neighbour sums gather over a fixed padded neighbour table
of the grid mesh.
"""

import torch
from torch import nn


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + (x if self.down is None else self.down(x)))


class Backbone(nn.Module):
    """ResNet-18 layout ([2, 2, 2, 2] basic blocks) with widths w, 2w, 4w, 8w; returns the
    features of layer1..layer4 (strides 4, 8, 16, 32)."""

    def __init__(self, width=16, in_channels=7):
        super().__init__()
        w = width
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w, 7, 2, 3, bias=False),
            nn.BatchNorm2d(w),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        chans = [w, 2 * w, 4 * w, 8 * w]
        layers, cin = [], w
        for i, c in enumerate(chans):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(cin, c, stride), BasicBlock(c, c, 1)))
            cin = c
        self.layers = nn.ModuleList(layers)
        self.channels = chans

    def forward(self, x):
        x = self.stem(x)
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


def _inside(q, n):
    """1 where the integer-valued coordinate q is in [0, n - 1], else 0 (same dtype)."""
    return (q + 1).clamp(0, 1) * (n - q).clamp(0, 1)


def sample_bilinear(feat, uv, arithmetic_masks=False):
    """Samples `feat` [B, C, H, W] at `uv` [B, V, 2] (fractions of the image width and
    height, pixel centres at (c + 0.5) / W) bilinearly with zero padding: [B, V, C].

    `arithmetic_masks` (the exported graph, export_graph.py): the zero-padding masks as
    clamp(q + 1, 0, 1) * clamp(n - q, 0, 1) of the integer corner coordinate q instead of
    comparisons, And and Cast. Same 0/1 values, fewer and fusable operators for tract."""
    b, c, h, w = feat.shape
    x = uv[..., 0] * w - 0.5
    y = uv[..., 1] * h - 0.5
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = x - x0
    fy = y - y0
    flat = feat.flatten(2).transpose(1, 2).reshape(b * h * w, c)
    base = (torch.arange(b, device=feat.device) * (h * w)).view(b, 1)
    if arithmetic_masks:
        mx = (_inside(x0, w), _inside(x0 + 1, w))
        my = (_inside(y0, h), _inside(y0 + 1, h))
    out = 0.0
    for dx, dy, wt in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        xi = x0 + dx
        yi = y0 + dy
        idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).long() + base
        if arithmetic_masks:
            out = out + flat[idx] * (wt * (mx[dx] * my[dy])).unsqueeze(-1)
        else:
            inside = (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
            out = out + flat[idx] * (wt * inside.to(wt.dtype)).unsqueeze(-1)
    return out


def project(v, camera):
    """Camera-frame vertices [B, V, 3] to normalized image coordinates [B, V, 2] with
    camera [B, 4] = [fx/W, fy/H, cx/W, cy/H] (scale-free, so normalized meshes work)."""
    z = v[..., 2].clamp(min=1e-3)
    u = camera[:, 0:1] * v[..., 0] / z + camera[:, 2:3]
    vv = camera[:, 1:2] * v[..., 1] / z + camera[:, 3:4]
    return torch.stack([u, vv], dim=-1)


class GraphConv(nn.Module):
    """out_i = W0 x_i + W1 sum_{j in N(i)} x_j (Mesh R-CNN, no normalization)."""

    def __init__(self, cin, cout):
        super().__init__()
        self.w0 = nn.Linear(cin, cout)
        self.w1 = nn.Linear(cin, cout, bias=False)

    def forward(self, x, neighbours):
        pad = torch.zeros_like(x[:, :1])
        xp = torch.cat([x, pad], dim=1)
        nsum = xp[:, neighbours].sum(dim=2)
        return self.w0(x) + self.w1(nsum)


class RefineStage(nn.Module):
    def __init__(self, feat_dim, hidden=32, prev_dim=0):
        super().__init__()
        self.bottleneck = nn.Linear(feat_dim, hidden)
        self.gconvs = nn.ModuleList(
            [
                GraphConv(hidden + 3 + prev_dim, hidden),
                GraphConv(hidden + 3, hidden),
                GraphConv(hidden + 3, hidden),
            ]
        )
        self.offset = nn.Linear(hidden + 3, 3)
        nn.init.zeros_(self.offset.weight)
        nn.init.zeros_(self.offset.bias)

    def forward(self, feats, pos, prev, neighbours):
        return self.after_bottleneck(self.bottleneck(feats), pos, prev, neighbours)

    def after_bottleneck(self, pre, pos, prev, neighbours):
        """Everything after the bottleneck's linear map (`pre` [B, V, hidden], before its
        ReLU): the export's graph (export_graph.py) computes `pre` another way."""
        h = torch.relu(pre)
        x = torch.cat([h, pos] + ([prev] if prev is not None else []), dim=-1)
        for g in self.gconvs:
            h = torch.relu(g(x, neighbours))
            x = torch.cat([h, pos], dim=-1)
        return self.offset(x), h


class RefineNet(nn.Module):
    """Inputs: image [B, 6, S, S], vertices [B, V, 3] (init mesh, camera frame, in units of
    the keyframe's depth scale, the median sparse depth), camera [B, 4]. Returns the
    vertices after each stage in the same units. Nothing in the network knows metres, so
    a keyframe seen from twice as high gets twice the offsets (contract
    `terrainmesh-refine/3`)."""

    def __init__(self, neighbours, width=16, hidden=32, stages=2):
        super().__init__()
        self.backbone = Backbone(width)
        feat_dim = sum(self.backbone.channels)
        self.stages = nn.ModuleList(
            [RefineStage(feat_dim, hidden, 0 if i == 0 else hidden) for i in range(stages)]
        )
        self.register_buffer("neighbours", neighbours.long(), persistent=True)

    def forward(self, image, vertices, camera):
        fmaps = self.backbone(image)
        v = vertices
        prev = None
        out = []
        for stage in self.stages:
            uv = project(v, camera)
            f = torch.cat([sample_bilinear(m, uv) for m in fmaps], dim=-1)
            off, prev = stage(f, v, prev, self.neighbours)
            v = v + off
            out.append(v)
        return out


def neighbour_table(faces, nverts):
    """Padded neighbour indices [V, K] of a triangle mesh; the pad index is `nverts`."""
    nbrs = [set() for _ in range(nverts)]
    for a, b, c in faces.tolist():
        for i, j in ((a, b), (b, c), (c, a)):
            nbrs[i].add(j)
            nbrs[j].add(i)
    k = max(len(s) for s in nbrs)
    table = torch.full((nverts, k), nverts, dtype=torch.long)
    for i, s in enumerate(nbrs):
        s = sorted(s)
        table[i, : len(s)] = torch.tensor(s, dtype=torch.long)
    return table
