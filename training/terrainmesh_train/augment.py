"""Photometric augmentation shared by the trainers."""

import torch


def photometric(img, gen, blur_fraction=0.25):
    """Photometric augmentation of the RGB channels (on a copy): brightness, contrast,
    per-channel gain (white balance / hue shift), sensor noise, and a 3x3 blur on
    `blur_fraction` of the images (0: no blur, and no random draw for it, so a run without
    blur keeps its random stream). Geometry channels are untouched."""
    img = img.clone()
    b = img.shape[0]
    rgb = img[:, 0:3]
    u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=gen)
    mean = rgb.mean(dim=(1, 2, 3), keepdim=True)
    rgb = (rgb - mean) * u(0.7, 1.3, b, 1, 1, 1) + mean * u(0.7, 1.3, b, 1, 1, 1)
    rgb = rgb * u(0.9, 1.1, b, 3, 1, 1)
    rgb = rgb + 0.02 * torch.rand(b, 1, 1, 1, generator=gen) * torch.randn(rgb.shape, generator=gen)
    if blur_fraction > 0:
        blur = torch.rand(b, generator=gen) < blur_fraction
        if blur.any():
            rgb[blur] = torch.nn.functional.avg_pool2d(rgb[blur], 3, 1, 1, count_include_pad=False)
    img[:, 0:3] = rgb.clamp(0, 1)
    return img
