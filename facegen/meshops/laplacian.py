"""Mesh graphs and the scaled Laplacian that Chebyshev convolutions filter with.

For a graph with 0/1 adjacency A and degrees d, the normalized Laplacian is
``L = I - D^-1/2 A D^-1/2``; its spectrum lies in [0, 2] (2 is reached exactly when a
connected component is bipartite, as quad grids are). A Chebyshev filter needs the
spectrum in [-1, 1], hence the scaled Laplacian ``L~ = 2 L / lambda_max - I``
(Defferrard et al. 2016, eq. 2.1 of the thesis). An isolated vertex has degree 0; its row of
``D^-1/2 A D^-1/2`` is zero, so its L row is the unit row (eigenvalue 1).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import ArpackNoConvergence, eigsh

# lambda_max is rounded up to this grid so that last-bit differences of the eigensolver
# (thread counts, BLAS builds) do not change the stored matrix, and so that the scaled
# spectrum stays inside [-1, 1] even though a Ritz value slightly underestimates the truth.
LAMBDA_STEPS = 1_000_000  # lambda_max is a multiple of 1 / LAMBDA_STEPS
LAMBDA_BOUND = 2.0  # the normalized Laplacian's spectrum never exceeds 2


def edges_from_tris(tris: np.ndarray) -> np.ndarray:
    """tris (T, 3) int -> (E, 2) int64 unique undirected edges, each with i < j, sorted."""
    tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    pairs = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    return np.unique(pairs, axis=0)


def adjacency_from_tris(tris: np.ndarray, n_verts: int) -> sp.csr_matrix:
    """tris (T, 3) int -> (n_verts, n_verts) symmetric 0/1 float64 CSR vertex adjacency."""
    edges = edges_from_tris(tris)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_verts, n_verts))
    adj.sort_indices()
    return adj


def normalized_laplacian(adjacency: sp.spmatrix) -> sp.csr_matrix:
    """(n, n) symmetric adjacency (nonzero = edge; weights and diagonal ignored) ->
    (n, n) float64 CSR ``I - D^-1/2 A D^-1/2``, exactly symmetric."""
    adj = sp.coo_matrix(adjacency)
    keep = (adj.row != adj.col) & (adj.data != 0)
    rows, cols = adj.row[keep], adj.col[keep]
    n = adjacency.shape[0]
    degree = np.bincount(rows, minlength=n).astype(np.float64)
    inv_sqrt = np.zeros(n)
    np.divide(1.0, np.sqrt(degree), out=inv_sqrt, where=degree > 0)
    # s_i * s_j == s_j * s_i bit for bit, so the result is exactly symmetric.
    off = -(inv_sqrt[rows] * inv_sqrt[cols])
    lap = sp.coo_matrix(
        (np.concatenate([np.ones(n), off]), (np.concatenate([np.arange(n), rows]), np.concatenate([np.arange(n), cols]))),
        shape=(n, n),
    ).tocsr()
    lap.sum_duplicates()
    lap.sort_indices()
    return lap


def largest_eigenvalue(laplacian: sp.spmatrix) -> float:
    """The largest eigenvalue of a normalized Laplacian (n, n), rounded up to a multiple of 1e-6.

    Computed with ARPACK (``eigsh``, which='LA') from a fixed start vector, so it is
    reproducible. Capped at 2 (the true bound); if ARPACK does not converge, or the graph
    is too small for it, the bound 2 itself is used, which is always valid (it only narrows
    the spectrum used in [-1, 1]).
    """
    n = laplacian.shape[0]
    if n < 3:
        dense = laplacian.toarray() if sp.issparse(laplacian) else np.asarray(laplacian)
        value = float(np.linalg.eigvalsh(dense).max())
    else:
        start = np.random.default_rng(0).standard_normal(n)
        try:
            value = float(eigsh(laplacian, k=1, which="LA", v0=start, tol=1e-9, maxiter=50 * n,
                                return_eigenvectors=False)[0])
        except ArpackNoConvergence:
            return LAMBDA_BOUND
    rounded = math.ceil(value * LAMBDA_STEPS) / LAMBDA_STEPS
    return float(min(max(rounded, 1.0 / LAMBDA_STEPS), LAMBDA_BOUND))


def scaled_laplacian(adjacency: sp.spmatrix) -> tuple[sp.csr_matrix, float]:
    """(n, n) adjacency -> (L~ (n, n) float64 CSR, lambda_max) with ``L~ = 2 L / lambda_max - I``.

    L~ is exactly symmetric and its spectrum lies in [-1, 1].
    """
    lap = normalized_laplacian(adjacency)
    lam = largest_eigenvalue(lap)
    scaled = (lap * (2.0 / lam) - sp.identity(lap.shape[0], format="csr")).tocsr()
    scaled.sum_duplicates()
    scaled.eliminate_zeros()
    scaled.sort_indices()
    scaled.indices = scaled.indices.astype(np.int32)
    scaled.indptr = scaled.indptr.astype(np.int32)
    return scaled, lam
