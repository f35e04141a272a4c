"""The PyTorch differentiable renderer against the Rust rasterizer, and its gradients
against finite differences. Needs an export folder (training/make_data.sh):

    training/.venv/bin/python training/tests/test_render.py
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from terrainmesh_train.data import ExportSet  # noqa: E402
from terrainmesh_train.render import render_attributes, render_depth  # noqa: E402


def main():
    ds = ExportSet(Path("training/data/val"), 128)
    img, verts, cam, _ = ds.batch(range(4))
    # The export's channel 3 is the Rust rasterizer's 512 x 512 depth, 2 x 2 averaged, in
    # units of the sample's depth scale, like the vertices (contract terrainmesh-refine/3).
    full, drawn = render_depth(verts, ds.faces, cam, 512, 512, window=24)
    mine = full.view(4, 256, 2, 256, 2).mean((2, 4))
    rust = img[:, 3]
    err = (mine - rust).abs().max().item()
    print(f"max |PyTorch - Rust| rendered depth: {err:.2e} of the depth scale, drawn {drawn.float().mean():.3f}")
    assert err < 1e-5
    # Attributes are interpolated perspective-correctly: a vertex's own depth z, rendered
    # as an attribute, is the rendered depth (a property, independent of the depth path's code).
    attr, drawn_a = render_attributes(verts, ds.faces, cam, verts[..., 2:3], 512, 512, window=24)
    attr_err = (attr[..., 0] - full).abs().max().item()
    print(f"max |rendered z attribute - rendered depth|: {attr_err:.2e}")
    assert torch.equal(drawn_a, drawn) and attr_err < 1e-4
    # Gradient of the mean depth w.r.t. one vertex's z, against a central difference.
    v = verts[:1].double().clone().requires_grad_(True)
    c = cam[:1].double()
    d, m = render_depth(v, ds.faces, c, 64, 64)
    d[m].sum().backward()
    k = 500
    eps = 1e-3
    vp, vm = v.detach().clone(), v.detach().clone()
    vp[0, k, 2] += eps
    vm[0, k, 2] -= eps
    dp, mp = render_depth(vp, ds.faces, c, 64, 64)
    dm, mm = render_depth(vm, ds.faces, c, 64, 64)
    fd = (dp[mp].sum() - dm[mm].sum()).item() / (2 * eps)
    g = v.grad[0, k, 2].item()
    print(f"d(sum depth)/dz_{k}: autograd {g:.5f}, finite difference {fd:.5f}")
    assert abs(g - fd) <= 1e-3 * max(1.0, abs(fd))


if __name__ == "__main__":
    main()
