"""Measurements of a shape model: reconstruction error, and realism and diversity of samples.

Distances between two faces are the mean per-vertex Euclidean distance in mm.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from .train import evaluate as _recon_error

if TYPE_CHECKING:
    from ..template import Template


def recon_report(model, dataset, template: Template, val_fraction: float | None = None) -> dict:
    """Reconstruction error (from mu) on the training and validation splits, overall and per part."""
    if val_fraction is None:
        val_fraction = float(getattr(model, "training_val_fraction", 0.2))
    train_idx, val_idx = dataset.split(val_fraction)
    verts = torch.from_numpy(np.array(dataset.vertices, dtype=np.float32))
    report = {}
    for name, idx in (("train", train_idx), ("val", val_idx)):
        report[name] = _recon_error(model, verts[idx], template.part_ids, template.parts.names)
        report[name]["count"] = int(len(idx))
    return report


def mesh_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean per-vertex Euclidean distance. a (..., V, 3), b (..., V, 3) broadcastable -> (...)."""
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).mean(-1)


def nearest_distances(queries: np.ndarray, pool: np.ndarray, shortlist: int = 8) -> np.ndarray:
    """Distance of each query face to its nearest face in ``pool``. (Q, V, 3), (P, V, 3) -> (Q,).

    Candidates come from the RMS distance (a Gram-matrix computation), then the exact mean
    Euclidean distance is taken over the ``shortlist`` closest by RMS.
    """
    q = queries.reshape(len(queries), -1).astype(np.float64)
    p = pool.reshape(len(pool), -1).astype(np.float64)
    sq = (q**2).sum(1)[:, None] + (p**2).sum(1)[None] - 2 * q @ p.T
    k = min(shortlist, len(pool))
    cand = np.argpartition(sq, k - 1, axis=1)[:, :k]
    out = np.empty(len(queries))
    for i in range(len(queries)):
        out[i] = mesh_distance(queries[i][None], pool[cand[i]]).min()
    return out


def mean_pairwise_distance(faces: np.ndarray, pairs: int = 4000, seed: int = 0) -> float:
    """Mean distance between two different faces, estimated on ``pairs`` random pairs."""
    rng = np.random.default_rng(seed)
    n = len(faces)
    i = rng.integers(0, n, pairs)
    j = (i + rng.integers(1, n, pairs)) % n
    return float(np.mean([mesh_distance(faces[a], faces[b]) for a, b in zip(i, j)]))


def sample_report(model, dataset, count: int = 1000, seed: int = 0, val_fraction: float = 0.2) -> dict:
    """Realism and diversity of ``count`` random faces against the dataset's splits.

    realism: median distance of a sample to its nearest training face, beside the same figure
    for validation faces (the ratio should be <= 1.5); diversity: mean pairwise distance of
    samples over that of dataset faces (should be >= 0.8).
    """
    from .sample import sample_faces

    train_idx, val_idx = dataset.split(val_fraction)
    train = np.asarray(dataset.vertices[train_idx])
    val = np.asarray(dataset.vertices[val_idx])
    samples = sample_faces(model, count, seed)
    s_nn = nearest_distances(samples, train)
    v_nn = nearest_distances(val, train)
    data_pair = mean_pairwise_distance(np.asarray(dataset.vertices), seed=seed)
    sample_pair = mean_pairwise_distance(samples, seed=seed)
    return {
        "count": count,
        "seed": seed,
        "sample_to_train_median_mm": float(np.median(s_nn)),
        "val_to_train_median_mm": float(np.median(v_nn)),
        "realism_ratio": float(np.median(s_nn) / np.median(v_nn)),
        "sample_pairwise_mean_mm": sample_pair,
        "data_pairwise_mean_mm": data_pair,
        "diversity_ratio": sample_pair / data_pair,
    }


def locality_report(model, dataset, template: Template, count: int = 50, seed: int = 0, val_fraction: float = 0.2) -> dict:
    """How local each sub-latent is: resample part i's sub-latent from N(0, 1) on validation faces.

    For each part: delta_in / delta_out, the mean displacement (mm) of vertices inside / outside
    the part (section 3.3's measures applied to latent resampling), and their ratio.
    """
    _, val_idx = dataset.split(val_fraction)
    x = torch.from_numpy(np.asarray(dataset.vertices[val_idx[:count]], dtype=np.float32))
    rng = np.random.default_rng(seed)
    out = {}
    with torch.no_grad():
        mu, _ = model.encode(x)
        base = model.decode(mu)
        for i, (name, sl) in enumerate(zip(template.parts.names, model.config.part_slices())):
            z = mu.clone()
            z[:, sl] = torch.from_numpy(rng.standard_normal((len(z), sl.stop - sl.start)).astype(np.float32))
            moved = (model.decode(z) - base).norm(dim=2)
            inside = torch.as_tensor(template.part_ids == i)
            d_in, d_out = float(moved[:, inside].mean()), float(moved[:, ~inside].mean())
            out[name] = {"delta_in_mm": d_in, "delta_out_mm": d_out, "ratio": d_out / max(d_in, 1e-9)}
    out["mean"] = {k: float(np.mean([v[k] for v in out.values()])) for k in ("delta_in_mm", "delta_out_mm", "ratio")}
    return out
