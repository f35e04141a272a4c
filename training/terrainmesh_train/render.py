"""A differentiable depth renderer for triangle meshes in plain PyTorch (PyTorch3D cannot
be installed here).

Like PyTorch3D's hard rasterizer (blur radius 0): which face is visible at each pixel is
decided without gradients (a z-buffer over candidate pixels in a window around each
face's bounding box), then the visible face's perspective-correct depth at the pixel
centre is recomputed with gradients flowing to its three vertices. Same conventions as
the Rust rasterizer: pixel centres at (c + 0.5, r + 0.5), 1/z interpolated linearly in
screen space, near plane 1e-3 m.
"""

import torch

NEAR_M = 1e-3


def _screen(verts, camera, h, w):
    z = verts[..., 2]
    zc = z.clamp(min=NEAR_M)
    px = (camera[:, 0:1] * verts[..., 0] / zc + camera[:, 2:3]) * w
    py = (camera[:, 1:2] * verts[..., 1] / zc + camera[:, 3:4]) * h
    return px, py, z


def _bary(x, y, tx, ty):
    """Screen-space barycentrics of points (x, y) [..] in triangles tx, ty [.., 3]."""
    x0, x1, x2 = tx.unbind(-1)
    y0, y1, y2 = ty.unbind(-1)
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    w0 = (x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)
    w1 = (x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)
    w2 = (x0 - x) * (y1 - y) - (x1 - x) * (y0 - y)
    safe = torch.where(area.abs() > 1e-12, area, torch.ones_like(area))
    return w0 / safe, w1 / safe, w2 / safe, area


def _visible(verts, faces, camera, h, w, window):
    """The hard rasterizer's visibility pass (no gradients): for every drawn pixel its
    flat index, batch, row, column and visible face, plus the screen coordinates of all
    vertices (with gradients)."""
    b = verts.shape[0]
    f = faces.shape[0]
    px, py, z = _screen(verts, camera, h, w)
    with torch.no_grad():
        tx, ty, tz = px[:, faces], py[:, faces], z[:, faces]  # [B, F, 3]
        c0 = torch.ceil(tx.min(-1).values - 0.5)
        r0 = torch.ceil(ty.min(-1).values - 0.5)
        d = torch.arange(window, device=verts.device, dtype=verts.dtype)
        dc, dr = torch.meshgrid(d, d, indexing="xy")
        cc = c0.unsqueeze(-1) + dc.reshape(-1)  # [B, F, K]
        rr = r0.unsqueeze(-1) + dr.reshape(-1)
        b0, b1, b2, area = _bary(cc + 0.5, rr + 0.5, tx.unsqueeze(2), ty.unsqueeze(2))
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        inside &= (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        inside &= (area.abs() > 1e-12) & (tz.min(-1).values > NEAR_M).unsqueeze(-1)
        tzc = tz.clamp(min=NEAR_M).unsqueeze(2)
        inv = b0 / tzc[..., 0] + b1 / tzc[..., 1] + b2 / tzc[..., 2]
        depth = 1.0 / inv.clamp(min=1e-12)
        bidx = torch.arange(b, device=verts.device).view(b, 1, 1).expand_as(cc)
        pix = (bidx * (h * w) + rr.clamp(0, h - 1).long() * w + cc.clamp(0, w - 1).long())
        fidx = torch.arange(f, device=verts.device).view(1, f, 1).expand_as(cc)
        pix, depth, fidx = pix[inside], depth[inside], fidx[inside]
        zbuf = torch.full((b * h * w,), float("inf"), device=verts.device, dtype=verts.dtype)
        zbuf.scatter_reduce_(0, pix, depth, reduce="amin")
        win = depth <= zbuf[pix]
        face_buf = torch.full((b * h * w,), -1, device=verts.device, dtype=torch.long)
        face_buf.scatter_reduce_(0, pix[win], fidx[win], reduce="amax")
        drawn = face_buf >= 0
        pixels = drawn.nonzero(as_tuple=True)[0]
        face = face_buf[pixels]
        pb = pixels // (h * w)
        pr = (pixels % (h * w)) // w
        pc = pixels % w
    return pixels, pb, pr, pc, face, drawn, px, py, z


def _weights(faces, pixels, pb, pr, pc, face, px, py, z, dtype):
    """Differentiable re-evaluation at the visible faces: the three vertices of each drawn
    pixel's face, their screen-space barycentrics divided by depth, and 1/z there."""
    vid = faces[face]  # [P, 3]
    fx = px[pb.unsqueeze(1), vid]
    fy = py[pb.unsqueeze(1), vid]
    fz = z[pb.unsqueeze(1), vid].clamp(min=NEAR_M)
    w0, w1, w2, _ = _bary(pc.to(dtype) + 0.5, pr.to(dtype) + 0.5, fx, fy)
    q = torch.stack([w0 / fz[:, 0], w1 / fz[:, 1], w2 / fz[:, 2]], dim=1)  # [P, 3]
    return vid, q, q.sum(1)


def render_depth(verts, faces, camera, h, w, window=8):
    """Depth images [B, H, W] (metres, 0 where nothing is drawn) and the mask of drawn
    pixels, differentiable in `verts` [B, V, 3] (camera frame, metres).

    `faces` [F, 3] long; `camera` [B, 4] = [fx/W, fy/H, cx/W, cy/H]; a face covers at
    most `window` x `window` pixels from its bounding box's first pixel (faces larger
    than that are drawn partially)."""
    b = verts.shape[0]
    pixels, pb, pr, pc, face, drawn, px, py, z = _visible(verts, faces, camera, h, w, window)
    _, _, inv = _weights(faces, pixels, pb, pr, pc, face, px, py, z, verts.dtype)
    d_vis = 1.0 / inv.clamp(min=1e-12)
    out = torch.zeros(b * h * w, device=verts.device, dtype=verts.dtype)
    out = out.index_put((pixels,), d_vis)
    return out.view(b, h, w), drawn.view(b, h, w)


def render_attributes(verts, faces, camera, attributes, h, w, window=8):
    """Per-vertex `attributes` [B, V, C] interpolated perspective-correctly over the
    visible faces: [B, H, W, C] (0 where nothing is drawn) and the drawn mask; the same
    visibility as `render_depth`, differentiable in the attributes (and the vertices).
    The Dice loss renders the class probabilities with it."""
    b, _, c = attributes.shape
    pixels, pb, pr, pc, face, drawn, px, py, z = _visible(verts, faces, camera, h, w, window)
    vid, q, inv = _weights(faces, pixels, pb, pr, pc, face, px, py, z, verts.dtype)
    a = attributes[pb.unsqueeze(1), vid]  # [P, 3, C]
    vals = (a * q.unsqueeze(-1)).sum(1) / inv.clamp(min=1e-12).unsqueeze(-1)
    out = torch.zeros(b * h * w, c, device=verts.device, dtype=attributes.dtype)
    out = out.index_put((pixels,), vals)
    return out.view(b, h, w, c), drawn.view(b, h, w)
