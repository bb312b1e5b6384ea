"""Small synthetic meshes for tests and examples (no template needed)."""

from __future__ import annotations

import numpy as np


def icosphere(subdivisions: int = 2, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed sphere: (verts (V, 3) float64, tris (T, 3) int64), V = 10 * 4**s + 2.

    The icosahedron with each triangle split into four ``subdivisions`` times, vertices
    pushed onto the sphere of ``radius``. Triangles wind counter-clockwise seen from outside.
    """
    t = (1.0 + 5.0 ** 0.5) / 2.0
    verts = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    tris = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    for _ in range(subdivisions):
        verts, tris = _split(verts, tris)
    verts = verts / np.linalg.norm(verts, axis=1, keepdims=True) * radius
    return verts, tris


def grid(nx: int, ny: int, spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """An open flat patch in z = 0: (verts (nx*ny, 3) float64, tris (2(nx-1)(ny-1), 3) int64).

    Vertex ``i + nx * j`` sits at (i, j, 0) * spacing; each square is split along alternating
    diagonals so that the patch has no preferred direction.
    """
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    verts = np.stack([ii.ravel(), jj.ravel(), np.zeros(nx * ny)], axis=1).astype(np.float64) * spacing
    gi, gj = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="xy")
    i, j = gi.ravel(), gj.ravel()
    v00, v10, v01, v11 = i + nx * j, i + 1 + nx * j, i + nx * (j + 1), i + 1 + nx * (j + 1)
    flip = (i + j) % 2 == 1
    first = np.where(flip[:, None], np.stack([v00, v10, v01], 1), np.stack([v00, v10, v11], 1))
    second = np.where(flip[:, None], np.stack([v10, v11, v01], 1), np.stack([v00, v11, v01], 1))
    return verts, np.concatenate([first, second]).astype(np.int64)


def _split(verts: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One 1-to-4 subdivision: a new vertex at the midpoint of each edge."""
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1).reshape(3, len(tris)).T + len(verts)  # midpoint of (01, 12, 20) per triangle
    mids = 0.5 * (verts[unique[:, 0]] + verts[unique[:, 1]])
    a, b, c = tris.T
    ab, bc, ca = inverse.T
    new = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                          np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)])
    return np.concatenate([verts, mids]), new
