"""Freckles and moles: round spots of melanin placed at random points of the surface.

Spots are placed on triangles (density by area and region) and drawn on the texels of the
triangles they reach, found through the surface's triangle-to-texel index and a KD-tree over
the triangle centroids.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .noise import smoothstep
from .params import AlbedoParams
from .regions import RegionGeometry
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
           strengths: np.ndarray) -> np.ndarray:
    """Sum over round spots of strength * smoothstep(r, r / 2, distance), per texel (N,) float32.

    A spot smaller than its texels is widened to 0.7 texel with its strength scaled by the area
    ratio, so small spots fade instead of aliasing.
    """
    out = np.zeros(len(surf.tm.index), dtype=np.float32)
    if len(centres) == 0:
        return out
    texel_mm = surf.tri_texel_mm[tri]
    r = np.maximum(radii, 0.7 * texel_mm)
    strengths = strengths * (radii / r) ** 2
    near = g.tri_tree.query_ball_point(centres, r + g.tri_reach.max())
    spot = np.repeat(np.arange(len(centres)), [len(x) for x in near])
    cand = np.fromiter((t for x in near for t in x), dtype=np.int64, count=len(spot))
    ok = np.linalg.norm(g.tri_centroid[cand] - centres[spot], axis=1) < r[spot] + g.tri_reach[cand]
    spot, cand = spot[ok], cand[ok]
    starts, stops = surf.tri_start[cand], surf.tri_start[cand + 1]
    counts = stops - starts
    total = int(counts.sum())
    if total == 0:
        return out
    # Expand each (spot, triangle) pair into the triangle's texels.
    pair = np.repeat(np.arange(len(cand)), counts)
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    texel = surf.tri_order[starts[pair] + within]
    s = spot[pair]
    d = np.linalg.norm(surf.tm.positions[texel] - centres[s].astype(np.float32), axis=1)
    value = strengths[s] * smoothstep(r[s], 0.5 * r[s], d)
    out += np.bincount(texel, weights=value, minlength=len(out)).astype(np.float32)
    return out


def freckles_and_moles(surf: TexelSurface, g: RegionGeometry, template: Template, p: AlbedoParams) -> np.ndarray:
    """Log-melanin increments (N,) float32 of freckles (sun-exposed face) and moles (face, neck).

    Freckles: Poisson(900 x density) spots of radius 0.3-2 mm (log-normal around 0.6 mm), on
    the nose, cheeks and forehead. Moles: ``p.moles`` spots of radius 0.6-2 mm anywhere but
    the ears and lips, much darker.
    """
    rng = np.random.default_rng([p.noise_seed, 7])
    vch = g.vertex
    idx = {name: k for k, name in enumerate(RegionGeometry.CHANNELS)}
    tris = template.tris
    out = np.zeros(len(surf.tm.index), dtype=np.float32)
    if p.freckles > 0:
        region_v = np.clip(vch[:, idx["nose"]] + np.exp(-0.5 * (vch[:, idx["cheek_d"]] / 30.0) ** 2)
                           + 0.6 * vch[:, idx["forehead"]], 0, 1) * vch[:, idx["face"]]
        region_v *= vch[:, idx["lip_sd"]] > 1.0
        count = int(rng.poisson(900.0 * p.freckles))
        tri, centres = _sample_on_surface(rng, template, g, region_v[tris].mean(1), count)
        radii = np.clip(rng.lognormal(np.log(0.6), 0.4, len(tri)), 0.3, 2.0)
        strengths = rng.uniform(0.2, 0.8, len(tri)) * region_v[tris[tri]].mean(1)
        out += _spots(surf, g, tri, centres, radii, strengths)
    if p.moles:
        allowed = (vch[:, idx["ears"]] < 0.1) & (vch[:, idx["lip_sd"]] > 2.0)
        tri, centres = _sample_on_surface(rng, template, g, allowed[tris].all(1).astype(np.float64), p.moles)
        out += _spots(surf, g, tri, centres, rng.uniform(0.6, 2.0, len(tri)), rng.uniform(1.2, 2.3, len(tri)))
    return out
