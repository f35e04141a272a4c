"""Exports a trained checkpoint to ONNX (contract `terrainmesh-refine/3`), checks it with
onnxruntime against PyTorch, writes the numerics fixture the Rust test compares with,
and writes the manifest beside the committed model.

    training/.venv/bin/python training/export.py [--run training/runs/default]
    training/.venv/bin/python training/export.py --from-onnx services/refine/model/terrainmesh-refine.onnx

The graph written is `export_graph.TractGraph`, the same function as the trained
`RefineNet` rewritten for tract; every check compares it with the plain `RefineNet`
(PyTorch), so the fixture's outputs are the training-time form's.

`--from-onnx` re-exports a committed model's weights (read back through the warm start)
with the current graph code, without its checkpoint: the model id, metadata and manifest
stay, the file's hash, size and graph note change, and the fixture is not rewritten but
checked: PyTorch on the weights read back must reproduce its stored outputs.
"""

import argparse
import datetime
import hashlib
import json
import os
import platform
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
import torch

from terrainmesh_train.data import ExportSet
from terrainmesh_train.export_graph import GRAPH, TractGraph
from terrainmesh_train.model import RefineNet
from terrainmesh_train.warm_start import load_onnx_weights, named_initializers

CONTRACT = "terrainmesh-refine/3"
NORMALIZATION = (
    "scale_m = median sparse depth; image[0:3] = RGB/255; image[3] = rendered init depth / scale_m "
    "(0 = not drawn); image[4] = EDT to the nearest sparse pixel in full-resolution pixels /20 "
    "clamped to [0, 2]; image[5] = sigma/depth of the nearest sparse point x50 clamped to [0, 2], "
    "-1 when the keyframe has no sigmas; image[6] = (depth of the nearest sparse point - init mesh "
    "depth at its pixel) / scale_m x10 clamped to [-3, 3] (0 where the mesh does not cover it); "
    "channels 0-4 made at the keyframe resolution and resampled "
    "bilinearly at output pixel centres; vertices and offsets in units of scale_m; "
    "camera = [fx/W, fy/H, cx/W, cy/H]"
)


class Exported(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, image, vertices, camera):
        out = self.net(image, vertices, camera)
        return out[-1] - vertices, out[0] - vertices


def export_graph(net, example, out):
    """Writes `TractGraph(net)` to `out` as ONNX (the committed inputs and outputs)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        Exported(TractGraph(net)).eval(),
        example,
        str(out),
        input_names=["image", "vertices", "camera"],
        output_names=["offsets", "offsets_stage1"],
        opset_version=17,
        dynamo=False,
        do_constant_folding=True,
    )


def ort_vs_torch(path, reference, batches):
    """Largest |onnxruntime on `path` - PyTorch `reference`| over both outputs."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    with torch.no_grad():
        for img, verts, cam in batches:
            ref = reference(img, verts, cam)
            got = sess.run(None, {"image": img.numpy(), "vertices": verts.numpy(), "camera": cam.numpy()})
            for r, g in zip(ref, got):
                worst = max(worst, float(np.abs(r.numpy() - g).max()))
    return worst


