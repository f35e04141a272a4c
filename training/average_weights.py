"""Averages a fine-tuned refinement checkpoint with the model it was warm-started from
(weight-space ensembling, as WiSE-FT does for fine-tuned models under distribution
shift): every floating-point tensor becomes `(1 - alpha) * parent + alpha * fine_tuned`,
everything else is the fine-tuned checkpoint's. The result is a checkpoint `export.py`
exports like any other.

    training/.venv/bin/python training/average_weights.py \
        --parent services/refine/model/terrainmesh-refine.onnx \
        --checkpoint training/runs/v5/epoch-1.pt --alpha 0.5 --out training/runs/v5/avg-0.5.pt
    training/.venv/bin/python training/export.py --run training/runs/v5 --checkpoint avg-0.5.pt \
        --model-version v5

The parent is an exported ONNX model, read back as for a warm start (`warm_start.py`):
BatchNorm is the identity there, as it is (frozen) in a network warm-started from it, so
both state dicts hold the same tensors. The committed v5 is v3 averaged with the v5 run's
first epoch at alpha 0.5 (training/README.md, "The triangulation init").
"""

import argparse
from pathlib import Path

import torch

from terrainmesh_train.warm_start import refine_net_from_onnx


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--parent", required=True, help="the ONNX model the fine-tune started from")
    p.add_argument("--checkpoint", required=True, help="a train.py checkpoint warm-started from it")
    p.add_argument("--alpha", type=float, required=True, help="the fine-tuned weights' share, 0 to 1")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    if not 0.0 <= a.alpha <= 1.0:
        raise SystemExit(f"--alpha {a.alpha}: must be within [0, 1]")
    ck = torch.load(a.checkpoint, weights_only=False)
    if not ck.get("warm_start"):
        raise SystemExit(f"{a.checkpoint} was trained from scratch: there is no parent to average with")
    parent, _ = refine_net_from_onnx(a.parent)
    theirs, ours = parent.state_dict(), ck["model"]
    if theirs.keys() != ours.keys():
        raise SystemExit(f"the networks differ: {sorted(set(theirs) ^ set(ours))}")
    for k in ours:
        if theirs[k].shape != ours[k].shape:
            raise SystemExit(f"{k}: {tuple(theirs[k].shape)} in the parent, {tuple(ours[k].shape)} fine-tuned")
    ck["model"] = {
        k: (1 - a.alpha) * theirs[k] + a.alpha * v if v.is_floating_point() else v for k, v in ours.items()
    }
    ck["averaged"] = {"parent": str(a.parent), "checkpoint": str(a.checkpoint), "alpha": a.alpha}
    ck["warm_start"] = f"{ck['warm_start']}; weights averaged with it at alpha {a.alpha} (average_weights.py)"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, a.out)
    print(f"wrote {a.out}: {len(ours)} tensors, {a.alpha} x {a.checkpoint} + {1 - a.alpha} x {a.parent}")


if __name__ == "__main__":
    main()
