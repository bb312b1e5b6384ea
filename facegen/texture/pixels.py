"""Atlas pixels: 8-bit sRGB encoding, shrinking a map in linear light, high-frequency energy."""

from __future__ import annotations

import numpy as np

from .skin import linear_to_srgb, srgb_to_linear


def to_srgb8(image: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] (H, W, C) -> sRGB-encoded uint8 (H, W, C)."""
    return np.round(linear_to_srgb(np.asarray(image, dtype=np.float64)) * 255.0).astype(np.uint8)


def from_srgb8(image: np.ndarray) -> np.ndarray:
    """sRGB-encoded uint8 (H, W, C) -> linear RGB float32 in [0, 1]."""
    return srgb_to_linear(np.asarray(image, dtype=np.float64) / 255.0).astype(np.float32)


def downsample_atlas(image: np.ndarray, tile_px: int) -> np.ndarray:
    """Shrink a linear-RGB atlas (H, 2H, C) to (tile_px, 2 tile_px, C) float32, filtering in linear light.

    An integer factor is a box filter (each output texel the mean of its footprint, so gutters
    and islands mix only at their edges); any other factor is antialiased bilinear.
    """
    import torch
    import torch.nn.functional as F

    image = np.asarray(image, dtype=np.float32)
    h = image.shape[0]
    if tile_px == h:
        return image
    if h % tile_px == 0:
        f = h // tile_px
        return image.reshape(tile_px, f, 2 * tile_px, f, -1).mean((1, 3))
    t = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]
    t = F.interpolate(t, size=(tile_px, 2 * tile_px), mode="bilinear", antialias=True, align_corners=False)
    return t[0].numpy().transpose(1, 2, 0).clip(0, 1)


def high_frequency_energy(x: np.ndarray, scale: int) -> float:
    """Mean squared x - G_sigma(x), sigma = scale / 2 px, of an (H, W, 3) sRGB-encoded image."""
    from scipy import ndimage

    low = ndimage.gaussian_filter(np.asarray(x, np.float64), sigma=(scale / 2, scale / 2, 0), mode="nearest")
    return float(((x - low) ** 2).mean())
