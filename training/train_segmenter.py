"""Trains the 2D segmenter (`terrainmesh_train/segmenter.py`) on the refinement exports
and exports it to ONNX for the workers.

    training/.venv/bin/python training/train_segmenter.py --width 16 --run training/runs/seg-w16
    training/.venv/bin/python training/train_segmenter.py --width 32 --run training/runs/seg-w32 \\
        --no-ship        # the larger comparison model, not shipped

Inputs are the exports `make_data.sh` writes (the 7-channel tensor the workers build for
the refinement network); labels are the flights' `Semantics_5` images (class ids 0-4),
taken at the input's resolution (pixel (2i+1, 2j+1) of the 512 px label).

**Colours that give the class away.** The procedural scenes and the colourless LiDAR
tiles (Delft, Sevilla) are textured from their classes, one base colour per class. A
segmenter trained on them as they are learns that code, not the world. Their samples are
therefore **recoloured** every time they are drawn: each class's pixels get a random mean
colour (the texture and shading within the class are kept, scaled), so colour carries no
class there and the class must come from shape, texture boundaries and the depth
channels. Autzen (orthophoto), France (LiDAR colours) and Brighton (a photogrammetric
cloud's colours) keep their real colours.

Loss: cross-entropy over pixels with a known class (unknown = 0 is not a target: it is
the LiDAR's "unclassified", not a class of its own), class weights 1/sqrt(frequency)
normalised to mean 1, plus the photometric augmentation (`terrainmesh_train/augment.py`, without its blur) and random flips and
quarter turns. Model selection: validation mIoU (PlazaNueva and procedural scene 21,
recoloured with a fixed seed).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from terrainmesh_train.augment import photometric
from terrainmesh_train.data import REAL_COLOUR_AREAS, export_dirs
from terrainmesh_train.segmenter import CLASSES, Segmenter, load_onnx_weights
from terrainmesh_train.warm_start import freeze_batchnorm

N_CLASSES = 5


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default="training/data")
    p.add_argument("--run", default="training/runs/seg-w16")
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--depth", type=int, default=2, help="3x3 convolutions per encoder level")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--time-budget-min", type=float, default=30.0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rgb-only", action="store_true",
                   help="the model ignores the geometry channels (ablation: what they bring)")
    p.add_argument("--ship", default="training/runs/terrainmesh-segment-v1.onnx",
                   help="where the exported segmenter goes (with segment-manifest.json beside it); "
                        "the workers' model is made from it by train_sem_refine.py --segmenter-onnx")
    p.add_argument("--no-ship", action="store_true", help="export into RUN only")
    p.add_argument("--fixture", default=None,
                   help="numerics fixture folder to write PyTorch's logits into (only for a model "
                        "shipped as the workers' own: train_sem_refine.py writes the fixture now)")
    p.add_argument("--init", default=None,
                   help="start from this checkpoint's weights (e.g. a shorter run's best.pt)")
    p.add_argument("--init-onnx", default=None,
                   help="warm start from an exported segmenter (e.g. the shipped one); its "
                        "BatchNorms are folded, so they stay frozen for the whole run")
    p.add_argument("--note", default=None,
                   help="free text for the manifest (e.g. the runs this one continues)")
    p.add_argument("--extra-train", nargs="*", default=[],
                   help="more export folders to train on (e.g. training/data/train-extra/brighton-none: "
                        "real colours with derived classes)")
    p.add_argument("--extra-val", nargs="*", default=[],
                   help="more export folders to validate on; model selection uses the pooled "
                        "confusion of val/ and these")
    p.add_argument("--export-only", action="store_true",
                   help="export RUN/best.pt (with RUN/history.json) without training")
    return p.parse_args()


class SegSet:
    def __init__(self, roots):
        dirs = export_dirs(roots)
        inputs, labels, real = [], [], []
        self.names = []
        for d in dirs:
            meta = json.loads((d / "meta.json").read_text())
            flight = Path(meta["source"])
            size = meta["input_size"]
            step = meta["image_width"] // size
            arr = np.load(d / "inputs.npy", mmap_mode="r")
            cache = {}
            for i, s in enumerate(meta["samples"]):
                f = s["frame"]
                if f not in cache:
                    lab = np.array(Image.open(flight / "Semantics_5" / f"{f}.png"))
                    cache[f] = lab[step // 2 :: step, step // 2 :: step][:size, :size].astype(np.int64)
                labels.append(cache[f])
                inputs.append((arr, i))
                real.append(d.name.startswith(REAL_COLOUR_AREAS))
                self.names.append(d.name)
        self.inputs = inputs
        self.labels = torch.from_numpy(np.stack(labels))
        self.real = torch.tensor(real)

    def __len__(self):
        return len(self.inputs)

    def batch(self, idx):
        x = torch.from_numpy(np.stack([np.asarray(self.inputs[i][0][self.inputs[i][1]]) for i in idx]))
        return x, self.labels[idx], self.real[idx]


def recolour(x, labels, real, gen):
    """Gives each class of every class-textured sample a random mean colour (in place)."""
    for b in range(x.shape[0]):
        if real[b]:
            continue
        rgb = x[b, 0:3]
        for c in range(N_CLASSES):
            m = labels[b] == c
            if not m.any():
                continue
            mean = rgb[:, m].mean(dim=1).clamp_min(1e-3)
            target = 0.12 + 0.7 * torch.rand(3, generator=gen)
            rgb[:, m] = (rgb[:, m] * (target / mean)[:, None]).clamp(0, 1)
    return x


def flips(x, y, gen):
    k = int(torch.randint(0, 4, (1,), generator=gen))
    x, y = torch.rot90(x, k, (2, 3)), torch.rot90(y, k, (1, 2))
    if torch.rand(1, generator=gen) < 0.5:
        x, y = torch.flip(x, (3,)), torch.flip(y, (2,))
    return x.contiguous(), y.contiguous()


def confusion(pred, y):
    known = y > 0
    return torch.bincount(y[known] * N_CLASSES + pred[known], minlength=N_CLASSES**2).reshape(N_CLASSES, N_CLASSES)


def iou_of(conf):
    out = {}
    for c in range(1, N_CLASSES):
        inter = conf[c, c].item()
        union = conf[c, :].sum().item() + conf[:, c].sum().item() - inter
        if conf[c, :].sum().item() > 0:
            out[CLASSES[c]] = inter / union if union else 0.0
    out["miou"] = float(np.mean(list(out.values()))) if out else 0.0
    return out


def logits_at_input(net, x):
    return torch.nn.functional.interpolate(net(x), size=x.shape[-2:], mode="bilinear", align_corners=False)


def main():
    a = parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    run = Path(a.run)
    run.mkdir(parents=True, exist_ok=True)
    train = SegSet([Path(a.data) / "train", *a.extra_train])
    val = SegSet([Path(a.data) / "val", *a.extra_val])
    freq = torch.bincount(train.labels.flatten(), minlength=N_CLASSES).double()
    freq[0] = 0
    present = freq > 0
    w = torch.zeros(N_CLASSES, dtype=torch.float64)
    w[present] = 1 / (freq[present] / freq.sum()).sqrt()
    w = (w / w[present].mean()).float()
    print(f"{len(train)} training, {len(val)} validation samples; class frequencies "
          f"{(freq / freq.sum()).numpy().round(4).tolist()}, weights {w.numpy().round(2).tolist()}")
    net = Segmenter(a.width, a.depth, rgb_only=a.rgb_only)
    if a.export_only:
        history = json.loads((run / "history.json").read_text())
        best = max(history, key=lambda h: h["val_iou"]["miou"])
        export(a, net, run, val, w, history, best)
        return
    if a.init:
        state = torch.load(a.init)
        state.setdefault("channel_mask", net.channel_mask)
        net.load_state_dict(state)
        print(f"weights from {a.init}")
    if a.init_onnx:
        copied = load_onnx_weights(net, a.init_onnx)
        print(f"warm start from {a.init_onnx} ({copied} tensors); BatchNorm frozen")
    opt = torch.optim.Adam(net.parameters(), lr=a.lr, amsgrad=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.epochs)
    crit = torch.nn.CrossEntropyLoss(weight=w, ignore_index=0)
    # Recoloured validation inputs, fixed once.
    vgen = torch.Generator().manual_seed(12345)
    history, best = [], None
    t0 = time.time()
    for epoch in range(1, a.epochs + 1):
        net.train()
        if a.init_onnx:
            freeze_batchnorm(net)
        perm = torch.randperm(len(train), generator=gen).tolist()
        losses = []
        for s in range(0, len(perm) - a.batch + 1, a.batch):
            idx = perm[s : s + a.batch]
            x, y, real = train.batch(idx)
            x = photometric(recolour(x, y, real, gen), gen, blur_fraction=0)
            x, y = flips(x, y, gen)
            loss = crit(logits_at_input(net, x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        sched.step()
        net.eval()
        conf = torch.zeros(N_CLASSES, N_CLASSES, dtype=torch.int64)
        conf_real = torch.zeros(N_CLASSES, N_CLASSES, dtype=torch.int64)
        vgen.manual_seed(12345)
        with torch.no_grad():
            for s in range(0, len(val), 16):
                idx = list(range(s, min(s + 16, len(val))))
                x, y, real = val.batch(idx)
                x = recolour(x, y, real, vgen)
                pred = logits_at_input(net, x).argmax(1)
                conf += confusion(pred, y)
                if real.any():
                    conf_real += confusion(pred[real], y[real])
        iou = iou_of(conf)
        iou_real = iou_of(conf_real)
        minutes = (time.time() - t0) / 60
        history.append({"epoch": epoch, "loss": float(np.mean(losses)), "val_iou": iou,
                        "val_iou_real_colours": iou_real, "minutes": minutes})
        print(f"epoch {epoch}: loss {np.mean(losses):.4f}, val {json.dumps({k: round(v, 3) for k, v in iou.items()})}, "
              f"real colours {json.dumps({k: round(v, 3) for k, v in iou_real.items()})}, "
              f"{minutes:.1f} min", flush=True)
        if best is None or iou["miou"] > best["val_iou"]["miou"]:
            best = history[-1]
            torch.save(net.state_dict(), run / "best.pt")
        (run / "history.json").write_text(json.dumps(history, indent=1))
        if minutes > a.time_budget_min:
            print(f"time budget reached after epoch {epoch}")
            break
    export(a, net, run, val, w, history, best)


def export(a, net, run, val, w, history, best):
    params = sum(p.numel() for p in net.parameters())
    state = torch.load(run / "best.pt")
    state.setdefault("channel_mask", net.channel_mask)  # checkpoints from before the ablation flag
    net.load_state_dict(state)
    net.eval()
    stamp = time.strftime("%Y%m%d")
    model_id = f"terrainmesh-segment-v1-w{a.width}{'-rgb' if a.rgb_only else ''}-e{best['epoch']}-{stamp}"
    out = run / "terrainmesh-segment.onnx"
    example = torch.zeros(1, 7, 256, 256)
    torch.onnx.export(net, (example,), str(out), input_names=["image"], output_names=["logits"],
                      opset_version=17, dynamo=False)
    import onnx
    import onnxruntime

    m = onnx.load(str(out))
    for k, v in {"terrainmesh.model_id": model_id, "terrainmesh.contract": "terrainmesh-segment/1",
                 "terrainmesh.input_contract": "terrainmesh-refine/3",
                 "terrainmesh.input_size": "256", "terrainmesh.output_stride": "4",
                 "terrainmesh.channels": "rgb,init_depth,edt,sigma,disagreement"
                 + (" (geometry channels zeroed in training)" if a.rgb_only else ""),
                 "terrainmesh.classes": ",".join(CLASSES)}.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(out))
    x, _, _ = val.batch([0])
    ref = net(x).detach().numpy()
    got = onnxruntime.InferenceSession(str(out)).run(None, {"image": x.numpy()})[0]
    drift = float(np.abs(ref - got).max())
    print(f"onnxruntime vs PyTorch: max |diff| {drift:.2e}")
    if drift > 1e-4:
        raise SystemExit("exported model disagrees with PyTorch")
    # The numerics fixture (services/refine/tests/numerics.rs): PyTorch's logits for the
    # fixture keyframe's inputs, which the Rust test compares with tract's.
    fixture = Path(a.fixture) if a.fixture else None
    if fixture and (fixture / "inputs.npy").exists() and not a.no_ship:
        with torch.no_grad():
            logits = net(torch.from_numpy(np.load(fixture / "inputs.npy"))).numpy()
        np.save(fixture / "segment_logits_torch.npy", logits.astype(np.float32))
        (fixture / "segment_model_id.txt").write_text(model_id + "\n")
        print(f"fixture logits written to {fixture}")
    manifest = {
        "model_id": model_id,
        "file": "terrainmesh-segment.onnx",
        "contract": "terrainmesh-segment/1",
        "input_contract": "terrainmesh-refine/3",
        "parameters": params,
        "command": "training/.venv/bin/python training/train_segmenter.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if k not in ("no_ship", "rgb_only", "ship", "export_only", "fixture", "note")
        ) + (" --rgb-only" if a.rgb_only else ""),
        "note": a.note,
        "class_weights": w.tolist(),
        "selected_epoch": best["epoch"],
        "validation_iou": best["val_iou"],
        "history": history,
    }
    (run / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"{model_id}: {params} parameters, best epoch {best['epoch']}, val {best['val_iou']}")
    if not a.no_ship:
        ship = Path(a.ship)
        ship.write_bytes(out.read_bytes())
        import hashlib

        manifest["sha256"] = hashlib.sha256(out.read_bytes()).hexdigest()
        manifest["bytes"] = out.stat().st_size
        (ship.parent / "segment-manifest.json").write_text(json.dumps(manifest, indent=1))
        print(f"shipped to {ship}")


if __name__ == "__main__":
    main()
