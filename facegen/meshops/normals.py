"""Vertex normals: area-weighted sums of triangle cross products, with an optional cached
vertex-by-triangle incidence matrix for meshes whose topology is fixed (the renderer's, the
glTF writer's and the interior fit's normals all come from here)."""

from __future__ import annotations

import numpy as np


def normal_sums(verts: np.ndarray, tris: np.ndarray, incidence=None) -> np.ndarray:
    """(V, 3) float64: per vertex, the sum of its triangles' cross products (twice their
    area-weighted normals); vertices without triangles get 0. ``incidence``: the
    vertex-by-triangle matrix of ``tris`` (incidence(tris, V)) when the caller keeps one:
    one sparse product instead of three bincounts (a complete head's normals 8.8 -> 4.3 ms)."""
    v = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris)
    a = v[tris[:, 0]]
    fn = np.cross(v[tris[:, 1]] - a, v[tris[:, 2]] - a)
    if incidence is not None:
        return incidence @ fn
    idx = tris.ravel()
    return np.stack([np.bincount(idx, weights=np.repeat(fn[:, k], 3), minlength=len(v)) for k in range(3)], 1)


def incidence(tris: np.ndarray, n_verts: int):
    """The (n_verts, T) sparse 0/1 matrix of which vertex each triangle uses (for normal_sums)."""
    import scipy.sparse as sp

    tris = np.asarray(tris)
    rows = tris.ravel()
    cols = np.repeat(np.arange(len(tris)), tris.shape[1])
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(int(n_verts), len(tris)))


def vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals. verts (V, 3), tris (T, 3) -> (V, 3) float32."""
    n = normal_sums(verts, tris)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0, length, 1.0)).astype(np.float32)


def unit_normals(v: np.ndarray, tris: np.ndarray, incidence=None) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float64 (vertices without area: +z);
    ``incidence`` as normal_sums takes it."""
    n = normal_sums(v, tris, incidence)
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    flat = length <= 1e-12
    n /= np.where(flat, 1.0, length)[:, None]
    n[flat] = (0.0, 0.0, 1.0)
    return n
