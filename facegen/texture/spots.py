"""Freckles and moles: round spots of melanin placed at random points of the surface.

Spots are placed on triangles (density by area and region) and drawn on the texels of the
triangles they reach, found through the surface's triangle-to-texel index and a KD-tree over
the triangle centroids.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .noise import smoothstep
from .params import AlbedoParams
from .regions import RegionGeometry, region_geometry
from .surface import TexelSurface

if TYPE_CHECKING:
    from ..template import Template


def _sample_on_surface(rng: np.random.Generator, template: Template, g: RegionGeometry, weights: np.ndarray, count: int):
    """``count`` random surface points, density proportional to triangle area x ``weights`` (T,).

    Returns (triangles (count,), points (count, 3) mm)."""
    w = g.tri_area * weights
    if count == 0 or w.sum() <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    tri = rng.choice(len(w), size=count, p=w / w.sum())
    bary = rng.dirichlet([1.0, 1.0, 1.0], size=count)
    corners = np.asarray(template.verts)[template.tris[tri]]
    return tri, np.einsum("nk,nkc->nc", bary, corners)


def _spots(surf: TexelSurface, g: RegionGeometry, tri: np.ndarray, centres: np.ndarray, radii: np.ndarray,
           strengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum over round spots of strength * smoothstep(r, r / 2, distance) at the texels they reach:
    (texels (K,) sorted, values (K,) float32); every other texel gets 0.

    A spot smaller than its texels is widened to 0.7 texel with its strength scaled by the area
    ratio, so small spots fade instead of aliasing. Each texel's terms are summed in float64 in
    spot order, then rounded to float32.
    """
    none = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
    if len(centres) == 0:
        return none
    texel_mm = surf.tri_texel_mm[tri]
    r = np.maximum(radii, 0.7 * texel_mm)
    strengths = strengths * (radii / r) ** 2
    # Unsorted: the order of a spot's triangles changes no texel's sum (a texel is in one triangle).
    near = g.tri_tree.query_ball_point(centres, r + g.tri_reach.max(), return_sorted=False)
    lengths = [len(x) for x in near]
    spot = np.repeat(np.arange(len(centres)), lengths)
    cand = np.fromiter(itertools.chain.from_iterable(near), dtype=np.int64, count=sum(lengths))
    # take(axis=0): a faster row gather than fancy indexing (the same rows).
    ok = np.linalg.norm(g.tri_centroid.take(cand, axis=0) - centres.take(spot, axis=0), axis=1) < r[spot] + g.tri_reach[cand]
    spot, cand = spot[ok], cand[ok]
    starts, stops = surf.tri_start[cand], surf.tri_start[cand + 1]
    counts = stops - starts
    total = int(counts.sum())
    if total == 0:
        return none
    # Expand each (spot, triangle) pair into the triangle's texels.
    pair = np.repeat(np.arange(len(cand)), counts)
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    texel = surf.tri_order[starts[pair] + within]
    s = spot[pair]
    d = np.linalg.norm(surf.tm.positions.take(texel, axis=0) - centres.astype(np.float32).take(s, axis=0), axis=1)
    value = strengths[s] * smoothstep(r[s], 0.5 * r[s], d)
    n = len(surf.tm.index)
    if total > n // 16:  # dense: one bin per texel
        sums = np.bincount(texel, weights=value, minlength=n)
        texels = np.flatnonzero(_marked(n, [texel]))
        return texels, sums[texels].astype(np.float32)
    texels, inverse = np.unique(texel, return_inverse=True)
    return texels, np.bincount(inverse, weights=value, minlength=len(texels)).astype(np.float32)


def _marked(n: int, texels: list[np.ndarray]) -> np.ndarray:
    """(n,) bool, True at every texel in ``texels``: their union, sorted by np.flatnonzero (a
    mask of the texel map is cheaper than sorting them)."""
    mark = np.zeros(n, dtype=bool)
    for t in texels:
        mark[t] = True
    return mark


