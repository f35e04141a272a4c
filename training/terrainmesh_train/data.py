"""Loads the arrays written by `terrainmesh dataset export-training` (contract
`terrainmesh-refine/3`: vertices and, here, ground-truth depth in units of each sample's
depth scale `scale_m`)."""

import json
from pathlib import Path

import numpy as np
import torch


def downsample_depth(depth_cm, factor):
    """Depth [N, H, W] in cm -> metres at 1/factor resolution: the mean of the 2x2
    pixels around each low-resolution pixel centre, where all four have data."""
    if factor == 1:
        return depth_cm.astype(np.float32) / 100.0
    if factor % 2:
        raise ValueError("loss resolution factor must be even")
    a = factor // 2 - 1
    n, h, w = depth_cm.shape
    blocks = [
        depth_cm[:, a + dy :: factor, a + dx :: factor][:, : h // factor, : w // factor]
        for dy in (0, 1)
        for dx in (0, 1)
    ]
    stack = np.stack(blocks).astype(np.float32) / 100.0
    valid = (stack > 0).all(axis=0)
    return np.where(valid, stack.mean(axis=0), 0.0).astype(np.float32)


def export_dirs(roots):
    """The export folders under `roots` (one folder or a list), in the order ExportSet
    loads them: each root's folders sorted by name, roots in the order given. A root that
    is itself an export (it holds meta.json) is taken as it is; a root with no export in
    it is an error, never skipped."""
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    out = []
    for r in map(Path, roots):
        found = [r] if (r / "meta.json").is_file() else sorted(p.parent for p in r.glob("*/meta.json"))
        if not found:
            raise FileNotFoundError(f"no exports in or under {r}: run training/make_data.sh")
        out += found
    return out


class ExportSet:
    """All samples of the export folders under `root` (e.g. training/data/train, or a list
    of such folders)."""

    def __init__(self, root, loss_size):
        dirs = export_dirs(root)
        if not dirs:
            raise FileNotFoundError(f"no exports under {root}: run training/make_data.sh")
        self.sources = []
        inputs, verts, cams, depths, scales = [], [], [], [], []
        self.meta = None
        for d in dirs:
            meta = json.loads((d / "meta.json").read_text())
            if self.meta is None:
                self.meta = meta
            # Exports older than the `init` key were all made with the paper's init.
            meta.setdefault("init", "paper")
            for key in ("contract", "grid_n", "init", "input_size", "image_width", "image_height"):
                if meta[key] != self.meta[key]:
                    raise ValueError(f"{d}: {key} {meta[key]} differs from {self.meta[key]}")
            inputs.append(np.load(d / "inputs.npy", mmap_mode="r"))
            verts.append(np.load(d / "vertices.npy"))
            cams.append(np.load(d / "camera.npy"))
            scale = np.load(d / "scale_m.npy").astype(np.float32)
            scales.append(scale)
            factor = meta["image_width"] // loss_size
            # Ground truth in units of each sample's depth scale, like the vertices.
            depths.append(downsample_depth(np.load(d / "depth_cm.npy"), factor) / scale[:, None, None])
            self.sources.append((d.name, len(cams[-1])))
        self.faces = torch.from_numpy(np.load(dirs[0] / "faces.npy").astype(np.int64))
        self.inputs = np.concatenate(inputs)
        self.vertices = torch.from_numpy(np.concatenate(verts))
        self.camera = torch.from_numpy(np.concatenate(cams))
        self.depth = torch.from_numpy(np.concatenate(depths))
        self.scale_m = torch.from_numpy(np.concatenate(scales))

    def __len__(self):
        return len(self.camera)

    def batch(self, idx):
        idx = np.asarray(idx)
        return (
            torch.from_numpy(np.ascontiguousarray(self.inputs[np.sort(idx)]))[
                torch.from_numpy(np.argsort(np.argsort(idx)))
            ],
            self.vertices[idx],
            self.camera[idx],
            self.depth[idx],
        )


# Areas whose colours are real (photos, LiDAR colours, an orthophoto); every other area
# is textured from its classes.
REAL_COLOUR_AREAS = ("autzen", "france", "brighton")


def class_labels(root, n_samples):
    """Per sample of the ExportSet of `root` (a folder or a list; same order): its class ids at the input
    resolution (zeros where the flight has no `Semantics_5/`) and whether its colours are
    real."""
    from PIL import Image

    labels, real = [], []
    for d in export_dirs(root):
        meta = json.loads((d / "meta.json").read_text())
        flight = Path(meta["source"])
        size = meta["input_size"]
        step = meta["image_width"] // size
        is_real = any(a in d.name for a in REAL_COLOUR_AREAS)
        cache = {}
        for smp in meta["samples"]:
            f = smp["frame"]
            if f not in cache:
                path = flight / "Semantics_5" / f"{f}.png"
                if path.is_file():
                    lab = np.array(Image.open(path)).astype(np.int64)
                    cache[f] = lab[step // 2 :: step, step // 2 :: step][:size, :size]
                else:
                    cache[f] = np.zeros((size, size), np.int64)
            labels.append(cache[f])
            real.append(is_real)
    if len(labels) != n_samples:
        raise ValueError(f"{root}: {len(labels)} label images for {n_samples} samples")
    return torch.from_numpy(np.stack(labels)), torch.tensor(real)
