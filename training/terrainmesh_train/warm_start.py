"""Warm start from a committed ONNX model: its weights go into a fresh `RefineNet`, so a
new training run begins where the previous model ended instead of from random weights.

The exporter folded every BatchNorm into the convolution before it, so a folded Conv
(weight W', bias b') comes back as the Conv with W' and a BatchNorm that is the identity
plus b' in eval mode (gamma 1, beta b', running mean 0, running variance 1 - eps). Such a
network must keep its BatchNorms in eval mode while training (`freeze_batchnorm`; their
gamma and beta still learn), otherwise batch statistics would replace the folded ones.

Input channels the old model did not have get zero weights, so the warm-started network
computes exactly what the old model did (checked against onnxruntime in
`tests/test_warm_start.py`) and learns to use the new channels from there.
"""

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn


def _initializers(model):
    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}


def module_path(name):
    """An initializer's `RefineNet` parameter path: the exporter's wrappers add one `net.`
    (plain graph) or two (`export_graph.TractGraph`) in front."""
    while name.startswith("net."):
        name = name[len("net."):]
    return name


def named_initializers(model):
    """The named (not folded) initializers by `RefineNet` path, e.g. `neighbours`."""
    return {module_path(k): v for k, v in _initializers(model).items() if k.startswith("net.")}


def _conv_modules(net):
    """Conv2d modules in the order the forward pass runs them, each with its BatchNorm."""
    convs = []
    stem = net.backbone.stem
    convs.append((stem[0], stem[1]))
    for layer in net.backbone.layers:
        for block in layer:
            convs.append((block.conv1, block.bn1))
            convs.append((block.conv2, block.bn2))
            if block.down is not None:
                convs.append((block.down[0], block.down[1]))
    return convs


def _linear_modules(net):
    """Linear modules in the order the forward pass runs them (GraphConv: w0 then w1)."""
    out = []
    for stage in net.stages:
        out.append(stage.bottleneck)
        for g in stage.gconvs:
            out.extend([g.w0, g.w1])
        out.append(stage.offset)
    return out


@torch.no_grad()
def load_onnx_weights(net, path):
    """Copies the weights of the ONNX model at `path` into `net` (same layout, possibly
    more input channels). Returns a short description of what was loaded."""
    model = onnx.load(str(path))
    init = _initializers(model)
    conv_nodes = [n for n in model.graph.node if n.op_type == "Conv"]
    convs = _conv_modules(net)
    levels = len(net.backbone.channels)
    # A TractGraph export (export_graph.py) adds one 1x1 convolution per stage and level
    # after the backbone's: the bottleneck's columns for that level
    projections = conv_nodes[len(convs):]
    if len(projections) not in (0, levels * len(net.stages)):
        raise ValueError(f"{path}: {len(conv_nodes)} Conv nodes, the network has {len(convs)} "
                         f"(+ {levels * len(net.stages)} in the exported graph's form)")
    for node, (conv, bn) in zip(conv_nodes, convs):
        w = torch.from_numpy(init[node.input[1]].copy())
        b = torch.from_numpy(init[node.input[2]].copy())
        if w.shape[0] != conv.weight.shape[0] or w.shape[2:] != conv.weight.shape[2:]:
            raise ValueError(f"{node.name}: weight {tuple(w.shape)} vs {tuple(conv.weight.shape)}")
        cin = w.shape[1]
        if cin > conv.weight.shape[1]:
            raise ValueError(f"{node.name}: {cin} input channels, the network has fewer")
        conv.weight.zero_()
        conv.weight[:, :cin] = w
        bn.weight.fill_(1.0)
        bn.bias.copy_(b)
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)
    linears = _linear_modules(net)
    if projections:
        for i, stage in enumerate(net.stages):
            parts = []
            for level, node in enumerate(projections[i * levels : (i + 1) * levels]):
                w = torch.from_numpy(init[node.input[1]].copy())
                want = (stage.bottleneck.out_features, net.backbone.channels[level], 1, 1)
                if tuple(w.shape) != want:
                    raise ValueError(f"{node.name}: weight {tuple(w.shape)}, stage {i} level {level} needs {want}")
                parts.append(w[:, :, 0, 0])
            stage.bottleneck.weight.copy_(torch.cat(parts, dim=1))
        bottlenecks = {id(stage.bottleneck) for stage in net.stages}
        linears = [lin for lin in linears if id(lin) not in bottlenecks]
    matmuls = [n for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in init]
    if len(matmuls) != len(linears):
        raise ValueError(f"{path}: {len(matmuls)} weight MatMuls, the network has {len(linears)}")
    for node, lin in zip(matmuls, linears):
        w = torch.from_numpy(init[node.input[1]].copy()).T
        if w.shape != lin.weight.shape:
            raise ValueError(f"{node.name}: weight {tuple(w.shape)} vs {tuple(lin.weight.shape)}")
        lin.weight.copy_(w)
    names = dict(net.named_parameters())
    biases = 0
    for name, value in named_initializers(model).items():
        if name.endswith(".bias"):
            names[name].copy_(torch.from_numpy(value.copy()))
            biases += 1
    meta = {p.key: p.value for p in model.metadata_props}
    form = f", bottlenecks from {len(projections)} level convolutions" if projections else ""
    return f"{meta.get('terrainmesh.model_id', path)}: {len(convs)} convs, {len(linears)} linears, {biases} biases{form}"


def freeze_batchnorm(net):
    """Puts every BatchNorm into eval mode (running statistics), keeping the rest as is."""
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()


def refine_net_from_onnx(path):
    """A RefineNet with an exported refinement model's layout (width and stages from its
    metadata, neighbours from its initializers) and weights; BatchNorm frozen (identity
    after the exporter's folding), so train mode computes what the export does. Returns
    (net, metadata)."""
    from .model import RefineNet

    m = onnx.load(str(path))
    meta = {p.key: p.value for p in m.metadata_props}
    width = int(meta["terrainmesh.backbone"].split("width ")[1].split(",")[0])
    stages = int(meta["terrainmesh.stages"])
    nbrs = torch.from_numpy(named_initializers(m)["neighbours"].astype(np.int64))
    net = RefineNet(nbrs, width=width, hidden=32, stages=stages)
    load_onnx_weights(net, path)
    net.train()
    freeze_batchnorm(net)
    return net, meta
