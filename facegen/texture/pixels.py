"""Atlas pixels: 8-bit sRGB encoding, shrinking a map in linear light, high-frequency energy."""

from __future__ import annotations

import functools

import numpy as np

from .skin import linear_to_srgb, srgb_to_linear


def to_srgb8(image: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] (H, W, C) -> sRGB-encoded uint8 (H, W, C).

    ``round(255 * linear_to_srgb(x))`` in float64; float32 input takes a table of the 255 float32
    values where that result steps up (the same bytes, about 6x faster; see _srgb8_steps).
    """
    a = np.asarray(image)
    if a.dtype == np.float32:
        base, step = _srgb8_steps()
        flat = a.reshape(-1)
        out = np.empty(flat.shape, dtype=np.uint8)
        for s in range(0, len(flat), _SRGB8_BLOCK):
            x = np.clip(flat[s:s + _SRGB8_BLOCK], 0.0, 1.0)
            if np.isnan(x).any():
                return _srgb8_reference(a)
            x += np.float32(0.0)  # -0.0 -> +0.0, so the sign bit is clear
            key = (x.view(np.uint32) >> np.uint32(_KEY_SHIFT)).astype(np.intp)
            level = base.take(key)
            level += x >= step.take(key)
            out[s:s + _SRGB8_BLOCK] = level
        return out.reshape(a.shape)
    return _srgb8_reference(a)


_SRGB8_BLOCK = 1 << 16


def _srgb8_reference(image: np.ndarray) -> np.ndarray:
    return np.round(linear_to_srgb(np.asarray(image, dtype=np.float64)) * 255.0).astype(np.uint8)


_KEY_SHIFT = 15  # buckets of float32 values by exponent and top 8 mantissa bits (0.4 % wide)


@functools.lru_cache(maxsize=1)
def _srgb8_steps() -> tuple[np.ndarray, np.ndarray]:
    """For each bucket of float32 values in [0, 1] (their bit pattern >> _KEY_SHIFT): the 8-bit
    value of its smallest member and the smallest float32 where the value steps up by one (inf
    where it does not in the bucket).

    The thresholds are found by bisection over float32 bit patterns with the float64 reference
    itself, so the table gives its bytes wherever the reference is monotone in x (it is: a 1 %
    step in x is never less than one 8-bit step, and no bucket holds two thresholds, checked
    here; tests/test_procedural_speed_equivalence.py compares the two on every bucket edge).
    """
    one = int(np.float32(1.0).view(np.uint32))

    def ref(bits: np.ndarray) -> np.ndarray:
        return _srgb8_reference(bits.astype(np.uint32).view(np.float32)).astype(np.int64)

    levels = np.arange(1, 256)
    lo = np.zeros(255, dtype=np.int64)  # ref(lo) < level
    hi = np.full(255, one, dtype=np.int64)  # ref(hi) >= level
    while (hi - lo > 1).any():
        mid = (lo + hi) // 2
        up = ref(mid) >= levels
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    thresholds = np.append(hi.astype(np.uint32).view(np.float32), np.float32(np.inf))  # thresholds[k - 1]: level k
    n_keys = (one >> _KEY_SHIFT) + 1
    first = np.arange(n_keys, dtype=np.int64) << _KEY_SHIFT
    last = np.minimum(first + (1 << _KEY_SHIFT) - 1, one)
    base = ref(first)
    if not (ref(last) - base <= 1).all() or not (np.diff(base) >= 0).all():
        raise AssertionError("sRGB encoding steps more than once in a bucket")
    step = thresholds[base]  # the threshold of level base + 1
    step = np.where(step.view(np.uint32) <= last.astype(np.uint32), step, np.float32(np.inf)).astype(np.float32)
    return base.astype(np.uint8), step


@functools.lru_cache(maxsize=1)
def _linear_of_srgb8() -> np.ndarray:
    return srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)


def from_srgb8(image: np.ndarray) -> np.ndarray:
    """sRGB-encoded uint8 (H, W, C) -> linear RGB float32 in [0, 1] (a 256-entry table of
    ``srgb_to_linear(v / 255)``)."""
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return _linear_of_srgb8().take(a)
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
