"""Identities sampled from the ICT-FaceKit's 100 identity modes, the kit's own way.

Item i gets w ~ N(0, 1)^100 from a generator seeded by (seed, i) alone, so item i is the same
in any dataset made with that seed, and a larger count extends a smaller one.
"""

from __future__ import annotations

import os

import numpy as np
from tqdm import tqdm

from ..core.errors import BadInputError
from ..io import kit
from ..io.atomic import atomic_dir
from .dataset import base_meta, load_dataset, write_meta

CHUNK = 256


def identity_weights(seed: int, indices) -> np.ndarray:
    """(len(indices), 100) float64 standard-normal weights, row i from (seed, index_i) only."""
    return np.stack([np.random.default_rng([int(seed), int(i)]).standard_normal(kit.N_IDENTITIES) for i in indices])


def sample_ict(src, count: int, seed: int, out: str | os.PathLike, *, overwrite: bool = False, progress: bool = True,
               spread: float = 1.0):
    """Write a dataset of ``count`` identities to ``out``; returns the loaded Dataset.

    spread: the identity weights are ``spread`` times the standard-normal draws (1.5: faces
    farther from the mean than the kit's sampler makes, for testing a model beyond its data).
    The draws themselves stay those of (seed, i).
    """
    from ..template import load_template

    if count < 1:
        raise BadInputError("must be at least 1", key="count")
    if seed < 0:
        raise BadInputError("must be a non-negative integer", key="seed")
    if not (np.isfinite(spread) and spread > 0):
        raise BadInputError("must be a number > 0", key="spread")
    folder = kit.find_kit(src)
    template = load_template(folder)
    basis = kit.read_identity_basis(folder)
    with atomic_dir(out, overwrite=overwrite) as stage:
        verts = np.lib.format.open_memmap(
            stage / "vertices.npy", mode="w+", dtype=np.float32, shape=(count, template.n_verts, 3)
        )
        weights = np.lib.format.open_memmap(
            stage / "weights.npy", mode="w+", dtype=np.float32, shape=(count, kit.N_IDENTITIES)
        )
        with tqdm(total=count, desc="sampling identities", unit="face", disable=not progress) as bar:
            for start in range(0, count, CHUNK):
                idx = np.arange(start, min(start + CHUNK, count))
                w = identity_weights(seed, idx)
                if spread != 1.0:  # today's datasets keep their bytes
                    w = w * spread
                verts[idx] = basis.shapes(w).astype(np.float32)
                weights[idx] = w.astype(np.float32)
                bar.update(len(idx))
        verts.flush()
        weights.flush()
        del verts, weights
        law = "N(0, 1)" if spread == 1.0 else f"N(0, {spread:g}^2)"
        source: dict = {"kind": "ict-facekit", "identities": kit.N_IDENTITIES,
                        "sampler": f"neutral + sum_i w_i (identity_i - neutral), w_i ~ {law}, numpy default_rng([seed, i])"}
        if spread != 1.0:
            source["spread"] = float(spread)
        write_meta(stage, base_meta(template, count, source, seed=int(seed)))
    return load_dataset(out)
