"""Part-mixed faces (issue 18): each part from another identity, blended across the boundaries.

Blend weights come from the template alone. For part p and vertex v, s_p(v) is the signed
Euclidean distance (template positions, mm) to the part's boundary: inside the part, the
distance to the nearest vertex of another part; outside, minus the distance to the nearest
vertex of p. The raw weight is smoothstep(s_p / band + 1/2), 1 deeper than band/2 inside the
part, 0 farther than band/2 outside, and the weights of all parts are divided by their sum at
every vertex. A vertex's own part has s_p > 0, so its raw weight is at least 1/2 and the sum is
never 0. A mixed face is sum_p w_p * (donor_p's face): its donor wherever w_p = 1.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

DEFAULT_BAND_MM = 8.0


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def blend_weights(verts: np.ndarray, part_ids: np.ndarray, n_parts: int, band_mm: float = DEFAULT_BAND_MM) -> np.ndarray:
    """(P, V) float64 weights, >= 0, summing to 1 at every vertex (see the module docstring).

    verts (V, 3) template positions mm; part_ids (V,) part index of each vertex.
    """
    if not band_mm > 0:
        raise ValueError("the band must be wider than 0 mm")
    verts = np.asarray(verts, np.float64)
    part_ids = np.asarray(part_ids)
    raw = np.zeros((n_parts, len(verts)))
    for p in range(n_parts):
        inside = part_ids == p
        if not inside.any():
            continue
        if inside.all():
            raw[p] = 1.0
            continue
        to_part, _ = cKDTree(verts[inside]).query(verts, k=1)
        to_rest, _ = cKDTree(verts[~inside]).query(verts, k=1)
        signed = np.where(inside, to_rest, -to_part)
        raw[p] = smoothstep(signed / band_mm + 0.5)
    return raw / raw.sum(0, keepdims=True)


def mixed_faces(faces: torch.Tensor, weights: torch.Tensor, donors: torch.Tensor) -> torch.Tensor:
    """faces (B, V, 3); weights (P, V); donors (M, P) indices into faces -> (M, V, 3):
    face m = sum_p weights[p] * faces[donors[m, p]]."""
    picked = faces[donors]  # (M, P, V, 3)
    return (picked * weights[None, :, :, None]).sum(1)


def part_mix(faces: torch.Tensor, weights: torch.Tensor, ratio: float, rng: np.random.Generator) -> torch.Tensor:
    """Replace a share ``ratio`` of the batch ``faces`` (B, V, 3) by part-mixed faces whose donors
    are drawn, per part, from the batch. Which faces and donors: from ``rng`` alone."""
    n = len(faces)
    count = int(round(ratio * n))
    if count == 0 or n < 2:
        return faces
    which = np.sort(rng.choice(n, size=count, replace=False))
    donors = rng.integers(0, n, size=(count, weights.shape[0]))
    out = faces.clone()
    out[torch.from_numpy(which)] = mixed_faces(faces, weights, torch.from_numpy(donors))
    return out


DONOR_COLORS = np.array([[0.85, 0.45, 0.35], [0.35, 0.55, 0.85], [0.45, 0.75, 0.40], [0.85, 0.75, 0.30]])


def mix_picture(template, faces: np.ndarray, mixes: np.ndarray, band_mm: float = DEFAULT_BAND_MM,
                size: int = 320) -> np.ndarray:
    """The picture of docs/shape-model.md: the donor faces (N, V, 3) mm in their own colours, then
    each mix (rows of ``mixes`` (M, P): a donor per part) shaded and coloured by its donors'
    blend weights, front and three-quarter views. Returns (H, W, 3) uint8."""
    from ..render import Camera, grid, render, side_by_side

    w = blend_weights(template.verts, template.part_ids, len(template.parts.names), band_mm)
    mixed = mixed_faces(torch.from_numpy(np.asarray(faces, np.float64)), torch.from_numpy(w),
                        torch.from_numpy(np.asarray(mixes))).numpy()
    bounds = np.stack([np.min(faces, (0, 1)), np.max(faces, (0, 1))])
    tiles = []
    for verts, colors in ([(f, np.tile(DONOR_COLORS[i % len(DONOR_COLORS)], (len(f), 1))) for i, f in enumerate(faces)]
                          + [(m, w.T @ DONOR_COLORS[np.asarray(row) % len(DONOR_COLORS)]) for m, row in zip(mixed, mixes)]):
        tiles.append(side_by_side([render(verts, template.tris, colors, Camera(view=v, width=size, height=size),
                                          bounds=bounds) for v in ("front", "three_quarter")], gap=0))
    return grid(tiles, len(faces))