def machine():
    """The machine this export ran on, in words (the training ran on it too, unless the
    manifest's command says otherwise)."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()}-core {name}, CPU only"


def fixture_inputs(fixture):
    return tuple(torch.from_numpy(np.load(fixture / f)) for f in ("inputs.npy", "vertices.npy", "camera.npy"))


def reexport(a):
    """`--from-onnx`: the committed model's weights with the current graph code."""
    src = Path(a.from_onnx)
    src_sha = hashlib.sha256(src.read_bytes()).hexdigest()
    old = onnx.load(str(src))
    init = named_initializers(old)
    meta = {p.key: p.value for p in old.metadata_props}
    dims = [d.dim_value for d in old.graph.input[0].type.tensor_type.shape.dim]
    width = int(meta["terrainmesh.backbone"].split("width ")[1].split(",")[0])
    hidden = int(init["stages.0.bottleneck.bias"].shape[0])
    net = RefineNet(torch.from_numpy(init["neighbours"].astype(np.int64)), width=width,
                    hidden=hidden, stages=int(meta["terrainmesh.stages"]))
    if net.backbone.stem[0].in_channels != dims[1]:
        raise ValueError(f"{src}: {dims[1]} input channels, RefineNet has {net.backbone.stem[0].in_channels}")
    print(load_onnx_weights(net, src))
    net.eval()
    reference = Exported(net).eval()
    fixture = Path(a.fixture)
    example = fixture_inputs(fixture)
    # PyTorch on the weights read back must reproduce what the fixture stored at training
    # time: otherwise this is not the same model and must not keep its id
    with torch.no_grad():
        got = reference(*example)
    stored = [np.load(fixture / f) for f in ("offsets_torch.npy", "offsets_stage1_torch.npy")]
    drift = max(float(np.abs(g.numpy() - w).max()) for g, w in zip(got, stored))
    print(f"read-back PyTorch vs the fixture's stored outputs: max {drift:.2e}")
    if drift > 1e-6 or (fixture / "model_id.txt").read_text().strip() != meta["terrainmesh.model_id"]:
        raise SystemExit(f"{fixture} does not belong to {src}: re-export from the checkpoint instead")
    old_id = meta["terrainmesh.model_id"]
    retagged = a.init is not None and a.init != meta.get("terrainmesh.init", "paper")
    if retagged:
        if a.model_version is None:
            raise SystemExit("--init on --from-onnx changes what the model does: give it a new --model-version")
        # terrainmesh-refine-<version>-w.. -e.. -<date>: the version moves, the rest is the weights'.
        prefix = "terrainmesh-refine-"
        rest = old_id[len(prefix):].split("-", 1)
        if not old_id.startswith(prefix) or len(rest) != 2:
            raise SystemExit(f"model id {old_id}: not terrainmesh-refine-<version>-...")
        meta["terrainmesh.init"] = a.init
        meta["terrainmesh.model_id"] = f"{prefix}{a.model_version}-{rest[1]}"
    model_id = meta["terrainmesh.model_id"]
    old_worst = ort_vs_torch(src, reference, [example])
    out = Path(a.out)
    tmp = out.with_suffix(".tmp.onnx")
    export_graph(net, example, tmp)
    m = onnx.load(str(tmp))
    del m.metadata_props[:]
    for k, val_ in {**meta, "terrainmesh.graph": GRAPH}.items():
        e = m.metadata_props.add()
        e.key, e.value = k, val_
    m.producer_name = old.producer_name
    m.doc_string = old.doc_string
    onnx.checker.check_model(m)
    onnx.save(m, str(tmp))
    gen = torch.Generator().manual_seed(0)
    batches = [example] + [
        (torch.rand(example[0].shape, generator=gen), example[1] * (1 + 0.05 * torch.randn(example[1].shape, generator=gen)),
         example[2]) for _ in range(3)
    ]
    worst = ort_vs_torch(tmp, reference, batches)
    print(f"onnxruntime on the new graph vs PyTorch: max {worst:.2e} (old graph on the fixture: {old_worst:.2e})")
    if worst > 1e-5:
        tmp.unlink()
        raise SystemExit("the rewritten graph does not compute the trained function")
    tmp.replace(out)
    manifest_path = out.parent / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    if retagged:
        # Same weights, another init: the fixture's outputs stay valid (the network is the
        # same function), so only its model id moves with the model's.
        (fixture / "model_id.txt").write_text(model_id + "\n")
        manifest.setdefault("retagged_from", old_id)
        manifest.update({
            "model_id": model_id,
            "init": meta["terrainmesh.init"],
            "init_note": f"the weights of {old_id} (trained on the paper's init), refining the "
                         f"{meta['terrainmesh.init']} init: training/README.md",
        })
    manifest.update({
        "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "bytes": out.stat().st_size,
        "graph": GRAPH,
        "onnxruntime_vs_pytorch_max_abs": worst,
        "reexported": f"{a.command}: the same weights in the current graph; the fixture's "
                      "stored outputs reproduced, not rewritten",
    })
    # the file the checkpoint's export wrote, kept through any number of re-exports
    manifest.setdefault("checkpoint_export_sha256", src_sha)
    manifest_path.write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB), model id {model_id} (re-exported"
          + (f" from {old_id} with the {a.init} init)" if retagged else ")"))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--run", default="training/runs/default")
    p.add_argument("--checkpoint", default="best.pt")
    p.add_argument("--model-version", default=None,
                   help="the version in the model id (default v3: contract terrainmesh-refine/3's "
                        "first weights; v3tri: v3's weights refining the triangulation init)")
    p.add_argument("--init", choices=("paper", "triangulation"), default=None,
                   help="with --from-onnx: the initialization the re-exported model refines "
                        "(metadata terrainmesh.init; a change needs a new --model-version). "
                        "A checkpoint's export takes its training data's init")
    p.add_argument("--out", default="services/refine/model/terrainmesh-refine.onnx")
    p.add_argument("--fixture", default="services/refine/tests/fixtures/procedural",
                   help="export folder (from make_fixture.sh) to write PyTorch outputs into")
    p.add_argument("--command", default=None,
                   help="the command to record in the manifest (default: the training "
                        "command, or this re-export)")
    p.add_argument("--from-onnx", default=None,
                   help="re-export this committed model's weights with the current graph code")
    a = p.parse_args()
    if a.from_onnx:
        a.command = a.command or f"training/export.py --from-onnx {a.from_onnx}"
        return reexport(a)
    a.command = a.command or "bash training/train.sh"
    if a.init is not None:
        raise SystemExit("--init is for --from-onnx: a checkpoint's export takes its training data's init")
    run = Path(a.run)
    ck = torch.load(run / a.checkpoint, weights_only=False)
    args = ck["args"]
    net = RefineNet(ck["neighbours"], width=args["width"], hidden=args["hidden"], stages=args["stages"])
    net.load_state_dict(ck["model"])
    net.eval()
    model = Exported(net).eval()
    meta = ck["export_meta"]
    s, n = meta["input_size"], meta["grid_n"]
    v = n * n
    val = ExportSet(Path(args["data"]) / "val", args["loss_size"])
    img, verts, cam, _ = val.batch([0])
    out = Path(a.out)
    export_graph(net, (img, verts, cam), out)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d")
    epoch = ck["state"]["epoch"]
    # The exported checkpoint's own epoch (best.pt is saved at the best validation epoch;
    # a run selected by another measure exports that epoch's checkpoint).
    best = ck["state"]["history"][epoch - 1]
    size_tag = "" if s == 256 else f"-s{s}"
    model_id = f"terrainmesh-refine-{a.model_version or 'v3'}-w{args['width']}{size_tag}-e{best['epoch']}-{stamp}"
    m = onnx.load(str(out))
    props = {
        "terrainmesh.contract": CONTRACT,
        "terrainmesh.model_id": model_id,
        "terrainmesh.grid_n": str(n),
        "terrainmesh.input_size": str(s),
        "terrainmesh.init": meta.get("init", "paper"),
        "terrainmesh.stages": str(args["stages"]),
        "terrainmesh.backbone": f"ResNet-18 layout, width {args['width']}, "
        + (f"warm-started from {ck['warm_start']}" if ck.get("warm_start") else "trained from scratch"),
        "terrainmesh.normalization": NORMALIZATION,
        "terrainmesh.trained_on": ", ".join(name for name, _ in ck["train_sources"]),
        "terrainmesh.graph": GRAPH,
    }
    del m.metadata_props[:]
    for k, val_ in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, val_
    m.producer_name = "terrainmesh training/export.py"
    m.doc_string = "TerrainMesh learned refinement; contract in services/refine/src/contract.rs"
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    for inp in m.graph.input:
        dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
        print("input", inp.name, dims)
    for o in m.graph.output:
        print("output", o.name, [d.dim_value for d in o.type.tensor_type.shape.dim])

    worst = ort_vs_torch(out, model, [val.batch([i])[:3] for i in range(min(8, len(val)))])
    print(f"onnxruntime vs PyTorch on 8 validation samples: max |offset difference| {worst:.2e} (units of the depth scale)")

    fixture = Path(a.fixture)
    if (fixture / "inputs.npy").exists():
        fimg = torch.from_numpy(np.load(fixture / "inputs.npy"))
        fv = torch.from_numpy(np.load(fixture / "vertices.npy"))
        fc = torch.from_numpy(np.load(fixture / "camera.npy"))
        with torch.no_grad():
            o1, o2 = model(fimg, fv, fc)
        np.save(fixture / "offsets_torch.npy", o1.numpy().astype(np.float32))
        np.save(fixture / "offsets_stage1_torch.npy", o2.numpy().astype(np.float32))
        (fixture / "model_id.txt").write_text(model_id + "\n")
        print(f"fixture: PyTorch offsets written to {fixture} (mean |offset| {o1.abs().mean():.4f} of the depth scale)")
    else:
        print(f"no fixture inputs in {fixture}: run services/refine/tests/fixtures/make_fixture.sh", file=sys.stderr)

    hist = ck["state"]["history"]
    manifest = {
        "model_id": model_id,
        "file": out.name,
        "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "bytes": out.stat().st_size,
        "contract": CONTRACT,
        "init": meta.get("init", "paper"),
        "command": a.command,
        "train_args": args,
        "seed": args["seed"],
        "warm_start": ck.get("warm_start"),
        "epochs_trained": epoch,
        "selected_epoch": best["epoch"],
        "training_minutes": round(ck["state"]["elapsed_s"] / 60, 1),
        "machine": machine(),
        "torch": torch.__version__,
        "data": {
            "train": ck["train_sources"],
            "val": ck["val_sources"],
            "split": "by area: see training/make_data.sh",
            "points": "250-4000 (per flight, training/make_data.sh)",
        },
        "validation_relative_to_depth_scale": {
            "init_depth_l1": ck["baseline"]["depth"],
            "init_chamfer": ck["baseline"]["chamfer"],
            "refine_depth_l1": best["val_depth"],
            "refine_chamfer": best["val_chamfer"],
        },
        "history": hist,
        "onnxruntime_vs_pytorch_max_abs": worst,
        "graph": GRAPH,
        "normalization": NORMALIZATION,
    }
    (out.parent / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    docs = Path("training/docs")
    docs.mkdir(exist_ok=True)
    if (run / "curves.png").exists():
        shutil.copy(run / "curves.png", docs / "training_curves.png")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB), model id {model_id}")


if __name__ == "__main__":
    main()
