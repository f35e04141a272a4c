"""The warm start (terrainmesh_train/warm_start.py) against onnxruntime: a fresh network
given the committed model's weights, with one extra input channel, must compute what the
ONNX model computes (the extra channel's weights start at zero, whatever it holds).

    training/.venv/bin/python training/tests/test_warm_start.py [MODEL.onnx]
"""

import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from terrainmesh_train.model import RefineNet  # noqa: E402
from terrainmesh_train.warm_start import freeze_batchnorm, load_onnx_weights, named_initializers  # noqa: E402


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else "services/refine/model/terrainmesh-refine.onnx"
    m = onnx.load(path)
    init = named_initializers(m)
    meta = {p.key: p.value for p in m.metadata_props}
    dims = [d.dim_value for d in m.graph.input[0].type.tensor_type.shape.dim]
    channels, size = dims[1], dims[2]
    width = int(meta["terrainmesh.backbone"].split("width ")[1].split(",")[0])
    stages = int(meta["terrainmesh.stages"])
    nbrs = torch.from_numpy(init["neighbours"].astype(np.int64))
    net = RefineNet(nbrs, width=width, hidden=32, stages=stages)
    net.backbone.stem[0] = torch.nn.Conv2d(channels + 1, width, 7, 2, 3, bias=False)
    print(load_onnx_weights(net, path))
    # Training mode with frozen BatchNorm must equal eval mode (what the export computes).
    net.train()
    freeze_batchnorm(net)
    gen = torch.Generator().manual_seed(0)
    n = int(meta["terrainmesh.grid_n"])
    c = (torch.arange(n, dtype=torch.float32) + 0.5) / n - 0.5
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    worst, scale = 0.0, 0.0
    for trial in range(3):
        img = torch.rand(1, channels, size, size, generator=gen)
        extra = torch.randn(1, 1, size, size, generator=gen)
        z = 1.0 + 0.1 * torch.rand(n, n, generator=gen)
        verts = torch.stack([xx * z, yy * z, z], -1).reshape(1, -1, 3)
        cam = torch.tensor([[1.0, 1.0, 0.5, 0.5]])
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        want = sess.run(None, {"image": img.numpy(), "vertices": verts.numpy(), "camera": cam.numpy()})
        with torch.no_grad():
            out = net(torch.cat([img, extra], 1), verts, cam)
        got = [(out[-1] - verts).numpy(), (out[0] - verts).numpy()]
        for g, w in zip(got, want):
            worst = max(worst, float(np.abs(g - w).max()))
            scale = max(scale, float(np.abs(w).max()))
    print(f"warm-started PyTorch vs onnxruntime: max |offset difference| {worst:.2e} (largest offset {scale:.2e})")
    assert scale > 1e-4, "the model moves nothing: the test would prove nothing"
    assert worst < 1e-5


if __name__ == "__main__":
    main()
