"""What every procedural map of one atlas size reuses: the texels' surface points, the region
channels interpolated at each texel, and a coarse copy for the low-frequency fields.

Built once per (template, tile_px, gutter_px) by :func:`texel_surface` and kept by
``functools.lru_cache``, the three most recent (a surface holds several arrays the size of
its texel map).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from . import atlas as atlas_mod
from .regions import RegionGeometry, region_geometry

if TYPE_CHECKING:
    from ..template import Template

COARSE_TILE_PX = 256


@dataclass(frozen=True, eq=False)
class TexelSurface:
    """A texel map plus what every procedural map at that size reuses.

    points:    (3, N) float32 the texels' surface points, mm, one coordinate per row (for noise)
    channels:  (N, C) float32 the geometry channels interpolated at each texel
    theta:     (N,) float32 azimuth about the head's vertical axis, degrees in [0, 180]
               (0 = straight ahead, 90 = the ears, 180 = the back of the head)
    coarse:    the coarse TexelSurface low-frequency fields are computed on, or None (use this one)
    link:      (N,) intp coarse flat index of each texel's top-left bilinear corner (the others
               are +1, +W and +W+1, W the coarse atlas width) and (4, N) float32 weights of
               the four corners in that order, or None
    tri_order, tri_start: texels sorted by triangle and CSR offsets (T + 1,)
    tri_texel_mm: (T,) texel footprint per triangle, mm
    """

    tm: atlas_mod.TexelMap
    points: np.ndarray
    channels: np.ndarray
    theta: np.ndarray
    coarse: TexelSurface | None
    link: tuple[np.ndarray, np.ndarray] | None
    tri_order: np.ndarray
    tri_start: np.ndarray
    tri_texel_mm: np.ndarray

    def channel(self, name: str) -> np.ndarray:
        return self.channels[:, RegionGeometry.CHANNELS.index(name)]

    def upsample(self, coarse_values: np.ndarray) -> np.ndarray:
        """Coarse per-texel values (Nc, C) -> (N, C) at this surface's texels (bilinear in the atlas)."""
        if self.link is None:
            return coarse_values
        planes = self.upsample_planes(np.ascontiguousarray(np.asarray(coarse_values, dtype=np.float32).T))
        return np.ascontiguousarray(planes.T)

    def upsample_planes(self, coarse_planes: np.ndarray, sel: np.ndarray | None = None,
                        link: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Coarse per-texel values, one row a channel (C, Nc) -> (C, N) at this surface's texels,
        or (C, len(sel)) at the texels ``sel`` only (``link``: ``self.link_at(sel)``, if kept).

        Bilinear in the atlas: ((v0 w0 + v1 w1) + v2 w2) + v3 w3 in float32 at every texel, in
        blocks that stay in cache (a block's link entries are gathered with it); each texel on
        its own, so a subset gets the same values.
        """
        coarse_planes = np.asarray(coarse_planes, dtype=np.float32)
        if self.link is None:
            return coarse_planes if sel is None else coarse_planes[:, sel]
        assert self.coarse is not None
        h, w = self.coarse.tm.shape
        first, wts = link if link is not None else self.link
        at = sel if link is None else None  # the texels whose link entries to gather, if any
        n = len(first) if at is None else len(at)
        out = np.empty((len(coarse_planes), n), dtype=np.float32)
        images = np.zeros((len(coarse_planes), h * w + w + 1), dtype=np.float32)
        for image, plane in zip(images, coarse_planes):
            image[self.coarse.tm.index] = plane  # one plane at a time: 2-d fancy indexing is slower
        corners = [(img, img[1:], img[w:], img[w + 1:]) for img in images]
        term = np.empty(min(n, _UPSAMPLE_CHUNK), dtype=np.float32)
        for s in range(0, n, _UPSAMPLE_CHUNK):
            e = min(n, s + _UPSAMPLE_CHUNK)
            if at is None:
                k = first[s:e]
                w0, w1, w2, w3 = wts[0, s:e], wts[1, s:e], wts[2, s:e], wts[3, s:e]
            else:
                part = at[s:e]
                k = first.take(part)
                w0, w1, w2, w3 = (wts[j].take(part) for j in range(4))
            t = term[:e - s]
            for c, (v0, v1, v2, v3) in enumerate(corners):
                # mode="wrap" (the indices are in range) spares take its buffered copy of ``out``.
                acc = v0.take(k, out=out[c, s:e], mode="wrap")
                acc *= w0
                v1.take(k, out=t, mode="wrap")
                t *= w1
                acc += t
                v2.take(k, out=t, mode="wrap")
                t *= w2
                acc += t
                v3.take(k, out=t, mode="wrap")
                t *= w3
                acc += t
        return out

    def link_at(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The bilinear link (see ``link``) of the texels ``sel`` only."""
        assert self.link is not None
        first, wts = self.link
        return first[sel], wts[:, sel]


_UPSAMPLE_CHUNK = 32768


def texel_surface(template: Template, tile_px: int, gutter_px: int | None = None) -> TexelSurface:
    """The :class:`TexelSurface` of ``template`` at ``tile_px`` (gutter None: the atlas default).

    Above COARSE_TILE_PX it links to the surface at that size, where the low-frequency fields
    are computed once and upsampled."""
    gutter = atlas_mod.default_gutter(tile_px) if gutter_px is None else int(gutter_px)
    return _texel_surface(template, int(tile_px), gutter)


@functools.lru_cache(maxsize=3)
def _texel_surface(template: Template, tile_px: int, gutter: int) -> TexelSurface:
    geometry = region_geometry(template)
    tm = atlas_mod.texel_map(template, tile_px, gutter)
    coarse, link = None, None
    if tile_px > COARSE_TILE_PX:
        factor = tile_px / COARSE_TILE_PX
        coarse = texel_surface(template, COARSE_TILE_PX, int(np.ceil(gutter / factor)) + 2)
        link = _bilinear_link(tm, COARSE_TILE_PX)
    channels = tm.interpolate(template.tris, geometry.vertex)
    pos = tm.positions
    theta = np.degrees(np.arctan2(np.abs(pos[:, 0]), pos[:, 2] - geometry.head_center_z)).astype(np.float32)
    order = np.argsort(tm.tri, kind="stable")
    start = np.searchsorted(tm.tri[order], np.arange(len(template.tris) + 1))
    return TexelSurface(tm=tm, points=np.ascontiguousarray(pos.T), channels=channels.astype(np.float32),
                        theta=theta, coarse=coarse, link=link, tri_order=order, tri_start=start,
                        tri_texel_mm=atlas_mod.triangle_texel_mm(template, tile_px))


def _bilinear_link(tm: atlas_mod.TexelMap, coarse_tile: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear weights from a coarse atlas (coarse_tile high) to the texel centres of ``tm``:
    (N,) flat index of the top-left corner and (4, N) float32 corner weights."""
    h, w = tm.shape
    rows, cols = np.divmod(tm.index, w)
    f = coarse_tile / tm.tile_px
    x = (cols + 0.5) * f - 0.5
    y = (rows + 0.5) * f - 0.5
    wc, hc = 2 * coarse_tile, coarse_tile
    x0 = np.clip(np.floor(x).astype(np.int64), 0, wc - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, hc - 2)
    fx = np.clip(x - x0, 0, 1).astype(np.float32)
    fy = np.clip(y - y0, 0, 1).astype(np.float32)
    first = (y0 * wc + x0).astype(np.intp)  # corners: first, first + 1, first + wc, first + wc + 1
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    return first, wts
