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


def lowest_vertices(template: Template, part: str, share: float = 0.15) -> np.ndarray:
    """(V,) bool: the lowest ``share`` of ``part``'s vertices by height (y), e.g. the neck's base."""
    inside = template.parts.mask(part)
    y = template.verts[:, 1]
    return inside & (y <= np.quantile(y[inside], share))


def leak_report(model, template: Template, faces: np.ndarray, region: np.ndarray, seed: int = 0,
                options=None) -> dict:
    """Where edits and sub-latent changes move a ``region`` (V,) bool outside the edited part
    (docs/editing.md, the neck), on base faces ``faces`` (N, V, 3) mm.

    perturb: per part, the mean displacement (mm) inside the part, outside it and over the region
    when N(0, 1) is added to its sub-latent (numbers from numpy default_rng(seed)). suite: the
    ablation suite's edits (facegen.shape.ablation) of the parts the region is not in: the
    region's mean displacement, mean delta_in / delta_out, and over all suite edits the share
    whose most-moved vertex lies inside the edited parts, and inside the region.
    """
    from .ablation import edit_suite
    from .edit import edit
    from .problem import EditOptions

    options = options or EditOptions(solver="adam")  # the thesis's method, as the ablation
    pid, names = template.part_ids, template.parts.names
    x = torch.from_numpy(np.array(faces, np.float32))
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        mu, _ = model.encode(x)
        base = model.decode(mu)
        perturb = {}
        for i, (name, sl) in enumerate(zip(names, model.config.part_slices())):
            z = mu.clone()
            z[:, sl] += torch.from_numpy(rng.standard_normal((len(z), sl.stop - sl.start)).astype(np.float32))
            d = (model.decode(z) - base).norm(dim=2).numpy()
            inside = pid == i
            perturb[name] = {"inside_mm": float(d[:, inside].mean()), "outside_mm": float(d[:, ~inside].mean()),
                             "region_mm": float(d[:, region].mean())}
    region_parts = set(pid[region].tolist())
    others, argmax_inside, argmax_region = [], [], []
    for z0 in mu.numpy():
        for item in edit_suite(template):
            r = edit(model, template, z0, [item.handle], options)
            with torch.no_grad():
                face0 = model.decode(torch.as_tensor(z0)[None])[0].numpy()
            d = np.linalg.norm(r.verts - face0, axis=1)
            inside = np.isin(pid, [template.parts.index(p) for p in r.parts])
            argmax_inside.append(bool(inside[d.argmax()]))
            argmax_region.append(bool(region[d.argmax()]))
            if names.index(item.part) not in region_parts:
                others.append((float(d[region].mean()), r.delta_in, r.delta_out))
    o = np.asarray(others).reshape(-1, 3)
    return {"perturb": perturb,
            "suite": {"edits": len(argmax_inside), "argmax_inside_share": float(np.mean(argmax_inside)),
                      "argmax_region_share": float(np.mean(argmax_region)), "other_part_edits": len(o),
                      "region_mm": float(o[:, 0].mean()) if len(o) else 0.0,
                      "delta_in_mm": float(o[:, 1].mean()) if len(o) else 0.0,
                      "delta_out_mm": float(o[:, 2].mean()) if len(o) else 0.0}}
