"""The exported graph (`export_graph.TractGraph`) against the training-time network
(`RefineNet`), in PyTorch: the same outputs on random weights with non-trivial BatchNorm
statistics, random images and vertices of which part project outside the image (the
zero-padding path), for every stage. `training/export.py` makes the same comparison with
onnxruntime on the written file, and `cargo test -p terrainmesh-refine` with tract.

    training/.venv/bin/python training/tests/test_export_graph.py
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from terrainmesh_train.export_graph import TractGraph  # noqa: E402
from terrainmesh_train.model import RefineNet, neighbour_table, sample_bilinear  # noqa: E402


def grid_faces(n):
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            faces += [(a, d, b), (b, d, e)]
    return torch.tensor(faces)


def main():
    torch.manual_seed(0)
    n = 32
    net = RefineNet(neighbour_table(grid_faces(n), n * n), width=16, hidden=32, stages=2)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.normal_(1, 0.2)
                m.bias.normal_(0, 0.2)
        for stage in net.stages:  # the offsets start at zero: give them weights
            stage.offset.weight.normal_(0, 0.003)
            stage.offset.bias.normal_(0, 0.01)
    net.eval()
    fast = TractGraph(net).eval()
    c = (torch.arange(n, dtype=torch.float32) + 0.5) / n - 0.5
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    worst, scale, outside = 0.0, 0.0, 0.0
    for trial in range(3):
        img = torch.rand(2, 7, 256, 256)
        z = 1.0 + 0.2 * torch.rand(2, n, n)
        # a field of view 1.3 times the camera's: the outer vertices project outside
        verts = torch.stack([1.3 * xx * z, 1.3 * yy * z, z], -1).reshape(2, -1, 3)
        cam = torch.tensor([[1.0, 1.0, 0.5, 0.5], [0.9, 1.1, 0.45, 0.55]])
        uv = verts[..., :2] / verts[..., 2:] * cam[:, None, :2] + cam[:, None, 2:]
        outside = max(outside, float(((uv < 0) | (uv > 1)).any(-1).float().mean()))
        with torch.no_grad():
            want = net(img, verts, cam)
            got = fast(img, verts, cam)
        for g, w in zip(got, want):
            worst = max(worst, float((g - w).abs().max()))
            scale = max(scale, float((w - verts).abs().max()))
    # and the masked sampling alone, exactly (same weights, same indices, same order)
    feat = torch.randn(2, 8, 16, 16)
    uv = torch.rand(2, 500, 2) * 1.6 - 0.3
    exact = float((sample_bilinear(feat, uv, arithmetic_masks=True) - sample_bilinear(feat, uv)).abs().max())
    print(f"TractGraph vs RefineNet: max |vertex difference| {worst:.2e} (largest offset {scale:.2e}, "
          f"{outside:.0%} of the vertices outside the image); masked sampling: {exact:.1e}")
    assert outside > 0.1, "the test must reach the zero padding"
    assert scale > 1e-3, "the network moves nothing: the test would prove nothing"
    assert worst < 1e-5 * max(1.0, scale)
    assert exact == 0.0


if __name__ == "__main__":
    main()
