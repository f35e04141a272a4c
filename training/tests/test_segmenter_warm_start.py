"""The segmenter's warm start (`terrainmesh_train/segmenter.py: load_onnx_weights`) against
onnxruntime: a fresh segmenter given an exported segmenter's weights (Conv + BatchNorm
folded by the exporter) must compute what the ONNX model computes, in eval mode and with
its BatchNorms frozen in train mode (how `train_segmenter.py --init-onnx` trains). The
shipped file is a Sem Refine model (contract terrainmesh-segment/2) holding the segmenter:
its `logits` output is checked.

    training/.venv/bin/python training/tests/test_segmenter_warm_start.py [SEGMENTER.onnx]
"""

import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from terrainmesh_train.segmenter import Segmenter, load_onnx_weights  # noqa: E402
from terrainmesh_train.warm_start import freeze_batchnorm  # noqa: E402


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else "services/refine/model/terrainmesh-segment.onnx"
    model = onnx.load(path)
    # The width is the first convolution's output channels.
    conv = next(n for n in model.graph.node if n.op_type == "Conv")
    width = next(i for i in model.graph.initializer if i.name == conv.input[1]).dims[0]
    net = Segmenter(width)
    copied = load_onnx_weights(net, path)
    torch.manual_seed(0)
    x = torch.rand(2, 7, 256, 256)
    session = ort.InferenceSession(path)
    # A Sem Refine model (terrainmesh-segment/2) also takes a mesh; its `logits` output is
    # the segmenter's alone, whatever mesh it is given.
    extra = {}
    for inp in session.get_inputs():
        if inp.name != "image":
            extra[inp.name] = np.full([d for d in inp.shape], 0.5, dtype=np.float32)
            if inp.name == "vertices":
                extra[inp.name][..., 2] = 1.0

    def logits(i):
        out = session.run(["logits"], {"image": x[i : i + 1].numpy(), **extra})
        return out[0]

    want = np.concatenate([logits(i) for i in range(2)])
    scale = float(np.abs(want).mean())
    with torch.no_grad():
        net.eval()
        eval_diff = float(np.abs(net(x).numpy() - want).max())
        net.train()
        freeze_batchnorm(net)
        frozen_diff = float(np.abs(net(x).numpy() - want).max())
        # An unfrozen BatchNorm normalises by the batch: not the ONNX model any more (the
        # check can fail).
        net.train()
        train_diff = float(np.abs(net(x).numpy() - want).max())
    print(f"{path}: width {width}, {copied} tensors; max |torch - onnxruntime| eval {eval_diff:.2e}, "
          f"frozen BatchNorm {frozen_diff:.2e}, batch statistics {train_diff:.2e} (mean |logit| {scale:.3f})")
    assert eval_diff <= 1e-4, eval_diff  # the export's own check against onnxruntime
    assert frozen_diff <= 1e-4, frozen_diff
    assert train_diff > 100 * max(eval_diff, 1e-6), "batch statistics should change the outputs"
    print("ok")


if __name__ == "__main__":
    main()
