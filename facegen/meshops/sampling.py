"""Mesh down- and up-sampling matrices, CoMA style.

The idea follows CoMA (Ranjan et al. 2018, github.com/anuragranj/coma, MIT licence): decimate
the mesh by quadric edge collapse, let the down matrix select the vertices that survive, and
let the up matrix put each fine vertex back as a barycentric combination of a nearby coarse
triangle. The code here is our own, on fast-simplification's collapse history.

Two choices differ from CoMA and are deliberate:
- Coarse vertices keep their original positions (the decimator's quadric-optimal positions
  are discarded), so ``D @ verts`` is exactly the coarse mesh.
- The coarse triangle a fine vertex is projected onto is searched among the triangles around
  the coarse vertex it was collapsed into (and that vertex's neighbours), not over the whole
  mesh. A purely geometric nearest triangle can sit across a gap (upper vs lower lip, two
  eyelids); the collapse history keeps the choice on the same sheet of surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import fast_simplification
import numpy as np
import scipy.sparse as sp

from ..core.errors import BadInputError
from .geometry import closest_point_barycentric
from .laplacian import adjacency_from_tris


@dataclass(frozen=True)
class Decimation:
    """One level of quadric decimation, fine mesh (n_f vertices) -> coarse (n_c vertices).

    kept:  (n_c,) int64 sorted fine indices of the vertices that survive; coarse vertex j is
           fine vertex ``kept[j]``
    tris:  (t_c, 3) int64 coarse triangles, indices into the coarse vertices
    owner: (n_f,) int64 the coarse vertex each fine vertex was collapsed into (a kept vertex
           owns itself)
    """

    kept: np.ndarray
    tris: np.ndarray
    owner: np.ndarray


@dataclass(frozen=True)
class SubMesh:
    """A part cut out of a larger mesh.

    verts:      (n, 3) float64 mm, the selected vertices in ascending index order
    tris:       (t, 3) int64 the triangles whose three corners are all selected, re-indexed
    vertex_ids: (n,) int64 index in the full mesh of each sub-mesh vertex
    """

    verts: np.ndarray
    tris: np.ndarray
    vertex_ids: np.ndarray

    def local_index(self, n_full: int) -> np.ndarray:
        """(n_full,) int64: the sub-mesh index of each full-mesh vertex, -1 outside."""
        out = np.full(n_full, -1, dtype=np.int64)
        out[self.vertex_ids] = np.arange(len(self.vertex_ids))
        return out


def submesh(verts: np.ndarray, tris: np.ndarray, vertex_indices: np.ndarray) -> SubMesh:
    """Cut the sub-mesh on ``vertex_indices`` out of (verts (V, 3) mm, tris (T, 3)).

    Every selected vertex is kept (even one that no inside triangle reaches), so the
    sub-mesh has exactly the part's vertices; a part made of two disconnected pieces
    (eyes, ears, cheeks) gives a two-piece sub-mesh.
    """
    verts = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    ids = np.unique(np.asarray(vertex_indices, dtype=np.int64))
    if ids.size == 0:
        raise BadInputError("a sub-mesh needs at least one vertex")
    if ids[0] < 0 or ids[-1] >= len(verts):
        raise BadInputError(f"sub-mesh vertex indices must lie in [0, {len(verts)})")
    local = np.full(len(verts), -1, dtype=np.int64)
    local[ids] = np.arange(len(ids))
    inside = (local[tris] >= 0).all(axis=1)
    return SubMesh(verts=verts[ids], tris=local[tris[inside]], vertex_ids=ids)


def decimate(verts: np.ndarray, tris: np.ndarray, n_target: int) -> Decimation:
    """Quadric edge collapse of (verts (n, 3) mm, tris (t, 3)) down to exactly ``n_target``
    vertices (n_target <= n). Deterministic: the same input gives the same result.

    fast-simplification stops at a triangle count, so it is asked for somewhat more collapses
    than needed and its collapse history is cut after the first ``n - n_target`` collapses:
    each prefix of the history is a valid intermediate mesh. The coarse triangles are the
    fine ones with every vertex replaced by its owner, degenerate and repeated ones dropped.
    """
    verts = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    n = len(verts)
    needed = n - int(n_target)
    if needed < 0:
        raise BadInputError(f"cannot decimate {n} vertices up to {n_target}")
    collapses = np.zeros((0, 2), dtype=np.int64)
    if needed > 0:
        # Each interior collapse removes two triangles, a border one removes one.
        target = len(tris) - 2 * needed
        for _ in range(8):
            target = max(1, target)
            _, _, collapses = fast_simplification.simplify(verts, tris, target_count=target, return_collapses=True)
            if len(collapses) >= needed or target == 1:
                break
            target = int(target * 0.7) - 1
        if len(collapses) < needed:
            raise BadInputError(
                f"quadric decimation stopped at {n - len(collapses)} vertices, {n_target} were asked for "
                "(the mesh is too small or too irregular for this factor)"
            )
    collapses = np.asarray(collapses, dtype=np.int64)[:needed]

    parent = np.arange(n)
    parent[collapses[:, 1]] = collapses[:, 0]
    while True:  # pointer jumping: follow collapse chains to the surviving vertex
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    kept = np.setdiff1d(np.arange(n), collapses[:, 1])
    coarse_of = np.full(n, -1, dtype=np.int64)
    coarse_of[kept] = np.arange(len(kept))
    owner = coarse_of[parent]

    mapped = owner[tris]
    proper = (mapped[:, 0] != mapped[:, 1]) & (mapped[:, 1] != mapped[:, 2]) & (mapped[:, 2] != mapped[:, 0])
    mapped = mapped[proper]
    _, first = np.unique(np.sort(mapped, axis=1), axis=0, return_index=True)
    coarse_tris = mapped[np.sort(first)]
    return Decimation(kept=kept, tris=coarse_tris, owner=owner)


def down_matrix(kept: np.ndarray, n_fine: int) -> sp.csr_matrix:
    """(n_c, n_fine) float64 CSR selection matrix: row j is 1 at column ``kept[j]``."""
    kept = np.asarray(kept, dtype=np.int64)
    rows = np.arange(len(kept))
    return sp.csr_matrix((np.ones(len(kept)), (rows, kept)), shape=(len(kept), n_fine))


def up_matrix(fine_verts: np.ndarray, coarse_verts: np.ndarray, coarse_tris: np.ndarray,
              owner: np.ndarray, kept: np.ndarray) -> sp.csr_matrix:
    """(n_f, n_c) float64 CSR barycentric up-sampling matrix.

    fine_verts (n_f, 3) mm; coarse_verts (n_c, 3) mm, equal to ``fine_verts[kept]``;
    coarse_tris (t_c, 3); owner (n_f,) and kept (n_c,) from ``decimate``.

    A kept vertex maps to its own coarse copy (weight 1). Every other fine vertex is projected
    onto the nearest coarse triangle among those touching its owner or the owner's
    neighbours, and takes the barycentric weights of that projection. Rows are non-negative
    and sum to 1. A vertex whose owner touches no triangle copies its owner.
    """
    fine_verts = np.asarray(fine_verts, dtype=np.float64)
    coarse_tris = np.asarray(coarse_tris, dtype=np.int64)
    n_f, n_c = len(fine_verts), len(coarse_verts)
    is_kept = np.zeros(n_f, dtype=bool)
    is_kept[kept] = True
    moved = np.flatnonzero(~is_kept)

    rows = [np.asarray(kept, dtype=np.int64)]
    cols = [np.arange(n_c)]
    vals = [np.ones(n_c)]

    if len(moved) and len(coarse_tris):
        # Triangles around each coarse vertex's 1-ring: (I + A) @ (vertex-triangle incidence).
        t_c = len(coarse_tris)
        incidence = sp.csr_matrix(
            (np.ones(3 * t_c), (coarse_tris.ravel(), np.repeat(np.arange(t_c), 3))), shape=(n_c, t_c))
        ring = (sp.identity(n_c, format="csr") + adjacency_from_tris(coarse_tris, n_c)) @ incidence
        ring = ring.tocsr()
        ring.sort_indices()
        owners = owner[moved]
        starts, counts = ring.indptr[owners], np.diff(ring.indptr)[owners]
        has = counts > 0
        lonely = moved[~has]
        moved, starts, counts = moved[has], starts[has], counts[has]

        # All (fine vertex, candidate triangle) pairs, flattened.
        total = int(counts.sum())
        pair_vertex = np.repeat(np.arange(len(moved)), counts)
        offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        pair_tri = ring.indices[np.repeat(starts, counts) + offsets].astype(np.int64)
        corners = coarse_tris[pair_tri]
        a, b, c = (coarse_verts[corners[:, i]] for i in range(3))
        points = fine_verts[moved][pair_vertex]
        weights = closest_point_barycentric(points, a, b, c)
        nearest = weights[:, :1] * a + weights[:, 1:2] * b + weights[:, 2:] * c
        dist2 = ((points - nearest) ** 2).sum(axis=1)
        # Per fine vertex, the pair with the smallest distance (ties: lowest triangle index).
        order = np.lexsort((pair_tri, dist2, pair_vertex))
        first = order[np.r_[0, np.flatnonzero(np.diff(pair_vertex[order])) + 1]]

        rows.append(np.repeat(moved, 3))
        cols.append(corners[first].ravel())
        vals.append(weights[first].ravel())
        rows.append(lonely)
        cols.append(owner[lonely])
        vals.append(np.ones(len(lonely)))
    elif len(moved):
        rows.append(moved)
        cols.append(owner[moved])
        vals.append(np.ones(len(moved)))

    up = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_f, n_c))
    up.sum_duplicates()
    up.eliminate_zeros()
    up.sort_indices()
    return up


def coarse_size(n: int, factor: float) -> int:
    """Vertex count after down-sampling ``n`` vertices by ``factor``: ceil(n / factor)."""
    return int(math.ceil(n / factor))
