"""Point geometry: closest points on triangles (the up-sampling matrices) and checked point arrays."""

from __future__ import annotations

import numpy as np


def closest_point_barycentric(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of the closest point on each triangle to each point.

    points, a, b, c: (N, 3) float64, mm: one query point and one triangle (corners a, b, c)
    per row. Returns (N, 3) float64 weights (wa, wb, wc), each >= 0, summing to 1, such
    that ``wa a + wb b + wc c`` is the point of the triangle nearest to the query.

    Classifies each query into the triangle's Voronoi regions (3 corners, 3 edges, the
    interior), as in Ericson, Real-Time Collision Detection, sec. 5.1.5. A degenerate
    (zero-area) triangle falls back to its nearest corner or edge.
    """
    p = np.asarray(points, dtype=np.float64)
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    out = np.empty((len(p), 3))
    # Interior first; the regions below override it in reverse order of precedence.
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
    out[:] = np.stack([1.0 - v - w, v, w], axis=1)

    def edge(mask: np.ndarray, num: np.ndarray, den: np.ndarray, i: int, j: int) -> None:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(np.where(den != 0, num / den, 0.0), 0.0, 1.0)
        row = np.zeros((mask.sum(), 3))
        row[:, i] = 1.0 - t[mask]
        row[:, j] = t[mask]
        out[mask] = row

    edge((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), d4 - d3, (d4 - d3) + (d5 - d6), 1, 2)  # edge BC
    edge((vb <= 0) & (d2 >= 0) & (d6 <= 0), d2, d2 - d6, 0, 2)  # edge AC
    out[(d6 >= 0) & (d5 <= d6)] = (0.0, 0.0, 1.0)  # corner C
    edge((vc <= 0) & (d1 >= 0) & (d3 <= 0), d1, d1 - d3, 0, 1)  # edge AB
    out[(d3 >= 0) & (d4 <= d3)] = (0.0, 1.0, 0.0)  # corner B
    out[(d1 <= 0) & (d2 <= 0)] = (1.0, 0.0, 0.0)  # corner A

    # Round-off can leave a weight a hair below zero in the interior branch.
    np.clip(out, 0.0, None, out=out)
    out /= out.sum(axis=1, keepdims=True)
    return out


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def checked_points(values, n: int, key: str, need: str = "") -> np.ndarray:
    """``values`` as (n, 3) float64, or BadInputError naming ``key``: not numbers, wrong shape, NaN/inf.

    ``need`` says in the message what requires n points (e.g. "the template 'x'").
    """
    from ..core.errors import BadInputError

    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadInputError("is not an array of numbers", key=key) from None
    if v.shape != (n, 3):
        raise BadInputError(f"has shape {v.shape}, {need or 'expected'} {(n, 3)}", key=key)
    check_finite(v, key)
    return v


def check_finite(v: np.ndarray, key: str) -> None:
    """BadInputError naming ``key`` and the first bad row if (V, 3) ``v`` holds NaN or inf (one
    sum shows it, NaN or inf - inf; only then is the row found)."""
    from ..core.errors import BadInputError

    if np.isfinite(v.sum()):
        return
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        bad = np.nonzero(~finite)[0]
        raise BadInputError(f"{len(bad)} vertices are not finite (NaN or inf), the first is {int(bad[0])}", key=key)


def kabsch(h: np.ndarray) -> np.ndarray:
    """The rotation R maximizing trace(R H) for H = sum x0c^T xc (3, 3): x ~ R x0."""
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T
