"""How many latent numbers each part gets: greedy on the per-part PCA spectrum (issue 18).

A decoder that rebuilds part p from its own d_p numbers alone can do at best what the part's
own PCA of rank d_p does (a linear floor). ``allocate`` hands out a budget one number at a
time, each to the part whose training reconstruction error (mean per-vertex Euclidean mm over
the whole face, so a part counts by its vertex count) drops most when it gets one more
component; the validation faces play no part in the choice. Each part's floor is then that
PCA's error at its size on held-out faces. The thesis names this allocation as future work
(end of chapter 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GREEDY = "greedy on the per-part PCA spectrum of the training split"
BY_HAND = "given"


@dataclass(frozen=True)
class Allocation:
    """dims: numbers per part (parts' order); floors_mm: per part, the mean per-vertex error
    (mm) of its own PCA at that size on the held-out faces; floor_mm: the same over the whole
    face (parts weighted by their vertex counts)."""

    names: tuple[str, ...]
    dims: tuple[int, ...]
    floors_mm: tuple[float, ...]
    floor_mm: float
    method: str = GREEDY

    def to_dict(self) -> dict:
        return {"method": self.method,
                "dims": dict(zip(self.names, self.dims)),
                "floors_mm": {n: round(f, 4) for n, f in zip(self.names, self.floors_mm)},
                "floor_mm": round(self.floor_mm, 4)}

    def lines(self) -> list[str]:
        out = [f"  {n:<12} {d:>4}  floor {f:.3f} mm" for n, d, f in zip(self.names, self.dims, self.floors_mm)]
        return out + [f"  {'total':<12} {sum(self.dims):>4}  floor {self.floor_mm:.3f} mm"]


def part_pca(x: np.ndarray, rank: int) -> tuple[np.ndarray, np.ndarray]:
    """x (N, n, 3) faces of one part -> (mean (n, 3), basis (k, 3n) orthonormal rows), k <= rank."""
    flat = np.asarray(x, np.float64).reshape(len(x), -1)
    mean = flat.mean(0)
    _, _, vt = np.linalg.svd(flat - mean, full_matrices=False)
    return mean.reshape(-1, 3), vt[:rank]


def error_curve(x: np.ndarray, basis: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Mean per-vertex Euclidean error (mm) of x (N, n, 3) rebuilt from the first k rows of
    ``basis``, for k = 0 .. len(basis): (len(basis) + 1,)."""
    res = np.asarray(x, np.float64).reshape(len(x), -1) - mean.reshape(-1)
    coeffs = res @ basis.T
    out = [np.linalg.norm(res.reshape(len(x), -1, 3), axis=2).mean()]
    for k in range(len(basis)):
        res -= np.outer(coeffs[:, k], basis[k])  # one component more
        out.append(np.linalg.norm(res.reshape(len(x), -1, 3), axis=2).mean())
    return np.asarray(out)


def greedy(curves: list[np.ndarray], weights: np.ndarray, budget: int, minimum: int = 1) -> list[int]:
    """Start every part at ``minimum`` numbers, then give each next number to the part whose
    weighted error drops most. curves[p][k]: error of part p with k numbers."""
    dims = [minimum] * len(curves)
    if budget < minimum * len(curves):
        raise ValueError(f"a budget of {budget} cannot give {len(curves)} parts {minimum} numbers each")
    for _ in range(budget - sum(dims)):
        gains = [w * (c[d] - c[d + 1]) if d + 1 < len(c) else -np.inf for c, w, d in zip(curves, weights, dims)]
        best = int(np.argmax(gains))
        if not np.isfinite(gains[best]):
            raise ValueError("the budget exceeds the data's rank in every part")
        dims[best] += 1
    return dims


def allocate(train: np.ndarray, held_out: np.ndarray, part_ids: np.ndarray, names, budget: int,
             minimum: int = 1) -> Allocation:
    """Split ``budget`` numbers over the parts (see the module docstring).

    train (N, V, 3), held_out (M, V, 3) mm; part_ids (V,) part index of each vertex.
    """
    part_ids = np.asarray(part_ids)
    n_verts = len(part_ids)
    rank = min(budget, len(train) - 1)
    fits, curves, weights = [], [], []
    for p in range(len(names)):
        idx = np.nonzero(part_ids == p)[0]
        mean, basis = part_pca(np.asarray(train)[:, idx], rank)
        fits.append((idx, mean, basis))
        curves.append(error_curve(np.asarray(train)[:, idx], basis, mean))
        weights.append(len(idx) / n_verts)
    dims = greedy(curves, np.asarray(weights), budget, minimum)
    return _measured(fits, dims, np.asarray(held_out), tuple(names), np.asarray(weights), GREEDY)


def floors(train: np.ndarray, held_out: np.ndarray, part_ids: np.ndarray, names, dims) -> Allocation:
    """Given sizes ``dims`` (one per part) and their floors measured as in ``allocate``."""
    part_ids = np.asarray(part_ids)
    fits, weights = [], []
    for p, d in enumerate(dims):
        idx = np.nonzero(part_ids == p)[0]
        mean, basis = part_pca(np.asarray(train)[:, idx], int(d))
        fits.append((idx, mean, basis))
        weights.append(len(idx) / len(part_ids))
    return _measured(fits, list(dims), np.asarray(held_out), tuple(names), np.asarray(weights), BY_HAND)


def _measured(fits, dims, held_out, names, weights, method) -> Allocation:
    def floor(idx, mean, basis, d):
        res = held_out[:, idx].reshape(len(held_out), -1).astype(np.float64) - mean.reshape(-1)
        res -= (res @ basis[:d].T) @ basis[:d]
        return float(np.linalg.norm(res.reshape(len(held_out), -1, 3), axis=2).mean())

    per_part = [floor(idx, mean, basis, d) for (idx, mean, basis), d in zip(fits, dims)]
    return Allocation(names, tuple(int(d) for d in dims), tuple(per_part), float(np.dot(weights, per_part)), method)
