"""Properties of the Sem Refine pieces (no data needed):

    training/.venv/bin/python training/tests/test_sem_refine.py

- an untrained stage (zero-initialized heads) is exactly Geo Refine: vertex logits = the
  2D logits sampled at the vertices, offsets = 0;
- `sample_clamped` is the Rust `ClassLogits::logits_at` convention (edge values outside
  the cell centres), checked against a direct formula;
- the weighted Dice is 0 for a perfect one-hot prediction, follows its formula for a
  uniform one, and ignores masked pixels and class 0 (weight 0);
- the logit Laplacian is 0 for logits that are the same on every vertex.
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from terrainmesh_train.model import neighbour_table  # noqa: E402
from terrainmesh_train.segmenter import Segmenter  # noqa: E402
from terrainmesh_train.sem_refine import (  # noqa: E402
    SemRefineNet,
    dice_loss,
    logit_laplacian,
    sample_clamped,
)


def grid_faces(n):
    f = []
    for r in range(n - 1):
        for c in range(n - 1):
            k = r * n + c
            f += [[k, k + 1, k + n], [k + 1, k + n + 1, k + n]]
    return torch.tensor(f)


def main():
    torch.manual_seed(0)
    n = 8
    nbrs = neighbour_table(grid_faces(n), n * n)
    net = SemRefineNet(Segmenter(8, 1), nbrs, 8).eval()
    image = torch.rand(1, 7, 64, 64)
    lin = torch.linspace(-0.3, 0.3, n)
    yy, xx = torch.meshgrid(lin, lin, indexing="ij")
    verts = torch.stack([xx.flatten(), yy.flatten(), torch.ones(n * n) * 1.5], -1)[None]
    cam = torch.tensor([[1.0, 1.0, 0.5, 0.5]])
    with torch.no_grad():
        logits2d, vlogits, sampled, off = net.forward_parts(image, verts, cam)
    assert torch.equal(vlogits, sampled) and off.abs().max() == 0, "untrained stage is not Geo Refine"
    print("untrained stage = Geo Refine: ok")

    # sample_clamped against the Rust formula: f = clamp(t * s - 0.5, 0, s - 1), bilinear.
    feat = torch.randn(1, 3, 5, 4)
    uv = torch.tensor([[[-0.2, 0.5], [0.1, 0.95], [0.6, 0.3], [1.3, -0.1]]])
    got = sample_clamped(feat, uv)[0]
    for i, (u, v) in enumerate(uv[0].tolist()):
        fx = min(max(u * 4 - 0.5, 0.0), 3.0)
        fy = min(max(v * 5 - 0.5, 0.0), 4.0)
        x0, y0 = int(fx), int(fy)
        x1, y1 = min(x0 + 1, 3), min(y0 + 1, 4)
        ax, ay = fx - x0, fy - y0
        want = ((1 - ax) * (1 - ay) * feat[0, :, y0, x0] + ax * (1 - ay) * feat[0, :, y0, x1]
                + (1 - ax) * ay * feat[0, :, y1, x0] + ax * ay * feat[0, :, y1, x1])
        assert torch.allclose(got[i], want, atol=1e-6), (i, got[i], want)
    print("sample_clamped = ClassLogits::logits_at: ok")

    w = torch.tensor([0.0, 1.0, 2.0, 3.0, 3.0])
    labels = torch.randint(1, 5, (2, 6, 6))
    mask = torch.ones(2, 6, 6, dtype=torch.bool)
    onehot = torch.nn.functional.one_hot(labels, 5).float()
    loss, dice = dice_loss(onehot, labels, mask, w)
    assert loss.abs() < 1e-6, loss
    uniform = torch.full((2, 6, 6, 5), 0.2)
    loss_u, dice_u = dice_loss(uniform, labels, mask, w)
    for c in range(1, 5):
        g = (labels == c).sum().item()
        want = (2 * 0.2 * g + 1) / (0.2 * 72 + g + 1)
        assert abs(dice_u[c].item() - want) < 1e-5, (c, dice_u[c], want)
    # Masked pixels and class 0 change nothing.
    labels0 = labels.clone()
    labels0[0, 0, 0] = 0
    mask0 = mask.clone()
    mask0[0, 0, 0] = False
    garbage = uniform.clone()
    garbage[0, 0, 0] = torch.tensor([1.0, 0, 0, 0, 0])
    l1, _ = dice_loss(garbage, labels0, mask0, w)
    l2, _ = dice_loss(uniform, labels0, mask0, w)
    assert torch.allclose(l1, l2)
    print(f"dice: perfect 0, uniform {loss_u.item():.3f} by formula, masked pixels ignored: ok")

    same = torch.randn(1, 1, 5).expand(1, n * n, 5)
    assert logit_laplacian(same, nbrs) < 1e-6
    assert logit_laplacian(torch.randn(1, n * n, 5), nbrs) > 0.1
    print("logit Laplacian: 0 on constant logits: ok")


if __name__ == "__main__":
    main()
