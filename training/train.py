"""Trains the terrainmesh refinement network from scratch on the CPU.

    training/.venv/bin/python training/train.py            # defaults: the committed model
    training/.venv/bin/python training/train.py --help

Resumable: every epoch writes `RUN/last.pt` (model, optimizer, scheduler, history, RNG
state); running the same command again continues from it. `RUN/best.pt` is the epoch with
the lowest validation depth L1 (the paper's model-selection metric).
"""

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from terrainmesh_train.augment import photometric, photometric_real
from terrainmesh_train.data import ExportSet, class_labels
from terrainmesh_train.losses import (
    WEIGHTS,
    chamfer,
    depth_l1,
    edge_length,
    laplacian,
    sample_ground_truth,
    sample_mesh,
)
from terrainmesh_train.model import RefineNet, neighbour_table
from terrainmesh_train.warm_start import freeze_batchnorm, load_onnx_weights


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default="training/data", help="folder with train/ and val/ exports")
    p.add_argument("--run", default="training/runs/default", help="checkpoints, history, curves")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--time-budget-min", type=float, default=150.0,
                   help="stop after the epoch that crosses this wall time (all sessions summed)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--width", type=int, default=32, help="backbone base width (ResNet-18: 64)")
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--stages", type=int, default=2)
    p.add_argument("--loss-size", type=int, default=128, help="side of the rendered loss depth")
    p.add_argument("--samples", type=int, default=2000, help="Chamfer samples per side")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda (never required)")
    p.add_argument("--val-stride", type=int, default=3, help="validate on every n-th sample")
    p.add_argument("--init-onnx", default=None,
                   help="warm start a new run from this ONNX model's weights (same layout; new "
                        "input channels start at zero); its BatchNorms stay frozen")
    p.add_argument("--augment", choices=["v1", "real"], default="v1",
                   help="photometric augmentation: v1 (the committed v3 model's) or real "
                        "(augment.photometric_real: also gamma, white balance, haze, shadows, vignetting)")
    p.add_argument("--extra-train", nargs="*", default=[],
                   help="more training export folders, e.g. training/data/train-extra (make_data.sh "
                        "EXTRA_TRAINING=1: oblique flights, the Brighton cloud and photos); the "
                        "committed v3 model trained on DATA/train alone")
    p.add_argument("--recolour", action="store_true",
                   help="give each class of every class-textured sample (procedural, Delft, Sevilla) "
                        "a random mean colour at every draw (train_segmenter.recolour), so colour "
                        "never gives the class, and with it the height, away")
    p.add_argument("--squared-scale", type=float, default=10.0,
                   help="multiplier of the squared loss terms (Chamfer, edge) in relative units")
    return p.parse_args()


def augment(img, gen, kind="v1"):
    """The refinement trainer's augmentation: `photometric` with a blur on a quarter of the
    images (`v1`), or `photometric_real` (`real`)."""
    if kind == "real":
        return photometric_real(img, gen)
    return photometric(img, gen, blur_fraction=0.25)


def edges_of(faces):
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = torch.sort(e, dim=1).values
    return torch.unique(e, dim=0)


# Geometry is in units of each sample's depth scale (contract terrainmesh-refine/3), so
# the squared terms (Chamfer, edge length) are much smaller than the linear ones. The
# paper's weights, set in metres, would correspond to multiplying them by the typical
# depth (~100 m); on this wide distribution (tilted, low and wide-angle views) that made
# the Chamfer term 8x the depth term in the first epoch and the depth L1 got worse than
# init's, so `--squared-scale` (default 10) brings the two terms to about the balance the
# metre-unit model had at 100 m (depth : Chamfer about 1 : 1).


def losses(stages_out, init_verts, faces, nbrs, edges, camera, gt_depth, samples, gen, sq_scale):
    # The same random subset of ground-truth points for every stage.
    gt_s, mask_s = sample_ground_truth(gt_depth, camera, samples, gen)
    total = 0.0
    parts = {}
    for i, v in enumerate(stages_out):
        d, _ = depth_l1(v, faces, camera, gt_depth)
        c, _ = chamfer(sample_mesh(v, faces, samples, gen), gt_s, mask_s)
        lap = laplacian(v, nbrs)
        edge = edge_length(v, edges)
        total = total + WEIGHTS["depth"] * d + sq_scale * WEIGHTS["chamfer"] * c
        total = total + WEIGHTS["laplacian"] * lap + sq_scale * WEIGHTS["edge"] * edge
        parts[f"s{i + 1}_depth"] = d.item()
        parts[f"s{i + 1}_chamfer"] = c.item()
    parts["laplacian"] = lap.item()
    parts["edge"] = edge.item()
    return total, parts


