"""Trains Sem Refine (`terrainmesh_train/sem_refine.py`), the joint geometric-semantic
stage, on top of the shipped refinement network and 2D segmenter, and exports segmenter
+ stage as one ONNX model (contract `terrainmesh-segment/2`) for the workers.

    training/.venv/bin/python training/train_sem_refine.py            # the shipped model
    training/.venv/bin/python training/train_sem_refine.py --help

What is trained: the stage only. The refinement network (`--refine-onnx`) is frozen and
run once per sample to give the refined (stage 2) mesh the stage starts from, as in the
workers; the segmenter (`--segmenter-onnx`) is frozen, so the 2D segmentation (2D Seg,
Geo Init, Geo Refine) stays what it was and every IoU difference is the stage's.

Loss (paper eq. 15, REFERENCE.md weights) on the stage's mesh: depth L1 (5), Chamfer (1),
Laplacian (0.5), edge length (0.01), the squared terms times `--squared-scale` as in
train.py (the mesh is in units of the depth scale); Dice over the rendered softmax class
scores with class weights [0, 1, 2, 3, 3] (5) over drawn pixels with a known label; the
Laplacian of the class logits (0.5).

Inputs of class-textured areas (procedural, Delft, Sevilla) are recoloured per class at
every draw, as in train_segmenter.py, so colour never gives the class away; the refined
meshes come from the original inputs (what the refinement network sees in a worker).
Model selection: validation mIoU of Sem Refine (rendered labels, 128 px).
"""

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from terrainmesh_train.augment import photometric
from terrainmesh_train.data import ExportSet, export_dirs
from terrainmesh_train.losses import WEIGHTS, chamfer, depth_l1, edge_length, laplacian, sample_ground_truth, sample_mesh
from terrainmesh_train.model import RefineNet
from terrainmesh_train.render import render_attributes
from terrainmesh_train.segmenter import CLASSES, Segmenter
from terrainmesh_train.segmenter import load_onnx_weights as load_segmenter_weights
from terrainmesh_train.sem_refine import SemRefineNet, dice_loss, logit_laplacian
from terrainmesh_train.warm_start import load_onnx_weights as load_refine_weights
from terrainmesh_train.warm_start import named_initializers
from train_segmenter import REAL_COLOUR_AREAS, confusion, iou_of, recolour

CONTRACT = "terrainmesh-segment/2"
DICE_CLASS_WEIGHTS = torch.tensor([0.0, 1.0, 2.0, 3.0, 3.0])
SEM_WEIGHTS = {"dice": 5.0, "logit_laplacian": 0.5}


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", default="training/data")
    p.add_argument("--run", default="training/runs/sem-refine")
    p.add_argument("--refine-onnx", default="services/refine/model/terrainmesh-refine.onnx")
    p.add_argument("--segmenter-onnx", default="services/refine/model/terrainmesh-segment.onnx",
                   help="the 2D segmenter the stage is built on: a train_segmenter.py export "
                        "(terrainmesh-segment/1) or the segmenter inside a Sem Refine model (/2)")
    p.add_argument("--segmenter-width", type=int, default=16)
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--time-budget-min", type=float, default=40.0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--offset-lr-factor", type=float, default=0.1,
                   help="learning rate of the offset head relative to --lr (0: the head stays "
                        "at zero and Sem Refine keeps the refined geometry)")
    p.add_argument("--logit-laplacian-weight", type=float, default=SEM_WEIGHTS["logit_laplacian"],
                   help="weight of the class-logit Laplacian (paper: 0.5; ablations only)")
    p.add_argument("--loss-size", type=int, default=128)
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--squared-scale", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ship", default="services/refine/model/terrainmesh-segment.onnx")
    p.add_argument("--no-ship", action="store_true")
    p.add_argument("--fixture", default="services/refine/tests/fixtures/procedural")
    p.add_argument("--init-stage", default=None,
                   help="start the stage from this run's best.pt (continue a run with a new schedule)")
    p.add_argument("--note", default=None)
    p.add_argument("--extra-train", nargs="*", default=[],
                   help="more export folders to train on (as train_segmenter.py --extra-train)")
    p.add_argument("--extra-val", nargs="*", default=[],
                   help="more export folders to validate on (pooled with val/)")
    p.add_argument("--export-only", action="store_true")
    return p.parse_args()


