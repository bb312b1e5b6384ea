"""Vertex-subset decimation with UVs: a chain of coarser triangle meshes on the original vertices.

Each step is a half-edge collapse u -> v (quadric error, Garland and Heckbert 1997, evaluated at
v's own position): u disappears and its triangles take v. No vertex moves, so every level is a
subset of the fine mesh's vertices with new triangles, and any mesh on the same topology (every
generated head) gets its level k by indexing: one topology per level, morph targets carry over.

What is never collapsed, so the levels keep their UVs and their seams:

- ``fixed`` vertices (the caller's: those shared with another piece of the head, so pieces stay
  joined) and the mesh's open-boundary vertices;
- UV-seam vertices (a vertex with more than one UV around it): a vertex with one UV collapsed
  into a neighbour gives its triangles that neighbour's UV on the same side of any seam, so the
  texture stays put on both sides and nothing cracks;
- a collapse that would flip a triangle (in space or in UV), make a degenerate one or break the
  link condition (the mesh stays a manifold) is skipped.

Plain Python over a heap: about 10 us a candidate, a few seconds for a complete ICT head; callers
cache the result by content (facegen.assets.layout.lod_chain).
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.errors import BadInputError

FLIP_COS = 0.2  # a collapse may turn a triangle's normal by at most ~78 degrees
MIN_AREA_RATIO = 1e-3  # nor shrink a triangle below this share of its area before the collapse


@dataclass(frozen=True)
class Level:
    """One level of a decimation chain.

    tris:     (T, 3) int64 vertex indices (into the fine mesh's vertices)
    tri_uvs:  (T, 3) int64 UV indices (into the fine mesh's UVs)
    source:   (T,) int64 the fine triangle each one was (it keeps that triangle's orientation)
    """

    tris: np.ndarray
    tri_uvs: np.ndarray
    source: np.ndarray


def _quadrics(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(V, 10) area-weighted plane quadrics (a2 ab ac ad b2 bc bd c2 cd d2) summed per vertex."""
    a, b, c = (verts[tris[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    area = np.linalg.norm(n, axis=1)
    unit = n / np.where(area > 0, area, 1.0)[:, None]
    d = -(unit * a).sum(1)
    p = np.concatenate([unit, d[:, None]], 1)
    iu = np.triu_indices(4)
    q = (p[:, iu[0]] * p[:, iu[1]]) * (0.5 * area)[:, None]
    out = np.zeros((len(verts), 10))
    for k in range(3):
        np.add.at(out, tris[:, k], q)
    return out


def _error(q: list[float], x: float, y: float, z: float) -> float:
    a2, ab, ac, ad, b2, bc, bd, c2, cd, d2 = q
    return (a2 * x * x + 2 * ab * x * y + 2 * ac * x * z + 2 * ad * x + b2 * y * y + 2 * bc * y * z + 2 * bd * y
            + c2 * z * z + 2 * cd * z + d2)


def decimation_chain(verts, tris, tri_uvs, uvs, ratios: Sequence[float], fixed=None) -> list[Level]:
    """Levels of (verts (V, 3), tris (T, 3), tri_uvs (T, 3) into uvs (U, 2)) at about ``ratios``
    (decreasing, in (0, 1]) of the triangles each; ``fixed``: (V,) bool vertices never removed.

    A level stops short of its ratio when no allowed collapse is left (a strip whose every vertex
    is on its boundary keeps all its triangles). Deterministic: the same input, the same levels.
    """
    verts = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    tri_uvs = np.asarray(tri_uvs, dtype=np.int64)
    uvs = np.asarray(uvs, dtype=np.float64)
    ratios = [float(r) for r in ratios]
    if tris.ndim != 2 or tris.shape[1:] != (3,) or tri_uvs.shape != tris.shape:
        raise BadInputError(f"tris {tris.shape} and tri_uvs {tri_uvs.shape} must both be (T, 3)", key="tris")
    if any(not 0 < r <= 1 for r in ratios) or ratios != sorted(ratios, reverse=True):
        raise BadInputError(f"ratios must decrease within (0, 1], got {ratios}", key="ratios")
    n = len(verts)
    locked = np.zeros(n, bool) if fixed is None else np.array(fixed, dtype=bool)

    # Open-boundary vertices: an edge used by one triangle.
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    locked[uniq[counts != 2].ravel()] = True  # a non-manifold edge (3+ triangles) locks too
    # UV-seam vertices: more than one UV index around the vertex.
    pairs = np.unique(np.stack([tris.ravel(), tri_uvs.ravel()], 1), axis=0)
    locked[pairs[np.r_[False, pairs[1:, 0] == pairs[:-1, 0]], 0]] = True

    P = verts.tolist()
    UV = uvs.tolist()
    Q = _quadrics(verts, tris).tolist()
    T = tris.tolist()
    TU = tri_uvs.tolist()
    alive = [True] * len(T)
    faces: list[set[int]] = [set() for _ in range(n)]
    for f, (a, b, c) in enumerate(T):
        faces[a].add(f)
        faces[b].add(f)
        faces[c].add(f)
    stamp = [0] * n
    removed = [False] * n

    def ring(u: int) -> set[int]:
        out: set[int] = set()
        for f in faces[u]:
            out.update(T[f])
        out.discard(u)
        return out

    def normal(tri: list[int]) -> tuple[float, float, float]:
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = P[tri[0]], P[tri[1]], P[tri[2]]
        ux, uy, uz, vx, vy, vz = bx - ax, by - ay, bz - az, cx - ax, cy - ay, cz - az
        return (uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx)

    def uv_area(t: list[int]) -> float:
        (ax, ay), (bx, by), (cx, cy) = UV[t[0]], UV[t[1]], UV[t[2]]
        return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)

    def valid(u: int, v: int) -> bool:
        shared = [f for f in faces[u] if v in T[f]]
        if len(shared) != 2:
            return False
        opposite = {w for f in shared for w in T[f] if w != u and w != v}
        if ring(u) & ring(v) != opposite:  # the link condition
            return False
        uv_v = TU[shared[0]][T[shared[0]].index(v)]
        for f in faces[u]:
            if f in shared:
                continue
            tri = T[f]
            k = tri.index(u)
            new = tri[:k] + [v] + tri[k + 1 :]
            n0, n1 = normal(tri), normal(new)
            l0 = (n0[0] ** 2 + n0[1] ** 2 + n0[2] ** 2) ** 0.5
            l1 = (n1[0] ** 2 + n1[1] ** 2 + n1[2] ** 2) ** 0.5
            if l1 <= MIN_AREA_RATIO * l0 or n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2] < FLIP_COS * l0 * l1:
                return False
            tu = TU[f]
            a0 = uv_area(tu)
            a1 = uv_area(tu[:k] + [uv_v] + tu[k + 1 :])
            if a0 * a1 <= 0 or abs(a1) <= MIN_AREA_RATIO * abs(a0):
                return False
        return True

    heap: list[tuple[float, int, int, int]] = []

    def push(u: int, skip: frozenset = frozenset()) -> None:
        stamp[u] += 1
        if locked[u] or removed[u]:
            return
        best = None
        for v in sorted(ring(u) - skip):
            q = [a + b for a, b in zip(Q[u], Q[v])]
            cost = _error(q, *P[v])
            if best is None or cost < best[0]:
                best = (cost, v)
        if best is not None:
            heapq.heappush(heap, (best[0], u, best[1], stamp[u]))

    for u in range(n):
        push(u)
    n_alive = len(T)
    levels = []
    blocked: dict[int, set[int]] = {}
    for ratio in ratios:
        target = int(round(ratio * len(T)))
        while n_alive > target and heap:
            cost, u, v, s = heapq.heappop(heap)
            if s != stamp[u] or removed[u]:
                continue
            if not valid(u, v):
                blocked.setdefault(u, set()).add(v)
                push(u, frozenset(blocked[u]))
                continue
            shared = [f for f in faces[u] if v in T[f]]
            uv_v = TU[shared[0]][T[shared[0]].index(v)]
            for f in shared:
                alive[f] = False
                for w in T[f]:
                    faces[w].discard(f)
            n_alive -= len(shared)
            for f in list(faces[u]):
                k = T[f].index(u)
                T[f][k] = v
                TU[f][k] = uv_v
                faces[v].add(f)
            faces[u] = set()
            removed[u] = True
            Q[v] = [a + b for a, b in zip(Q[u], Q[v])]
            blocked.pop(u, None)
            touched = ring(v) | {v}
            for w in touched:
                blocked.pop(w, None)
                push(w)
        keep = [f for f in range(len(T)) if alive[f]]
        levels.append(Level(np.array([T[f] for f in keep], dtype=np.int64).reshape(-1, 3),
                            np.array([TU[f] for f in keep], dtype=np.int64).reshape(-1, 3),
                            np.array(keep, dtype=np.int64)))
    return levels


def surface_distances(points, verts, tris, *, candidates: int = 16) -> np.ndarray:
    """(N,) distance of each point to the triangle mesh (verts, tris): exact against the
    ``candidates`` triangles whose centroids are nearest (enough for a mesh whose triangles are
    small against its curvature, as a decimated head's are)."""
    from scipy.spatial import cKDTree

    from .geometry import closest_point_barycentric

    points = np.asarray(points, dtype=np.float64)
    tri_xyz = np.asarray(verts, dtype=np.float64)[np.asarray(tris)]
    k = min(candidates, len(tri_xyz))
    _, near = cKDTree(tri_xyz.mean(1)).query(points, k=k)
    near = np.asarray(near).reshape(-1)
    p = np.repeat(points, k, axis=0)
    a, b, c = (tri_xyz[near, j] for j in range(3))
    w = closest_point_barycentric(p, a, b, c)
    q = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
    return np.linalg.norm(q - p, axis=1).reshape(len(points), k).min(1)