@torch.no_grad()
def evaluate(model, ds, faces, samples, batch, seed, refine=True, dev="cpu", stride=1, frozen_bn=False):
    """Mean depth L1 and Chamfer of the final stage (or of the init mesh), in units of
    each sample's depth scale (relative: 0.01 = 1 % of the median sparse depth), over
    every `stride`-th sample."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    d_all, c_all = [], []
    idx = list(range(0, len(ds), stride))
    for s in range(0, len(idx), batch):
        img, verts, cam, depth = (t.to(dev) for t in ds.batch(idx[s : s + batch]))
        v = model(img, verts, cam)[-1] if refine else verts
        _, d = depth_l1(v, faces, cam, depth)
        gt_s, mask_s = sample_ground_truth(depth, cam, samples, gen)
        _, c = chamfer(sample_mesh(v, faces, samples, gen), gt_s, mask_s)
        d_all.append(d.cpu())
        c_all.append(c.cpu())
    model.train()
    if frozen_bn:
        freeze_batchnorm(model)
    return torch.cat(d_all).mean().item(), torch.cat(c_all).mean().item()


def plot(history, baseline, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    ax[0].plot(ep, [h["train_loss"] for h in history], label="train total loss")
    ax[0].set_xlabel("epoch")
    ax[0].set_title("training loss (eq. 15, weighted)")
    ax[0].legend()
    ax[1].plot(ep, [h["train_depth"] for h in history], label="train (final stage)")
    ax[1].plot(ep, [h["val_depth"] for h in history], label="validation (final stage)")
    ax[1].axhline(baseline["depth"], color="gray", ls="--", label="validation, Init")
    ax[1].set_title("depth L1 l2 (relative to the median sparse depth)")
    ax[1].set_xlabel("epoch")
    ax[1].legend()
    ax[2].plot(ep, [h["train_chamfer"] for h in history], label="train (final stage)")
    ax[2].plot(ep, [h["val_chamfer"] for h in history], label="validation (final stage)")
    ax[2].axhline(baseline["chamfer"], color="gray", ls="--", label="validation, Init")
    ax[2].set_title("Chamfer l3 (relative^2)")
    ax[2].set_xlabel("epoch")
    ax[2].set_yscale("log")
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    a = parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    run = Path(a.run)
    run.mkdir(parents=True, exist_ok=True)
    data = Path(a.data)
    train_roots = [data / "train"] + [Path(d) for d in a.extra_train]
    train = ExportSet(train_roots, a.loss_size)
    val = ExportSet(data / "val", a.loss_size)
    dev = torch.device(a.device)
    faces = train.faces.to(dev)
    nv = train.vertices.shape[1]
    nbrs = neighbour_table(train.faces, nv).to(dev)
    edges = edges_of(faces)
    print(f"train: {len(train)} samples from {train.sources}")
    if a.recolour:
        from train_segmenter import recolour

        train_labels, train_real = class_labels(train_roots, len(train))
        print(f"recolouring {int((~train_real).sum())} class-textured training samples")
    print(f"val: {len(val)} samples from {val.sources}")
    model = RefineNet(nbrs, width=a.width, hidden=a.hidden, stages=a.stages)
    warm = None
    if a.init_onnx and not (run / "last.pt").exists():
        warm = load_onnx_weights(model, a.init_onnx)
        print(f"warm start from {a.init_onnx} ({warm}); BatchNorm frozen")
    model = model.to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr, amsgrad=True)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=2)
    state = {"epoch": 0, "history": [], "elapsed_s": 0.0, "best_val_depth": math.inf}
    last = run / "last.pt"
    if last.exists():
        ck = torch.load(last, weights_only=False, map_location=dev)
        if ck["args"]["width"] != a.width or ck["args"]["stages"] != a.stages:
            raise SystemExit(f"{last} was trained with other model settings: use another --run")
        a.init_onnx = ck["args"].get("init_onnx")
        warm = ck.get("warm_start")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        state = ck["state"]
        torch.set_rng_state(ck["rng"])
        print(f"resumed from {last} at epoch {state['epoch']} ({state['elapsed_s'] / 60:.1f} min)")
    frozen_bn = warm is not None
    if frozen_bn:
        freeze_batchnorm(model)
    base_d, base_c = evaluate(model, val, faces, a.samples, a.batch, a.seed, refine=False, dev=dev, stride=a.val_stride, frozen_bn=frozen_bn)
    baseline = {"depth": base_d, "chamfer": base_c}
    print(f"validation Init: depth L1 {base_d:.4f}, Chamfer {base_c:.5f} (relative)")
    gen = torch.Generator().manual_seed(a.seed + state["epoch"])
    rng = np.random.default_rng(a.seed + state["epoch"])
    n_params = sum(p.numel() for p in model.parameters())
    print(f"model: width {a.width}, {n_params / 1e6:.2f} M parameters")
    while state["epoch"] < a.epochs and state["elapsed_s"] < a.time_budget_min * 60:
        t0 = time.time()
        order = rng.permutation(len(train))
        sums = {"loss": 0.0, "depth": 0.0, "chamfer": 0.0}
        nb = 0
        for s in range(0, len(order) - a.batch + 1, a.batch):
            batch_idx = order[s : s + a.batch]
            img, verts, cam, depth = train.batch(batch_idx)
            if a.recolour:
                img = recolour(img, train_labels[batch_idx], train_real[batch_idx], gen)
            img = augment(img, gen, a.augment)
            img, verts, cam, depth = (t.to(dev) for t in (img, verts, cam, depth))
            out = model(img, verts, cam)
            loss, parts = losses(out, verts, faces, nbrs, edges, cam, depth, a.samples, gen, a.squared_scale)
            if not torch.isfinite(loss):
                print("non-finite loss, batch skipped")
                opt.zero_grad()
                continue
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            nb += 1
            sums["loss"] += loss.item()
            sums["depth"] += parts[f"s{a.stages}_depth"]
            sums["chamfer"] += parts[f"s{a.stages}_chamfer"]
            if nb % 20 == 0:
                print(f"  epoch {state['epoch'] + 1} batch {nb}: loss {loss.item():.3f} {parts}", flush=True)
        vd, vc = evaluate(model, val, faces, a.samples, a.batch, a.seed, dev=dev, stride=a.val_stride, frozen_bn=frozen_bn)
        sched.step(vd)
        state["epoch"] += 1
        state["elapsed_s"] += time.time() - t0
        rec = {
            "epoch": state["epoch"],
            "train_loss": sums["loss"] / max(nb, 1),
            "train_depth": sums["depth"] / max(nb, 1),
            "train_chamfer": sums["chamfer"] / max(nb, 1),
            "val_depth": vd,
            "val_chamfer": vc,
            "lr": opt.param_groups[0]["lr"],
            "elapsed_min": state["elapsed_s"] / 60,
        }
        state["history"].append(rec)
        print(json.dumps(rec), flush=True)
        ck = {
            "model": {k: v.cpu() for k, v in model.state_dict().items()},
            "opt": opt.state_dict(),
            "sched": sched.state_dict(),
            "state": state,
            "rng": torch.get_rng_state(),
            "args": vars(a),
            "neighbours": nbrs.cpu(),
            "faces": faces.cpu(),
            "train_sources": train.sources,
            "val_sources": val.sources,
            "baseline": baseline,
            "export_meta": train.meta,
            "warm_start": warm,
        }
        if vd < state["best_val_depth"]:
            state["best_val_depth"] = vd
            torch.save(ck, run / "best.pt")
        torch.save(ck, last)
        (run / "history.json").write_text(json.dumps({"baseline": baseline, "history": state["history"]}, indent=1))
        plot(state["history"], baseline, run / "curves.png")
    print(f"done: {state['epoch']} epochs, {state['elapsed_s'] / 60:.1f} min, best validation depth L1 {state['best_val_depth']:.4f} (relative)")


if __name__ == "__main__":
    main()
