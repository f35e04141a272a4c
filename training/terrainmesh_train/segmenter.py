"""The 2D segmenter: per-pixel logits of the 5 TerrainMesh classes (0 unknown, 1 ground,
2 vegetation, 3 building, 4 road) from the refinement network's own input tensor
(contract `terrainmesh-refine/3`: RGB, rendered init depth, EDT of the keypoints, keypoint
sigma, keypoint disagreement; 7 x 256 x 256), at a quarter of that resolution (64 x 64,
one logit cell per 8 x 8 pixels of a 512 px image).

The paper's segmenter (DeepLabv3-ResNet50, RGB only) is 40 M parameters; this one is a
small encoder-decoder (strides 2..32, transposed-convolution decoder with lateral 1x1
skips) so it fits beside the refinement network in a worker's per-keyframe budget on a
CPU. It sees the init mesh's depth as well as the colours: a building is a block above
its surroundings whatever its roof colour. Only ops tract runs (Conv, ConvTranspose,
BatchNormalization, Relu, Add).
"""

import torch
from torch import nn

CLASSES = ["unknown", "ground", "vegetation", "building", "road"]


def conv_bn(cin, cout, stride=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class Level(nn.Module):
    """Two 3x3 convolutions, the first with stride 2."""

    def __init__(self, cin, cout, depth):
        super().__init__()
        layers = [conv_bn(cin, cout, 2)] + [conv_bn(cout, cout) for _ in range(depth - 1)]
        self.body = nn.Sequential(*layers)

    def forward(self, x):
        return self.body(x)


class Up(nn.Module):
    """x2 transposed convolution of the coarser level plus a 1x1 lateral of the finer one,
    then a 3x3 convolution."""

    def __init__(self, c_coarse, c_fine, cout):
        super().__init__()
        self.up = nn.ConvTranspose2d(c_coarse, cout, 2, 2, bias=False)
        self.lateral = nn.Conv2d(c_fine, cout, 1, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.mix = conv_bn(cout, cout)

    def forward(self, coarse, fine):
        return self.mix(self.relu(self.bn(self.up(coarse) + self.lateral(fine))))


class Segmenter(nn.Module):
    def __init__(self, width=16, depth=2, in_channels=7, classes=5, rgb_only=False):
        super().__init__()
        # The RGB-only ablation takes the same tensor and multiplies the geometry channels
        # by zero, so it runs in the workers unchanged.
        mask = torch.ones(1, in_channels, 1, 1)
        if rgb_only:
            mask[:, 3:] = 0
        self.register_buffer("channel_mask", mask)
        self.rgb_only = rgb_only
        w = width
        self.l1 = Level(in_channels, w, depth)  # 128
        self.l2 = Level(w, 2 * w, depth)  # 64
        self.l3 = Level(2 * w, 4 * w, depth)  # 32
        self.l4 = Level(4 * w, 8 * w, depth)  # 16
        self.l5 = Level(8 * w, 8 * w, depth)  # 8
        self.u4 = Up(8 * w, 8 * w, 4 * w)  # 16
        self.u3 = Up(4 * w, 4 * w, 2 * w)  # 32
        self.u2 = Up(2 * w, 2 * w, 2 * w)  # 64
        self.head = nn.Conv2d(2 * w, classes, 1)

    def forward(self, x):
        return self.features(x)[0]

    def features(self, x):
        """The logits and the feature maps Sem Refine samples: (logits [B, 5, S/4, S/4],
        [decoder at stride 4, encoder at strides 8, 16, 32])."""
        if self.rgb_only:
            x = x * self.channel_mask
        f1 = self.l1(x)
        f2 = self.l2(f1)
        f3 = self.l3(f2)
        f4 = self.l4(f3)
        f5 = self.l5(f4)
        y = self.u4(f5, f4)
        y = self.u3(y, f3)
        y = self.u2(y, f2)
        return self.head(y), [y, f3, f4, f5]


def load_onnx_weights(net, path):
    """Copies an exported segmenter's weights (`train_segmenter.py`'s ONNX, or the segmenter
    inside a Sem Refine model such as the shipped `services/refine/model/terrainmesh-segment.onnx`)
    into `net` (same width and depth).

    The exporter folds each Conv + BatchNorm pair into one Conv with a bias; that pair gets
    the folded weights in its Conv and an identity BatchNorm (scale 1, shift = the folded
    bias, running mean 0, running variance 1 - eps). The network then computes exactly what
    the ONNX model computes in eval mode, but only while those BatchNorms stay in eval mode:
    `warm_start.freeze_batchnorm` keeps them there (their scale and shift still train). Returns the
    number of tensors copied."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    init = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    state = net.state_dict()
    new = {}
    # A Sem Refine model (contract terrainmesh-segment/2, train_sem_refine.py) holds the
    # segmenter under `net.segmenter`: its names carry that prefix.
    prefix = "net.segmenter."
    unprefixed = lambda name: name[len(prefix):] if name.startswith(prefix) else name  # noqa: E731
    for name, array in init.items():
        name = unprefixed(name)
        if name in state:  # tensors the exporter kept under their own names
            new[name] = torch.from_numpy(array.copy())
    for node in model.graph.node:
        if node.op_type != "Conv" or unprefixed(node.input[1]) in state:
            continue
        # "/l1/body/body.0/body.0.0/Conv" -> "l1.body.0.0"; "/u4/mix/mix.0/Conv" -> "u4.mix.0"
        scopes = node.name.strip("/").split("/")[:-1]
        # (in a Sem Refine export the scopes start with "net", then possibly "segmenter")
        while scopes and scopes[0] in ("net", "segmenter"):
            scopes = scopes[1:]
        conv = f"{scopes[0]}.{scopes[-1]}"
        head, index = conv.rsplit(".", 1)
        bn = f"{head}.{int(index) + 1}"
        weight = torch.from_numpy(init[node.input[1]].copy())
        bias = torch.from_numpy(init[node.input[2]].copy())
        if f"{conv}.weight" not in state or state[f"{conv}.weight"].shape != weight.shape:
            raise ValueError(f"{path}: {node.name} has no matching {conv}.weight {tuple(weight.shape)}")
        eps = dict(net.named_modules())[bn].eps
        new[f"{conv}.weight"] = weight
        new[f"{bn}.weight"] = torch.ones_like(bias)
        new[f"{bn}.bias"] = bias
        new[f"{bn}.running_mean"] = torch.zeros_like(bias)
        new[f"{bn}.running_var"] = torch.full_like(bias, 1.0 - eps)
    missing = [k for k in state if k not in new and not k.endswith("num_batches_tracked") and k != "channel_mask"]
    if missing:
        raise ValueError(f"{path}: no weights for {missing[:5]} ({len(missing)} tensors)")
    for k, v in new.items():
        state[k] = v
    net.load_state_dict(state)
    return len(new)

