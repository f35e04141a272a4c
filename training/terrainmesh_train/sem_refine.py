"""Sem Refine: the paper's joint geometric-semantic stage (section V-C; REFERENCE.md
"hybrid" stage) over a refined mesh, packaged with the 2D segmenter in one ONNX model
(contract `terrainmesh-segment/2`).

Per vertex:
- **semantic association**: the segmenter's 2D class logits and four of its feature maps
  (decoder at stride 4, encoder at 8, 16, 32) sampled bilinearly at the vertex's
  projection, edge-clamped like the Rust `ClassLogits::logits_at`;
- a bottleneck Linear(features -> 32) + ReLU, then three **semantic graph convolutions**
  (Mesh R-CNN form, as in the geometry stages) over [features, vertex position, sampled
  logits];
- two zero-initialized heads: a 3D vertex offset (units of the keyframe's depth scale)
  and 5 class-logit corrections added to the sampled logits.

Choices where we differ from the authors (docs/RESULTS.md, "Semantics"): the stage reads the
segmenter's features, not the refinement backbone's (that backbone was trained on
class-textured colours, so its features carry a colour code that real images do not
have; the segmenter was trained with those areas recoloured), and the class head is
residual on the sampled logits, so the untrained stage is exactly Geo Refine.

Only ops tract runs (the `sample_bilinear` Gather form of `model.py`, MatMul, Add, Relu).
"""

import torch
from torch import nn

from .model import GraphConv, project, sample_bilinear
from .segmenter import Segmenter

N_CLASSES = 5


def sample_clamped(feat, uv):
    """`sample_bilinear` with the coordinates clamped to the outermost pixel centres:
    border values outside the map (what the Rust `ClassLogits::logits_at` does)."""
    h, w = feat.shape[-2:]
    u = uv[..., 0].clamp(0.5 / w, 1 - 0.5 / w)
    v = uv[..., 1].clamp(0.5 / h, 1 - 0.5 / h)
    return sample_bilinear(feat, torch.stack([u, v], dim=-1), arithmetic_masks=True)


def feature_dims(width):
    return 2 * width + 4 * width + 8 * width + 8 * width


class SemRefineStage(nn.Module):
    def __init__(self, feat_dim, hidden=32):
        super().__init__()
        self.bottleneck = nn.Linear(feat_dim, hidden)
        extra = 3 + N_CLASSES
        self.gconvs = nn.ModuleList(
            [GraphConv(hidden + extra, hidden) for _ in range(3)]
        )
        self.offset = nn.Linear(hidden + extra, 3)
        self.logits = nn.Linear(hidden + extra, N_CLASSES)
        for head in (self.offset, self.logits):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def forward(self, feats, pos, sampled_logits, neighbours):
        h = torch.relu(self.bottleneck(feats))
        x = torch.cat([h, pos, sampled_logits], dim=-1)
        for g in self.gconvs:
            h = torch.relu(g(x, neighbours))
            x = torch.cat([h, pos, sampled_logits], dim=-1)
        return self.offset(x), sampled_logits + self.logits(x)


class SemRefineNet(nn.Module):
    """Inputs: image [B, 7, S, S] (contract terrainmesh-refine/3), vertices [B, V, 3] (the
    refined mesh, camera frame, units of the depth scale), camera [B, 4]. Returns the 2D
    logits [B, 5, S/4, S/4], the vertices' class logits [B, V, 5], the sampled 2D logits
    (Geo Refine) [B, V, 5] and the vertex offsets [B, V, 3]."""

    def __init__(self, segmenter: Segmenter, neighbours, width, hidden=32):
        super().__init__()
        self.segmenter = segmenter
        self.stage = SemRefineStage(feature_dims(width), hidden)
        self.register_buffer("neighbours", neighbours.long(), persistent=True)

    def forward_parts(self, image, vertices, camera, with_grad_segmenter=False):
        if with_grad_segmenter:
            logits2d, fmaps = self.segmenter.features(image)
        else:
            with torch.no_grad():
                logits2d, fmaps = self.segmenter.features(image)
        uv = project(vertices, camera)
        sampled = sample_clamped(logits2d, uv)
        feats = torch.cat([sample_clamped(m, uv) for m in fmaps], dim=-1)
        offsets, vlogits = self.stage(feats, vertices, sampled, self.neighbours)
        return logits2d, vlogits, sampled, offsets

    def forward(self, image, vertices, camera):
        logits2d, vlogits, _, offsets = self.forward_parts(image, vertices, camera, True)
        return logits2d, vlogits, offsets


def dice_loss(probs_img, labels, mask, weights):
    """Weighted Dice over softmax class scores (paper eq. 15, REFERENCE.md class weights
    [0, 1, 2, 3, 3]) on rendered probability images [B, H, W, 5] against label images
    [B, H, W] over `mask` (drawn pixels with a known class), pooled over the batch:
    sum_c w_c (1 - dice_c) / sum_c w_c with dice_c = (2 I + 1) / (P + G + 1)."""
    m = mask.unsqueeze(-1).to(probs_img.dtype)
    onehot = torch.nn.functional.one_hot(labels.clamp(0, N_CLASSES - 1), N_CLASSES).to(probs_img.dtype)
    p = probs_img * m
    g = onehot * m
    inter = (p * g).sum((0, 1, 2))
    dice = (2 * inter + 1) / (p.sum((0, 1, 2)) + g.sum((0, 1, 2)) + 1)
    w = weights.to(probs_img.dtype)
    return ((1 - dice) * w).sum() / w.sum(), dice


def logit_laplacian(logits, neighbours):
    """Mean norm of each vertex's class logits minus its neighbours' mean (paper eq. 15's
    semantic smoothness term), logit units."""
    pad = torch.zeros_like(logits[:, :1])
    lp = torch.cat([logits, pad], dim=1)
    nb = lp[:, neighbours]
    real = (neighbours < logits.shape[1]).to(logits.dtype)
    mean = (nb * real.unsqueeze(-1)).sum(2) / real.sum(1).clamp(min=1).view(1, -1, 1)
    return (logits - mean).norm(dim=-1).mean()