class SemSet:
    """An ExportSet plus each sample's labels at the input resolution (for recolouring)
    and at the loss resolution, and whether its colours are real."""

    def __init__(self, root, loss_size):
        self.ex = ExportSet(root, loss_size)
        lab_in, lab_loss, real = [], [], []
        for d in export_dirs(root):
            meta = json.loads((d / "meta.json").read_text())
            flight = Path(meta["source"])
            size = meta["input_size"]
            step_in = meta["image_width"] // size
            step_loss = meta["image_width"] // loss_size
            cache = {}
            for s in meta["samples"]:
                f = s["frame"]
                if f not in cache:
                    lab = np.array(Image.open(flight / "Semantics_5" / f"{f}.png")).astype(np.int64)
                    cache[f] = (lab[step_in // 2 :: step_in, step_in // 2 :: step_in][:size, :size],
                                lab[step_loss // 2 :: step_loss, step_loss // 2 :: step_loss][:loss_size, :loss_size])
                lab_in.append(cache[f][0])
                lab_loss.append(cache[f][1])
                real.append(d.name.startswith(REAL_COLOUR_AREAS))
        if len(lab_in) != len(self.ex):
            raise ValueError(f"{root}: {len(lab_in)} labels for {len(self.ex)} samples")
        self.labels_in = torch.from_numpy(np.stack(lab_in))
        self.labels_loss = torch.from_numpy(np.stack(lab_loss))
        self.real = torch.tensor(real)
        self.refined = None

    def __len__(self):
        return len(self.ex)

    def batch(self, idx):
        img, _, cam, depth = self.ex.batch(idx)
        return img, self.refined[idx], cam, depth, self.labels_in[idx], self.labels_loss[idx], self.real[idx]


def load_refiner(path):
    init = named_initializers(__import__("onnx").load(str(path)))
    nbrs = torch.from_numpy(init["neighbours"].astype(np.int64))
    net = RefineNet(nbrs, width=32, hidden=int(init["stages.0.bottleneck.bias"].shape[0]), stages=2)
    print("refinement:", load_refine_weights(net, path))
    return net.eval(), nbrs


def refined_vertices(refiner, ds, cache, tag):
    """The frozen refinement network's final vertices for every sample (cached by model hash)."""
    path = cache / f"refined-{tag}.pt"
    if path.exists():
        return torch.load(path)
    out = []
    with torch.no_grad():
        for s in range(0, len(ds), 16):
            idx = list(range(s, min(s + 16, len(ds))))
            img, verts, cam, _ = ds.ex.batch(idx)
            out.append(refiner(img, verts, cam)[-1])
            print(f"  refined {s + len(idx)}/{len(ds)}", end="\r", flush=True)
    v = torch.cat(out)
    torch.save(v, path)
    print()
    return v


def render_labels(verts, faces, cam, scores, size):
    img, drawn = render_attributes(verts, faces, cam, scores, size, size)
    return img.argmax(-1), drawn


def losses(net, faces, nbrs, edges, batch, a, gen):
    img, v2, cam, depth, lab_in, lab_loss, real = batch
    _, vlogits, _, off = net.forward_parts(img, v2, cam)
    v3 = v2 + off
    d, _ = depth_l1(v3, faces, cam, depth)
    gt_s, mask_s = sample_ground_truth(depth, cam, a.samples, gen)
    c, _ = chamfer(sample_mesh(v3, faces, a.samples, gen), gt_s, mask_s)
    lap = laplacian(v3, nbrs)
    edge = edge_length(v3, edges)
    probs = torch.softmax(vlogits, dim=-1)
    # The Dice term trains the class logits only: through the rasterizer it would also
    # move vertices to grow or shrink a class's area, which the geometry terms then fight.
    pimg, drawn = render_attributes(v3.detach(), faces, cam, probs, a.loss_size, a.loss_size)
    dice, _ = dice_loss(pimg, lab_loss, drawn & (lab_loss > 0), DICE_CLASS_WEIGHTS)
    llap = logit_laplacian(vlogits, nbrs)
    sq = a.squared_scale
    total = (WEIGHTS["depth"] * d + sq * WEIGHTS["chamfer"] * c + WEIGHTS["laplacian"] * lap
             + sq * WEIGHTS["edge"] * edge + SEM_WEIGHTS["dice"] * dice + a.logit_laplacian_weight * llap)
    return total, {"depth": d.item(), "chamfer": c.item(), "dice": dice.item(), "logit_lap": llap.item()}


@torch.no_grad()
def evaluate(net, ds, faces, a):
    """Validation: IoU of the rendered labels of Geo Refine (the sampled 2D logits on the
    refined mesh) and Sem Refine (the stage's logits on its mesh), and both meshes' depth
    L1 (relative), over every sample (class-textured ones recoloured with a fixed seed)."""
    net.eval()
    vgen = torch.Generator().manual_seed(12345)
    conf = {"geo_refine": torch.zeros(5, 5, dtype=torch.int64), "sem_refine": torch.zeros(5, 5, dtype=torch.int64)}
    dsum = {"geo_refine": 0.0, "sem_refine": 0.0}
    for s in range(0, len(ds), 16):
        idx = list(range(s, min(s + 16, len(ds))))
        img, v2, cam, depth, lab_in, lab_loss, real = ds.batch(idx)
        img = recolour(img, lab_in, real, vgen)
        _, vlogits, sampled, off = net.forward_parts(img, v2, cam)
        for key, v, lg in (("geo_refine", v2, sampled), ("sem_refine", v2 + off, vlogits)):
            pred, drawn = render_labels(v, faces, cam, torch.softmax(lg, -1), a.loss_size)
            y = torch.where(drawn, lab_loss, torch.zeros_like(lab_loss))
            conf[key] += confusion(pred.flatten(), y.flatten())
            dsum[key] += depth_l1(v, faces, cam, depth)[1].sum().item()
    net.train()
    net.segmenter.eval()
    return {k: iou_of(c) for k, c in conf.items()}, {k: v / len(ds) for k, v in dsum.items()}


def edges_of(faces):
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return torch.unique(torch.sort(e, dim=1).values, dim=0)


def main():
    a = parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    run = Path(a.run)
    run.mkdir(parents=True, exist_ok=True)
    refiner, nbrs = load_refiner(a.refine_onnx)
    seg = Segmenter(a.segmenter_width, 2)
    print("segmenter:", load_segmenter_weights(seg, a.segmenter_onnx), "tensors from", a.segmenter_onnx)
    seg.eval()
    for p in seg.parameters():
        p.requires_grad_(False)
    net = SemRefineNet(seg, nbrs, a.segmenter_width)
    train = SemSet([Path(a.data) / "train", *a.extra_train], a.loss_size)
    val = SemSet([Path(a.data) / "val", *a.extra_val], a.loss_size)
    tag = hashlib.sha256(Path(a.refine_onnx).read_bytes()).hexdigest()[:12]
    train.refined = refined_vertices(refiner, train, run, f"train-{tag}")
    val.refined = refined_vertices(refiner, val, run, f"val-{tag}")
    faces = train.ex.faces
    edges = edges_of(faces)
    params = [p for p in net.stage.parameters()]
    offset_head = {id(p) for p in net.stage.offset.parameters()}
    print(f"{len(train)} training, {len(val)} validation samples; stage {sum(p.numel() for p in params)} parameters")
    if a.export_only:
        history = json.loads((run / "history.json").read_text())
        return export(a, net, run, val, history, refiner)
    # The offset head learns at a tenth of the rate: the refined mesh it starts from is
    # already the refinement network's optimum, and at the full rate the first batches'
    # offsets made the validation depth L1 worse (first run: 0.0219 -> 0.0303 after one epoch).
    if a.init_stage:
        net.stage.load_state_dict(torch.load(a.init_stage))
        print(f"stage weights from {a.init_stage}")
    groups = [{"params": [p for p in params if id(p) not in offset_head], "lr": a.lr}]
    if a.offset_lr_factor > 0:
        groups.append({"params": [p for p in params if id(p) in offset_head], "lr": a.lr * a.offset_lr_factor})
    else:
        # Sem Refine keeps the refined geometry: the offset head is zero (also when the
        # stage comes from a run that trained it) and stays so.
        for p in net.stage.offset.parameters():
            p.data.zero_()
            p.requires_grad_(False)
    opt = torch.optim.Adam(groups, amsgrad=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.epochs)
    iou0, d0 = evaluate(net, val, faces, a)
    print(f"validation before training: {json.dumps(iou0)} depth {d0}", flush=True)
    history = [{"epoch": 0, "val_iou": iou0, "val_depth": d0, "minutes": 0.0}]
    # Model selection includes the stage as it starts (epoch 0: with zero heads exactly
    # Geo Refine), so a run whose epochs all do worse ships no worse than that; `export`
    # rebuilds that stage, best.pt holds the best later epoch.
    best = history[0]
    t0 = time.time()
    for epoch in range(1, a.epochs + 1):
        net.train()
        net.segmenter.eval()
        perm = torch.randperm(len(train), generator=gen).tolist()
        sums, nb = {}, 0
        for s in range(0, len(perm) - a.batch + 1, a.batch):
            idx = perm[s : s + a.batch]
            img, v2, cam, depth, lab_in, lab_loss, real = train.batch(idx)
            img = photometric(recolour(img, lab_in, real, gen), gen, blur_fraction=0)
            loss, parts = losses(net, faces, nbrs, edges, (img, v2, cam, depth, lab_in, lab_loss, real), a, gen)
            if not torch.isfinite(loss):
                print("non-finite loss, batch skipped")
                continue
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for p in params if p.requires_grad], 10.0)
            opt.step()
            nb += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            sums["loss"] = sums.get("loss", 0.0) + loss.item()
            if nb % 40 == 0:
                print(f"  epoch {epoch} batch {nb}: {json.dumps({k: round(v / nb, 4) for k, v in sums.items()})}", flush=True)
        sched.step()
        iou, dl = evaluate(net, val, faces, a)
        minutes = (time.time() - t0) / 60
        rec = {"epoch": epoch, "train": {k: v / max(nb, 1) for k, v in sums.items()}, "val_iou": iou,
               "val_depth": dl, "minutes": minutes}
        history.append(rec)
        print(f"epoch {epoch}: sem {json.dumps({k: round(v, 3) for k, v in iou['sem_refine'].items()})} "
              f"(geo {iou['geo_refine']['miou']:.3f}), depth sem {dl['sem_refine']:.4f} geo {dl['geo_refine']:.4f}, "
              f"{minutes:.1f} min", flush=True)
        if iou["sem_refine"]["miou"] > best["val_iou"]["sem_refine"]["miou"]:
            best = rec
            torch.save(net.stage.state_dict(), run / "best.pt")
        (run / "history.json").write_text(json.dumps(history, indent=1))
        if minutes > a.time_budget_min:
            print(f"time budget reached after epoch {epoch}")
            break
    export(a, net, run, val, history, refiner)


class Exported(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image, vertices, camera):
        return self.net(image, vertices, camera)


def export(a, net, run, val, history, refiner):
    import onnx
    import onnxruntime

    best = max(history, key=lambda h: h["val_iou"]["sem_refine"]["miou"])
    if best["epoch"] == 0:
        # The stage as it started, as `main` built it: zero heads, or --init-stage's
        # weights with the offset head zeroed when it is frozen.
        if a.init_stage:
            net.stage.load_state_dict(torch.load(a.init_stage))
        if a.offset_lr_factor == 0:
            for p in net.stage.offset.parameters():
                p.data.zero_()
    else:
        net.stage.load_state_dict(torch.load(run / "best.pt"))
    net.eval()
    seg_meta = {p.key: p.value for p in onnx.load(str(a.segmenter_onnx)).metadata_props}
    ref_meta = {p.key: p.value for p in onnx.load(str(a.refine_onnx)).metadata_props}
    stamp = time.strftime("%Y%m%d")
    model_id = f"terrainmesh-segment-v2-w{a.segmenter_width}-sem-e{best['epoch']}-{stamp}"
    out = run / "terrainmesh-segment.onnx"
    img, v2, cam, *_ = val.batch([0])
    torch.onnx.export(Exported(net).eval(), (img, v2, cam), str(out),
                      input_names=["image", "vertices", "camera"],
                      output_names=["logits", "vertex_logits", "vertex_offsets"],
                      opset_version=17, dynamo=False, do_constant_folding=True)
    m = onnx.load(str(out))
    props = {
        "terrainmesh.model_id": model_id,
        "terrainmesh.contract": CONTRACT,
        "terrainmesh.input_contract": "terrainmesh-refine/3",
        "terrainmesh.input_size": "256",
        "terrainmesh.output_stride": "4",
        "terrainmesh.grid_n": str(int(round(v2.shape[1] ** 0.5))),
        "terrainmesh.channels": seg_meta.get("terrainmesh.channels", ""),
        "terrainmesh.classes": ",".join(CLASSES),
        "terrainmesh.segmenter": seg_meta["terrainmesh.model_id"],
        "terrainmesh.trained_on_refinement": ref_meta["terrainmesh.model_id"],
        "terrainmesh.vertices": "the refined mesh's vertices, camera frame, in units of the depth "
                                "scale (terrainmesh-refine/3); vertex_offsets in the same units",
    }
    del m.metadata_props[:]
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    sess = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    drift = 0.0
    with torch.no_grad():
        for i in range(0, len(val), max(1, len(val) // 6)):
            img, v2, cam, *_ = val.batch([i])
            ref = net(img, v2, cam)
            got = sess.run(None, {"image": img.numpy(), "vertices": v2.numpy(), "camera": cam.numpy()})
            drift = max(drift, max(float(np.abs(r.numpy() - g).max()) for r, g in zip(ref, got)))
    print(f"onnxruntime vs PyTorch: max |diff| {drift:.2e}")
    if drift > 1e-4:
        raise SystemExit("exported model disagrees with PyTorch")
    params = sum(p.numel() for p in net.parameters())
    stage_params = sum(p.numel() for p in net.stage.parameters())
    fixture = Path(a.fixture)
    if (fixture / "inputs.npy").exists() and not a.no_ship:
        fx = [torch.from_numpy(np.load(fixture / f)) for f in ("inputs.npy", "vertices.npy", "camera.npy")]
        with torch.no_grad():
            # The stage's vertex input: the refinement network's output on the fixture,
            # as in a worker (the fixture's init vertices plus PyTorch's offsets), kept
            # beside the outputs so the Rust test gives tract the same input even after
            # another refinement model rewrites offsets_torch.npy.
            offsets = np.load(fixture / "offsets_torch.npy")
            refined = fx[1] + torch.from_numpy(offsets)
            logits2d, vlogits, offs = net(fx[0], refined, fx[2])
        np.save(fixture / "sem_input_offsets_torch.npy", offsets)
        np.save(fixture / "segment_logits_torch.npy", logits2d.numpy().astype(np.float32))
        np.save(fixture / "sem_vertex_logits_torch.npy", vlogits.numpy().astype(np.float32))
        np.save(fixture / "sem_vertex_offsets_torch.npy", offs.numpy().astype(np.float32))
        (fixture / "segment_model_id.txt").write_text(model_id + "\n")
        print(f"fixture outputs written to {fixture}")
    manifest = {
        "model_id": model_id,
        "file": "terrainmesh-segment.onnx",
        "contract": CONTRACT,
        "input_contract": "terrainmesh-refine/3",
        "parameters": params,
        "stage_parameters": stage_params,
        "segmenter": seg_meta["terrainmesh.model_id"],
        "trained_on_refinement": ref_meta["terrainmesh.model_id"],
        "command": "training/.venv/bin/python training/train_sem_refine.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items()
            if k not in ("no_ship", "ship", "export_only", "fixture", "note") and v is not None),
        "note": a.note,
        "loss_weights": {**WEIGHTS, **SEM_WEIGHTS, "logit_laplacian": a.logit_laplacian_weight,
                         "squared_scale": a.squared_scale},
        "dice_class_weights": DICE_CLASS_WEIGHTS.tolist(),
        "selected_epoch": best["epoch"],
        "validation_iou": best["val_iou"],
        "validation_depth_l1_relative": best["val_depth"],
        "onnxruntime_vs_pytorch_max_abs": drift,
        "machine": "2-core AMD EPYC dev host, CPU only",
        "history": history,
    }
    seg_manifest = Path(a.ship).parent / "segment-manifest.json"
    # The segmenter's own manifest: its run's (train_segmenter.py writes one beside the
    # ONNX), else the one the shipped model keeps when the segmenter is the shipped one.
    own_path = Path(a.segmenter_onnx).parent / "manifest.json"
    own = json.loads(own_path.read_text()) if own_path.exists() else {}
    if own.get("model_id") == seg_meta["terrainmesh.model_id"]:
        manifest["segmenter_manifest"] = own
    elif seg_manifest.exists():
        old = json.loads(seg_manifest.read_text())
        kept = old.get("segmenter_manifest", old) if old.get("contract") == CONTRACT else old
        if kept.get("model_id") == seg_meta["terrainmesh.model_id"]:
            manifest["segmenter_manifest"] = kept
    (run / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"{model_id}: {params} parameters ({stage_params} in the stage), best epoch {best['epoch']}")
    if not a.no_ship:
        ship = Path(a.ship)
        ship.write_bytes(out.read_bytes())
        manifest["sha256"] = hashlib.sha256(out.read_bytes()).hexdigest()
        manifest["bytes"] = out.stat().st_size
        seg_manifest.write_text(json.dumps(manifest, indent=1))
        print(f"shipped to {ship}")


if __name__ == "__main__":
    main()
