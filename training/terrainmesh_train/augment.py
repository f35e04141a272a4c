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


def photometric_real(img, gen):
    """Photometric augmentation as real drone photos vary (on a copy), for renders whose
    colours are too clean: `photometric` (brightness, contrast, gain, sensor noise, blur on
    a quarter), then per image, each with its own probability,
    - gamma 0.7-1.4 (exposure curves, all images),
    - stronger white balance: per-channel gain 0.8-1.2 (half the images),
    - haze: a blend towards a bluish-grey airlight by 5-35 % (30 %),
    - cast shadows: a soft-edged half-plane or disc darkened to 45-80 % (30 %),
    - vignetting: corners darkened by up to 35 % (20 %).
    Geometry channels are untouched; values stay in [0, 1]."""
    img = photometric(img, gen, blur_fraction=0.25)
    b, _, h, w = img.shape
    rgb = img[:, 0:3]
    u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=gen)
    p = lambda frac: (torch.rand(b, generator=gen) < frac).float().view(b, 1, 1, 1)
    rgb = rgb.clamp(1e-4, 1) ** u(0.7, 1.4, b, 1, 1, 1)
    wb = p(0.5)
    rgb = rgb * (1 + wb * (u(0.8, 1.2, b, 3, 1, 1) - 1))
    haze = p(0.3) * u(0.05, 0.35, b, 1, 1, 1)
    air = u(0.6, 0.9, b, 1, 1, 1) * torch.tensor([0.95, 1.0, 1.08]).view(1, 3, 1, 1)
    rgb = rgb * (1 - haze) + air * haze
    ys = (torch.arange(h, dtype=torch.float32).view(1, h, 1) + 0.5) / h
    xs = (torch.arange(w, dtype=torch.float32).view(1, 1, w) + 0.5) / w
    ang = u(0, 2 * torch.pi, b, 1, 1)
    off = u(-0.4, 0.4, b, 1, 1)
    soft = u(0.01, 0.08, b, 1, 1)
    plane = (torch.cos(ang) * (xs - 0.5) + torch.sin(ang) * (ys - 0.5) - off) / soft
    cx, cy, rad = u(0, 1, b, 1, 1), u(0, 1, b, 1, 1), u(0.08, 0.3, b, 1, 1)
    disc = (rad - torch.sqrt((xs - cx) ** 2 + (ys - cy) ** 2)) / soft
    use_disc = (torch.rand(b, 1, 1, generator=gen) < 0.5).float()
    mask = torch.sigmoid(use_disc * disc + (1 - use_disc) * plane).unsqueeze(1)
    dark = u(0.45, 0.8, b, 1, 1, 1)
    rgb = rgb * (1 - p(0.3) * mask * (1 - dark))
    r2 = ((xs - 0.5) ** 2 + (ys - 0.5) ** 2).unsqueeze(1) / 0.5
    rgb = rgb * (1 - p(0.2) * u(0.1, 0.35, b, 1, 1, 1) * r2)
    img[:, 0:3] = rgb.clamp(0, 1)
    return img
