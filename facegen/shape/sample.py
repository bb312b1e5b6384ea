"""Random faces: z ~ N(0, 1) decoded by the shape model (thesis section 2.6).

Face i of a seed draws its latent from its own generator, numpy ``default_rng([seed, i])``, so
face i is the same whatever the count and whichever shard makes it.
"""

from __future__ import annotations

import numpy as np
import torch

from ..core.errors import BadInputError

DECODE_CHUNK = 16  # measured here: 170-216 faces/s at 16, 116-182 at 64 (larger batches fall out of cache)


def latents(seed: int, indices, size: int, temperature: float = 1.0) -> np.ndarray:
    """(len(indices), size) float32 latents, row k from (seed, indices[k]) alone."""
    if temperature < 0 or not np.isfinite(temperature):
        raise BadInputError("must be a finite number >= 0", key="temperature")
    rows = [np.random.default_rng([int(seed), int(i)]).standard_normal(size) for i in indices]
    return (np.stack(rows) * temperature).astype(np.float32) if rows else np.zeros((0, size), np.float32)


def decode(model, z: np.ndarray) -> np.ndarray:
    """z (N, Z) -> vertices (N, V, 3) float32 mm, decoded in chunks without gradients.

    Every chunk is padded to DECODE_CHUNK rows: a dense product's rounding depends on the
    matrix shape, not on the other rows' values, so a latent at a given row of a chunk decodes
    to the same bits whatever its neighbours are.
    """
    out = []
    with torch.no_grad():
        for start in range(0, len(z), DECODE_CHUNK):
            chunk = np.zeros((DECODE_CHUNK, z.shape[1]), np.float32)
            n = min(DECODE_CHUNK, len(z) - start)
            chunk[:n] = z[start : start + n]
            out.append(model.decode(torch.from_numpy(chunk))[:n].numpy())
    return np.concatenate(out) if out else np.zeros((0, model.n_verts, 3), np.float32)


def sample_latents(model, seed: int, indices, temperature: float = 1.0) -> np.ndarray:
    """(len(indices), Z) latents of faces ``indices`` of ``seed``: eps from (seed, i) alone,
    through the model's sampling prior (identity unless fitted, see fit_prior)."""
    eps = latents(seed, indices, model.config.latent_size, temperature).astype(np.float64)
    mean = model.prior_mean.double().numpy()
    scale = model.prior_scale.double().numpy()
    # Row by row (a broadcast product and a sum, not a matrix product) so face i's latent is
    # bit-identical whatever the batch it is drawn in.
    return (mean + (eps[:, None, :] * scale[None]).sum(-1)).astype(np.float32)


def sample_faces(model, count: int, seed: int, *, start: int = 0, temperature: float = 1.0) -> np.ndarray:
    """Faces start .. start+count-1 of ``seed``: (count, V, 3) float32 mm.

    Decoded in chunks aligned to multiples of DECODE_CHUNK, so face i sits at the same row of
    the same chunk whatever ``start`` and ``count`` are: bit-identical output (see ``decode``).
    """
    first = start - start % DECODE_CHUNK
    end = start + count
    end += -end % DECODE_CHUNK
    faces = decode(model, sample_latents(model, seed, range(first, end), temperature))
    return faces[start - first : start - first + count]
