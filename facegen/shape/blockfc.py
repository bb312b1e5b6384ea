"""The decoder's first layer as blocks: each sub-latent feeds only its own part's coarse vertices.

The dense first layer FC(Z -> n_coarse x C) grows with the latent (the thesis's 64 numbers:
5.8 M weights, 128 numbers: 11.5 M). Here sub-latent p (d_p numbers) writes only the rows of
the coarse vertices that lie in part p or within ``band_mm`` of it, so its weights are
(rows_p x d_p) and the layer's size follows the parts' sizes, not the latent's. Vertices in
the band get the sum of the blocks that reach them, which lets neighbouring parts meet.

Only the blocks are parameters (``weight_<p>``, and one ``bias`` over all rows); ``dense_weight``
gives the equivalent (n_coarse * C, Z) matrix with zeros outside the blocks, for the frozen
editor (facegen/shape/fastedit.py) and for tests.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn


def coarse_template_ids(down: list) -> np.ndarray:
    """The template vertex of each coarsest-level vertex: down[l] (n_{l+1}, n_l) CSR selection
    matrices, one 1 per row (meshops.hierarchy). Returns (n_coarse,) int64."""
    ids = np.arange(down[0].shape[1]) if down else np.zeros(0, np.int64)
    for d in down:
        d = d.tocsr()
        ids = ids[d.indices[d.indptr[:-1]]]
    return ids.astype(np.int64)


def block_vertices(verts: np.ndarray, part_ids: np.ndarray, coarse_ids: np.ndarray, n_parts: int,
                   band_mm: float) -> list[np.ndarray]:
    """Per part, the coarse vertices (indices into the coarsest level, ascending) that lie in the
    part or within ``band_mm`` (Euclidean, template positions) of one of its vertices."""
    pos = np.asarray(verts, np.float64)[coarse_ids]
    own = np.asarray(part_ids)[coarse_ids]
    out = []
    for p in range(n_parts):
        tree = cKDTree(np.asarray(verts, np.float64)[np.asarray(part_ids) == p])
        dist, _ = tree.query(pos, k=1)
        out.append(np.nonzero((own == p) | (dist <= band_mm))[0].astype(np.int64))
    return out


class BlockLinear(nn.Module):
    """z (B, Z) -> (B, n_coarse * C): bias + sum_p (rows of block p) += W_p z[:, slice_p].

    slices: the latent slice of each part; blocks: per part, its coarse vertex indices;
    channels: C, the width of the first convolution (rows are vertex-major, as nn.Linear's
    output viewed (n_coarse, C)).
    """

    def __init__(self, slices: list[slice], blocks: list[np.ndarray], n_coarse: int, channels: int):
        super().__init__()
        self.slices = [slice(int(s.start), int(s.stop)) for s in slices]
        self.out_features = n_coarse * channels
        self.in_features = self.slices[-1].stop if self.slices else 0
        for p, (sl, verts) in enumerate(zip(self.slices, blocks)):
            rows = (torch.as_tensor(verts)[:, None] * channels + torch.arange(channels)).reshape(-1)
            self.register_buffer(f"rows_{p}", rows, persistent=False)
            d = sl.stop - sl.start
            # nn.Linear's default init, with each block's own fan-in
            bound = 1.0 / math.sqrt(d)
            self.register_parameter(f"weight_{p}", nn.Parameter(torch.empty(len(rows), d).uniform_(-bound, bound)))
        bound = 1.0 / math.sqrt(max(s.stop - s.start for s in self.slices))
        self.bias = nn.Parameter(torch.empty(self.out_features).uniform_(-bound, bound))

    def block(self, p: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows (n_p,), weight (n_p, d_p)) of part p."""
        return getattr(self, f"rows_{p}"), getattr(self, f"weight_{p}")

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        out = self.bias.expand(z.shape[0], -1).clone()
        for p, sl in enumerate(self.slices):
            rows, w = self.block(p)
            out.index_add_(1, rows, z[:, sl] @ w.t())
        return out

    def dense_weight(self) -> torch.Tensor:
        """The (n_coarse * C, Z) matrix this layer multiplies by, zeros outside the blocks."""
        ref = self.bias
        dense = torch.zeros(self.out_features, self.in_features, dtype=ref.dtype, device=ref.device)
        for p, sl in enumerate(self.slices):
            rows, w = self.block(p)
            dense[rows, sl] = w.detach()
        return dense

    @torch.no_grad()
    def fold_affine(self, m: torch.Tensor, s: torch.Tensor) -> None:
        """Take z = m + s * z' into the weights (partvae.standardize_latent)."""
        for p, sl in enumerate(self.slices):
            rows, w = self.block(p)
            self.bias.index_add_(0, rows, w @ m[sl])
            w *= s[sl][None, :]

