"""The training losses of thesis section 2.4 (eq. 2.3-2.6).

All reconstructions are in normalized units (mm / the dataset's global std), so an L1 of
0.1 is 0.1 std, and the three terms share a scale.
"""

from __future__ import annotations

import torch


def reconstruction_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 2.4 as a mean: pred, target (B, V, 3) -> scalar."""
    return (pred - target).abs().mean()


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Eq. 2.5, KL(q(z|F) || N(0, 1)) summed over latent dimensions, averaged over the batch.

    mu, logvar: (B, Z).
    """
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(1).mean()


def contrastive_locality(
    decode,
    z: torch.Tensor,
    face: torch.Tensor,
    part_slices: list[slice],
    outside: torch.Tensor,
    parts: torch.Tensor | None = None,
    low: float = -10.0,
    high: float = 10.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Eq. 2.6: replace sub-latent z_i by U(low, high) draws; penalize L1 change outside part i.

    decode: z (B, Z) -> (B, V, 3); z: (B, Z); face: (B, V, 3) = decode(z);
    part_slices: the latent slice of each part; outside: (P, V) float, 1 outside part i.
    parts: None for the faithful sum over all P parts (P extra decodes), or (B,) part indices,
    one random part per sample (one extra decode), scaled by P so its expectation is the sum.
    Each term is a mean over vertices and coordinates, like the reconstruction loss.
    """
    n_parts = len(part_slices)
    uniform = torch.rand(z.shape, generator=generator, device=z.device, dtype=z.dtype) * (high - low) + low
    if parts is None:
        total = z.new_zeros(())
        for i, sl in enumerate(part_slices):
            z_new = z.clone()
            z_new[:, sl] = uniform[:, sl]
            diff = (decode(z_new) - face).abs() * outside[i][None, :, None]
            total = total + diff.mean()
        return total
    select = torch.zeros_like(z)
    for i, sl in enumerate(part_slices):
        select[parts == i, sl] = 1.0
    z_new = z * (1 - select) + uniform * select
    mask = outside[parts][:, :, None]  # (B, V, 1)
    return n_parts * ((decode(z_new) - face).abs() * mask).mean()