def _sum_sparse(parts: list[tuple[np.ndarray, np.ndarray]], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sum sparse float32 texel values (each part's texels unique and sorted, all below ``n``) in
    part order, in float32."""
    parts = [pt for pt in parts if len(pt[0])]
    if not parts:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
    if len(parts) == 1:
        return parts[0]
    texels = np.flatnonzero(_marked(n, [t for t, _ in parts]))
    out = np.zeros(len(texels), dtype=np.float32)
    for t, v in parts:
        out[np.searchsorted(texels, t)] += v
    return texels, out


def freckle_and_mole_texels(surf: TexelSurface, g: RegionGeometry, template: Template,
                            p: AlbedoParams) -> tuple[np.ndarray, np.ndarray]:
    """Log-melanin increments of freckles (sun-exposed face) and moles (face, neck), sparse:
    (texels (K,) sorted, float32 values (K,)); every other texel's increment is 0.

    Freckles: Poisson(900 x density) spots of radius 0.3-2 mm (log-normal around 0.6 mm), on
    the nose, cheeks and forehead. Moles: ``p.moles`` spots of radius 0.6-2 mm anywhere but
    the ears and lips, much darker. Where both reach a texel its value is
    float32(freckles) + float32(moles).
    """
    rng = np.random.default_rng([p.noise_seed, 7])
    weights = _spot_weights(template)
    tris = template.tris
    parts = []
    if p.freckles > 0:
        region_v, region_t = weights.freckle_vertex, weights.freckle_tri
        count = int(rng.poisson(900.0 * p.freckles))
        tri, centres = _sample_on_surface(rng, template, g, region_t, count)
        radii = np.clip(rng.lognormal(np.log(0.6), 0.4, len(tri)), 0.3, 2.0)
        strengths = rng.uniform(0.2, 0.8, len(tri)) * region_v[tris[tri]].mean(1)
        parts.append(_spots(surf, g, tri, centres, radii, strengths))
    if p.moles:
        tri, centres = _sample_on_surface(rng, template, g, weights.mole_tri, p.moles)
        parts.append(_spots(surf, g, tri, centres, rng.uniform(0.6, 2.0, len(tri)), rng.uniform(1.2, 2.3, len(tri))))
    return _sum_sparse(parts, len(surf.tm.index))


def freckles_and_moles(surf: TexelSurface, g: RegionGeometry, template: Template, p: AlbedoParams) -> np.ndarray:
    """:func:`freckle_and_mole_texels` as a dense (N,) float32 array of log-melanin increments."""
    out = np.zeros(len(surf.tm.index), dtype=np.float32)
    texels, values = freckle_and_mole_texels(surf, g, template, p)
    out[texels] = values
    return out


@dataclass(frozen=True, eq=False)
class _SpotWeights:
    """Template-only placement weights: per vertex and triangle for freckles, per triangle for moles."""

    freckle_vertex: np.ndarray
    freckle_tri: np.ndarray
    mole_tri: np.ndarray


@functools.lru_cache(maxsize=4)
def _spot_weights(template: Template) -> _SpotWeights:
    g = region_geometry(template)
    vch = g.vertex
    idx = {name: k for k, name in enumerate(RegionGeometry.CHANNELS)}
    tris = template.tris
    region_v = np.clip(vch[:, idx["nose"]] + np.exp(-0.5 * (vch[:, idx["cheek_d"]] / 30.0) ** 2)
                       + 0.6 * vch[:, idx["forehead"]], 0, 1) * vch[:, idx["face"]]
    region_v *= vch[:, idx["lip_sd"]] > 1.0
    allowed = (vch[:, idx["ears"]] < 0.1) & (vch[:, idx["lip_sd"]] > 2.0)
    out = _SpotWeights(region_v, region_v[tris].mean(1), allowed[tris].all(1).astype(np.float64))
    for a in (out.freckle_vertex, out.freckle_tri, out.mole_tri):
        a.flags.writeable = False
    return out
