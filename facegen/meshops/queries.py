"""Exact point queries against a triangle soup: inside a closed mesh (winding number) and the
nearest surface point. Vectorized over all point-triangle pairs, for a few hundred points
against one closed body at a time (an eyeball, a tooth)."""

from __future__ import annotations

import numpy as np


def winding_numbers(points: np.ndarray, tris_xyz: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Generalized winding number of a closed triangle mesh at each point (van Oosterom and
    Strackee's solid angle): about 1 inside, 0 outside. points (N, 3), tris_xyz (T, 3, 3)."""
    points = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(points))
    step = max(1, chunk // max(len(tris_xyz), 1))
    for s in range(0, len(points), step):
        p = points[s : s + step, None, :]
        a, b, c = (tris_xyz[None, :, k] - p for k in range(3))  # (n, T, 3)
        la, lb, lc = (np.sqrt((x * x).sum(-1)) for x in (a, b, c))
        bxc = np.stack([b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1], b[..., 2] * c[..., 0] - b[..., 0] * c[..., 2],
                        b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0]], -1)
        det = (a * bxc).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[s : s + step] = np.arctan2(det, den).sum(1) / (2 * np.pi)
    return out


def closest_points(points: np.ndarray, tris_xyz: np.ndarray) -> np.ndarray:
    """(N, 3) the nearest point of the triangles (T, 3, 3) to each point (exact, Ericson's
    closest-point regions), vectorized over all pairs."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    a, b, c = (tris_xyz[None, :, k] for k in range(3))
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) > 1e-30, denom, 1e-30)
    v, w = vb / denom, vc / denom
    closest = a + ab * v[..., None] + ac * w[..., None]  # interior region
    eps = 1e-30

    def edge(mask, start, vec, t):
        nonlocal closest
        closest = np.where(mask[..., None], start + vec * np.clip(t, 0, 1)[..., None], closest)

    edge((vc <= 0) & (d1 >= 0) & (d3 <= 0), a, ab, d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, eps))
    edge((vb <= 0) & (d2 >= 0) & (d6 <= 0), a, ac, d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, eps))
    bc = c - b
    t_bc = (d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) > eps, (d4 - d3) + (d5 - d6), eps)
    edge((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b, bc, t_bc)
    closest = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, closest)
    closest = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, closest)
    closest = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, closest)
    nearest = np.linalg.norm(closest - p, axis=-1).argmin(1)
    return closest[np.arange(len(nearest)), nearest]
