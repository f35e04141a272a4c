"""How much does the refinement network read the image? Measured on exported samples.

For a model (default: the committed one) and export folders (default: the validation
exports), per folder and in total, in units of each sample's depth scale:
- depth L1 of init, of the refinement, and of the refinement with the RGB channels
  replaced (`grey`: 0.5 everywhere; `shuffled`: another sample's image), and the share
  of the refinement's gain over init that each replacement loses;
- input attribution: mean |gradient x input| of the final stage's depth L1 per input
  channel group (RGB, init depth, EDT, sigma, disagreement), as shares;
- the bottleneck's weight norm per backbone feature level (what the vertex features read).

    training/.venv/bin/python training/diagnose_image.py [--model M.onnx] [--data DIR ...]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from terrainmesh_train.data import ExportSet  # noqa: E402
from terrainmesh_train.losses import depth_l1  # noqa: E402
from terrainmesh_train.model import RefineNet  # noqa: E402
from terrainmesh_train.warm_start import freeze_batchnorm, refine_net_from_onnx  # noqa: E402

GROUPS = {"rgb": [0, 1, 2], "init_depth": [3], "edt": [4], "sigma": [5], "disagreement": [6]}


def load(path):
    if str(path).endswith(".pt"):
        # A train.py checkpoint (best.pt, last.pt).
        ck = torch.load(path, weights_only=False, map_location="cpu")
        args = ck["args"]
        net = RefineNet(ck["neighbours"], width=args["width"], hidden=args["hidden"], stages=args["stages"])
        net.load_state_dict(ck["model"])
        net.train()
        if ck.get("warm_start") is not None:
            freeze_batchnorm(net)
        else:
            net.eval()
        return net, {"terrainmesh.model_id": f"{path} (epoch {ck['state']['epoch']})"}
    return refine_net_from_onnx(path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="services/refine/model/terrainmesh-refine.onnx",
                    help="an exported ONNX model or a train.py checkpoint (.pt)")
    ap.add_argument("--data", nargs="+", default=["training/data/val"])
    ap.add_argument("--stride", type=int, default=3)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-attribution", action="store_true", help="skip the gradient pass")
    a = ap.parse_args()
    torch.set_num_threads(2)
    net, meta = load(a.model)
    out = {"model": meta.get("terrainmesh.model_id"), "folders": {}}
    totals = {k: [] for k in ("init", "refine", "grey", "shuffled")}
    attr_total = {g: 0.0 for g in GROUPS}
    for root in a.data:
        ds = ExportSet(root, 128)
        offsets = np.cumsum([0] + [n for _, n in ds.sources])
        faces = ds.faces
        for si, (name, n) in enumerate(ds.sources):
            idx = list(range(offsets[si], offsets[si + 1], a.stride))
            rec = {k: [] for k in totals}
            attr = {g: 0.0 for g in GROUPS}
            for s in range(0, len(idx), a.batch):
                img, verts, cam, depth = ds.batch(idx[s : s + a.batch])
                with torch.no_grad():
                    rec["init"].append(depth_l1(verts, faces, cam, depth)[1])
                    rec["refine"].append(depth_l1(net(img, verts, cam)[-1], faces, cam, depth)[1])
                    g = img.clone()
                    g[:, 0:3] = 0.5
                    rec["grey"].append(depth_l1(net(g, verts, cam)[-1], faces, cam, depth)[1])
                    sh = img.clone()
                    perm = torch.roll(torch.arange(len(img)), 1)
                    sh[:, 0:3] = img[perm, 0:3]
                    rec["shuffled"].append(depth_l1(net(sh, verts, cam)[-1], faces, cam, depth)[1])
                if a.no_attribution:
                    continue
                x = img.clone().requires_grad_(True)
                loss, _ = depth_l1(net(x, verts, cam)[-1], faces, cam, depth)
                loss.backward()
                contrib = (x.grad * x.detach()).abs().mean(dim=(0, 2, 3))
                for gname, ch in GROUPS.items():
                    attr[gname] += float(contrib[ch].sum())
            row = {k: float(torch.cat(v).mean()) for k, v in rec.items()}
            gain = row["init"] - row["refine"]
            for k in ("grey", "shuffled"):
                row[f"{k}_gain_lost"] = (row[k] - row["refine"]) / gain if abs(gain) > 1e-9 else None
            tot = sum(attr.values()) or 1.0
            row["attribution"] = {g: v / tot for g, v in attr.items()}
            out["folders"][f"{Path(root).name}/{name}"] = row
            for k in totals:
                totals[k].extend(float(x) for x in torch.cat(rec[k]))
            for g in GROUPS:
                attr_total[g] += attr[g]
            print(f"{name:<34} init {row['init']:.4f} refine {row['refine']:.4f} grey {row['grey']:.4f} "
                  f"shuffled {row['shuffled']:.4f}  attribution "
                  + " ".join(f"{g} {v:.2f}" for g, v in row["attribution"].items()), flush=True)
    mean = {k: float(np.mean(v)) for k, v in totals.items()}
    gain = mean["init"] - mean["refine"]
    mean["grey_gain_lost"] = (mean["grey"] - mean["refine"]) / gain
    mean["shuffled_gain_lost"] = (mean["shuffled"] - mean["refine"]) / gain
    tot = sum(attr_total.values()) or 1.0
    mean["attribution"] = {g: v / tot for g, v in attr_total.items()}
    out["all"] = mean
    # The bottleneck: which backbone levels the vertex features read, per stage.
    edges = np.cumsum([0] + list(net.backbone.channels))
    out["bottleneck_norm_per_level"] = [
        [float(st.bottleneck.weight.detach()[:, edges[i] : edges[i + 1]].norm()) for i in range(4)]
        for st in net.stages
    ]
    print(json.dumps(out["all"], indent=1))
    print("bottleneck weight norm per level (stride 4, 8, 16, 32):", out["bottleneck_norm_per_level"])
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
