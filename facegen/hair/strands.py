"""Procedurally painted strand maps: the texture every hair card of a head samples.

The map holds ATLAS_COLUMNS card textures side by side (card c uses column c % ATLAS_COLUMNS,
v = 0 at its root, 1 at its tip). Each column is painted with thin strands: a Gaussian profile
across (0.5-1.4 px), a gentle wave, a length drawn per strand (the tips thin out), a brightness
per strand. Alpha is the strands' coverage (cards are alpha-masked at 0.5); the colour is the
head's hair colour (facegen.texture: the melanin pair of its albedo parameters, greyed as they
say) times the strand's brightness, in sRGB. The pattern depends on the style alone and is
painted once per process; a head's map is that pattern in its colour.
"""

from __future__ import annotations

import functools

import numpy as np

from .cards import ATLAS_COLUMNS

STRAND_PX = 256  # the map is STRAND_PX x STRAND_PX RGBA
STRANDS_PER_COLUMN = 34


@functools.lru_cache(maxsize=16)
def strand_pattern(style_name: str, px: int = STRAND_PX) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (px, px) float32 in [0, 1], shade (px, px) float32 ~1) for a style (fixed draw);
    image row 0 is the tips' end (v = 1)."""
    rng = np.random.default_rng([0x5354, sum(map(ord, style_name)), len(style_name)])
    w = px // ATLAS_COLUMNS
    v = (px - 1 - np.arange(px) + 0.5) / px  # v of each image row
    x = np.arange(w) + 0.5
    alpha = np.zeros((px, px), np.float32)
    shade = np.ones((px, px), np.float32)
    for col in range(ATLAS_COLUMNS):
        n = STRANDS_PER_COLUMN
        x0 = rng.uniform(1.0, w - 1.0, n)
        width = rng.uniform(0.5, 1.4, n)
        length = rng.uniform(0.55, 1.0, n)
        amp, freq, phase = rng.uniform(0.0, 1.5, n), rng.uniform(2.0, 6.0, n), rng.uniform(0, 2 * np.pi, n)
        bright = rng.uniform(0.75, 1.2, n)
        centre = x0[:, None] + amp[:, None] * np.sin(freq[:, None] * v[None, :] * 2 * np.pi + phase[:, None])  # (n, px)
        across = np.exp(-0.5 * ((x[None, None, :] - centre[:, :, None]) / width[:, None, None]) ** 2)  # (n, px, w)
        along = np.clip((length[:, None] - v[None, :]) / 0.12, 0.0, 1.0)  # fades over the last 12 % of its length
        cover = across * along[:, :, None]
        a = 1.0 - np.prod(1.0 - 0.95 * cover, axis=0)
        s = (cover * bright[:, None, None]).sum(0) / np.maximum(cover.sum(0), 1e-6)
        alpha[:, col * w : (col + 1) * w] = a
        shade[:, col * w : (col + 1) * w] = np.where(cover.sum(0) > 1e-3, s, 1.0)
    root_dark = (0.8 + 0.2 * v)[:, None]  # a little darker toward the root, where cards overlap
    shade = (shade * root_dark).astype(np.float32)
    alpha.flags.writeable = False
    shade.flags.writeable = False
    return alpha, shade


def strand_map(style_name: str, hair_rgb_linear, px: int = STRAND_PX) -> np.ndarray:
    """(px, px, 4) uint8 sRGB + alpha: the style's strands in the linear-RGB hair colour."""
    from ..texture.skin import linear_to_srgb

    levels, index, alpha8 = _quantized(style_name, px)
    # sRGB of (shade level x colour) once per level: a 3 x 256 table instead of a power per pixel
    table = np.round(linear_to_srgb(levels[:, None] * np.asarray(hair_rgb_linear, dtype=np.float64)[None, :]) * 255.0)
    out = np.empty((px, px, 4), np.uint8)
    out[..., :3] = table.astype(np.uint8)[index]
    out[..., 3] = alpha8
    return out


@functools.lru_cache(maxsize=16)
def _quantized(style_name: str, px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(shade levels (256,), each pixel's level index (px, px), alpha as uint8): the pattern in the
    form a head's colouring reads (0.2 % shade steps, below what 8-bit sRGB resolves)."""
    alpha, shade = strand_pattern(style_name, px)
    lo, hi = float(shade.min()), float(shade.max())
    levels = np.linspace(lo, hi, 256)
    index = np.round((shade - lo) / max(hi - lo, 1e-9) * 255).astype(np.intp)
    alpha8 = np.round(np.clip(alpha * 1.25, 0.0, 1.0) * 255.0).astype(np.uint8)
    for a in (levels, index, alpha8):
        a.flags.writeable = False
    return levels, index, alpha8
