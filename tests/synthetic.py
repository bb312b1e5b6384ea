"""Tiny synthetic meshes for tests."""

import numpy as np


def grid_mesh(n: int = 6, quads: bool = True):
    """A small (n x n vertex) planar grid in mm with UVs: verts (n*n, 3), polys (F, 4), uvs."""
    ys, xs = np.mgrid[0:n, 0:n]
    verts = np.stack([xs.ravel() - (n - 1) / 2, ys.ravel(), np.zeros(n * n)], 1) * 10.0
    polys = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c
            polys.append([a, a + 1, a + n + 1, a + n])
    polys = np.array(polys)
    if not quads:
        polys = np.concatenate([np.c_[polys[:, :3], -np.ones(len(polys), int)],
                                np.c_[polys[:, [0, 2, 3]], -np.ones(len(polys), int)]])
    uvs = np.stack([xs.ravel() / (n - 1), ys.ravel() / (n - 1)], 1)
    return verts, polys, uvs
