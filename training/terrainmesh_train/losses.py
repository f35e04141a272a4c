"""The losses of paper eq. 15 (geometric part) with the weights of its Implementation
Details: depth l2 (L1 over pixels with ground truth, through the differentiable
renderer), Chamfer l3 (squared distances, area-weighted samples of the predicted mesh
against samples of the ground-truth surface), uniform Laplacian smoothing and edge
length."""

import torch

from .render import render_depth

WEIGHTS = {"depth": 5.0, "chamfer": 1.0, "laplacian": 0.5, "edge": 0.01}


def depth_l1(verts, faces, camera, gt_depth):
    """Mean |rendered - ground truth| over pixels where both exist, per batch element
    averaged, metres; also returns the per-element values."""
    h, w = gt_depth.shape[-2:]
    pred, drawn = render_depth(verts, faces, camera, h, w)
    valid = drawn & (gt_depth > 0)
    diff = (pred - gt_depth).abs() * valid
    per = diff.flatten(1).sum(1) / valid.flatten(1).sum(1).clamp(min=1)
    return per.mean(), per


def sample_mesh(verts, faces, count, generator=None):
    """`count` points per mesh, faces chosen by area, uniform inside: [B, count, 3]."""
    tri = verts[:, faces]  # [B, F, 3, 3]
    e1 = tri[:, :, 1] - tri[:, :, 0]
    e2 = tri[:, :, 2] - tri[:, :, 0]
    area = torch.linalg.cross(e1, e2).norm(dim=-1) * 0.5
    idx = torch.multinomial(area.detach() + 1e-12, count, replacement=True, generator=generator)
    b = verts.shape[0]
    r1 = torch.rand(b, count, 1, generator=generator, device=verts.device).sqrt()
    r2 = torch.rand(b, count, 1, generator=generator, device=verts.device)
    t = torch.gather(tri, 1, idx.view(b, count, 1, 1).expand(b, count, 3, 3))
    return (1 - r1) * t[:, :, 0] + r1 * (1 - r2) * t[:, :, 1] + r1 * r2 * t[:, :, 2]


def chamfer(pred_pts, gt_pts, gt_mask):
    """Squared-distance Chamfer: mean over predicted points of the nearest ground-truth
    point plus mean over (masked) ground-truth points of the nearest predicted point, m^2."""
    d = torch.cdist(pred_pts, gt_pts).pow(2)  # [B, P, G]
    big = torch.finfo(d.dtype).max / 4
    d_masked = torch.where(gt_mask.unsqueeze(1), d, torch.full_like(d, big))
    p2g = d_masked.min(dim=2).values.mean(dim=1)
    g2p = d.min(dim=1).values
    g2p = (g2p * gt_mask).sum(1) / gt_mask.sum(1).clamp(min=1)
    per = p2g + g2p
    return per.mean(), per


def laplacian(verts, neighbours):
    """Mean norm of v_i - mean of its neighbours (uniform Laplacian), metres."""
    pad = torch.zeros_like(verts[:, :1])
    vp = torch.cat([verts, pad], dim=1)
    nb = vp[:, neighbours]  # [B, V, K, 3]
    real = (neighbours < verts.shape[1]).to(verts.dtype)  # [V, K]
    mean = (nb * real.unsqueeze(-1)).sum(2) / real.sum(1).clamp(min=1).view(1, -1, 1)
    return (verts - mean).norm(dim=-1).mean()


def edge_length(verts, edges):
    """Mean squared edge length, m^2."""
    d = verts[:, edges[:, 0]] - verts[:, edges[:, 1]]
    return d.pow(2).sum(-1).mean()


def backproject(depth, camera):
    """Ground-truth points [B, H*W, 3] and their validity [B, H*W] from depth images."""
    b, h, w = depth.shape
    dev = depth.device
    cols = (torch.arange(w, device=dev, dtype=depth.dtype) + 0.5) / w
    rows = (torch.arange(h, device=dev, dtype=depth.dtype) + 0.5) / h
    vv, uu = torch.meshgrid(rows, cols, indexing="ij")
    fx, fy, cx, cy = (camera[:, i].view(b, 1, 1) for i in range(4))
    x = (uu - cx) / fx * depth
    y = (vv - cy) / fy * depth
    pts = torch.stack([x, y, depth], dim=-1).view(b, h * w, 3)
    return pts, (depth > 0).view(b, h * w)


def sample_ground_truth(depth, camera, samples, generator=None):
    """`samples` back-projected ground-truth pixels per image (drawn among the valid
    ones, with replacement) and their validity: [B, samples, 3], [B, samples]."""
    pts, mask = backproject(depth, camera)
    pick = torch.multinomial(mask.float() + 1e-9, samples, replacement=True, generator=generator)
    return torch.gather(pts, 1, pick.unsqueeze(-1).expand(-1, -1, 3)), torch.gather(mask, 1, pick)
