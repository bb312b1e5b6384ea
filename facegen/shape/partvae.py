"""The part-based graph VAE of thesis section 2.3, and the CoMA-style global baseline.

Part encoder (one per face part, on that part's sub-mesh):
    Cheb(3 -> 16) . ELU . down x2 . Cheb(16 -> 32) . ELU . down x2 . flatten . FC -> mu, logvar (8 each)
Decoder (one, on the whole template):
    FC(z -> n_2 x 32) . ELU . Cheb(32 -> 32) . ELU . up x2 . Cheb(32 -> 16) . ELU . up x2 . Cheb(16 -> 3)
z is the concatenation of the parts' sub-latents (8 numbers each, or ``part_dims``) in the parts
file's order; ``decoder_fc="block"`` makes the first FC block-structured (blockfc.py). The global
variant (kind "global") replaces the part encoders by one encoder of the same shape on the
whole mesh with the same latent size, as in CoMA (Ranjan et al. 2018).

Normalization: the network sees (x - mean face) / std, where mean face (V, 3) and std (one
scalar over all coordinates, mm) come from the training split. Inputs and outputs of
``encode`` / ``decode`` are in mm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from ..meshops.hierarchy import Hierarchy
from .blockfc import BlockLinear, block_vertices, coarse_template_ids
from .chebconv import ChebConv, SparseOperator

if TYPE_CHECKING:
    from ..template import Template

LOGVAR_RANGE = (-8.0, 4.0)  # clamped: an early exp(logvar) blow-up made the KL term diverge


FC_KINDS = ("dense", "block")


@dataclass(frozen=True)
class ShapeModelConfig:
    """Architecture; everything needed, with the template, to rebuild the network.

    Keys added after the first shipped model (part_dims, decoder_fc, fc_band_mm)
    are left out of ``to_dict`` at their defaults, so an old config.json reads and writes back
    unchanged and a run's recorded recipe stays the same.
    """

    kind: str = "part"  # "part" (thesis) or "global" (CoMA-style baseline)
    part_names: tuple[str, ...] = ()
    latent_per_part: int = 8
    encoder_channels: tuple[int, ...] = (16, 32)
    decoder_channels: tuple[int, ...] = (32, 16)
    K: int = 6
    factors: tuple[float, ...] = (2.0, 2.0)
    # Sub-latent size of each part, in part_names order; None: latent_per_part for every part.
    part_dims: tuple[int, ...] | None = None
    # "dense": FC(z -> n_coarse x C0) (the thesis); "block": sub-latent i feeds only the coarse
    # vertices of part i and those within fc_band_mm of it (facegen/shape/blockfc.py).
    decoder_fc: str = "dense"
    fc_band_mm: float = 10.0
    # Channels per coarse vertex that each encoder's mu / logvar heads read; None: the last
    # convolution's. A per-vertex projection to fewer channels keeps the heads small when a
    # part's sub-latent grows (the heads are n_coarse x C x latent each).
    encoder_head_channels: int | None = None

    def __post_init__(self):
        if self.part_dims is not None:
            if len(self.part_dims) != len(self.part_names):
                raise ValueError(f"{len(self.part_dims)} part_dims for {len(self.part_names)} parts")
            if any(int(d) != d or d < 1 for d in self.part_dims):
                raise ValueError("part_dims must be positive integers")
        if self.decoder_fc not in FC_KINDS:
            raise ValueError(f"decoder_fc '{self.decoder_fc}', expected one of {', '.join(FC_KINDS)}")
        if self.decoder_fc == "block" and self.kind != "part":
            raise ValueError("a block FC needs the part-based latent (kind 'part')")
        if self.encoder_head_channels is not None and (int(self.encoder_head_channels) != self.encoder_head_channels
                                                       or self.encoder_head_channels < 1):
            raise ValueError("encoder_head_channels must be a positive integer")

    @property
    def dims(self) -> tuple[int, ...]:
        """The sub-latent size of each part."""
        if self.part_dims is None:
            return (self.latent_per_part,) * len(self.part_names)
        return tuple(int(d) for d in self.part_dims)

    @property
    def latent_size(self) -> int:
        return sum(self.dims)

    def part_slices(self) -> list[slice]:
        bounds = np.concatenate([[0], np.cumsum(self.dims)]).astype(int).tolist()
        return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]

    def to_dict(self) -> dict:
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        for name in NEW_KEYS:
            if out[name] == NEW_KEYS[name]:
                del out[name]
        return out

    @classmethod
    def from_dict(cls, d: dict) -> ShapeModelConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown architecture key '{sorted(unknown)[0]}'")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# Keys with their defaults that to_dict leaves out (see ShapeModelConfig).
NEW_KEYS = {"part_dims": None, "decoder_fc": "dense", "fc_band_mm": 10.0, "encoder_head_channels": None}


class MeshEncoder(nn.Module):
    """Chebyshev convolutions with down-sampling on one (sub-)mesh, then FC to mu / logvar.

    head_channels: project each coarse vertex's features to this many channels (one linear map
    shared by the vertices) before the FC heads; None: no projection.
    forward: x (B, n_0, 3) normalized -> mu, logvar (B, latent).
    """

    def __init__(self, hierarchy: Hierarchy, channels: tuple[int, ...], K: int, latent: int,
                 head_channels: int | None = None):
        super().__init__()
        if len(channels) != len(hierarchy.down):
            raise ValueError(f"{len(channels)} encoder convolutions need {len(channels)} down-sampling steps")
        convs, downs = [], []
        c_in = 3
        for level, c_out in enumerate(channels):
            convs.append(ChebConv(c_in, c_out, K, hierarchy.levels[level].laplacian))
            downs.append(SparseOperator(hierarchy.down[level]))
            c_in = c_out
        self.convs = nn.ModuleList(convs)
        self.downs = nn.ModuleList(downs)
        self.project = nn.Linear(channels[-1], head_channels) if head_channels else None
        flat = hierarchy.sizes[-1] * (head_channels or channels[-1])
        self.fc_mu = nn.Linear(flat, latent)
        self.fc_logvar = nn.Linear(flat, latent)
        # Start with small posterior variances so the KL term does not swamp the first steps.
        nn.init.zeros_(self.fc_logvar.weight)
        nn.init.constant_(self.fc_logvar.bias, -4.0)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for conv, down in zip(self.convs, self.downs):
            x = down(nn.functional.elu(conv(x)))
        if self.project is not None:
            x = self.project(x)
        flat = x.reshape(x.shape[0], -1)
        return self.fc_mu(flat), self.fc_logvar(flat).clamp(*LOGVAR_RANGE)


class MeshDecoder(nn.Module):
    """z (B, latent) -> (B, n_0, 3) normalized positions on the whole template."""

    def __init__(self, hierarchy: Hierarchy, channels: tuple[int, ...], K: int, latent: int,
                 blocks: tuple[list[slice], list[np.ndarray]] | None = None):
        super().__init__()
        n_levels = len(hierarchy.levels)
        if len(channels) != n_levels - 1:
            raise ValueError(f"{len(channels)} decoder channels for {n_levels - 1} up-sampling steps")
        self.coarse = (hierarchy.sizes[-1], channels[0])
        self.fc: nn.Module
        if blocks is None:
            self.fc = nn.Linear(latent, hierarchy.sizes[-1] * channels[0])
        else:  # (latent slice, coarse vertices) per part: facegen/shape/blockfc.py
            self.fc = BlockLinear(blocks[0], blocks[1], hierarchy.sizes[-1], channels[0])
        convs, ups = [], []
        c_in = channels[0]
        # Coarsest level first: Cheb(c0 -> c0), up, Cheb(c0 -> c1), up, ..., Cheb(c_last -> 3).
        outs = list(channels) + [3]
        for step in range(n_levels):
            level = n_levels - 1 - step
            convs.append(ChebConv(c_in, outs[step], K, hierarchy.levels[level].laplacian))
            c_in = outs[step]
            if level > 0:
                ups.append(SparseOperator(hierarchy.up[level - 1]))
        self.convs = nn.ModuleList(convs)
        self.ups = nn.ModuleList(ups)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = nn.functional.elu(self.fc(z)).view(z.shape[0], *self.coarse)
        for i, conv in enumerate(self.convs):
            x = conv(x)
            if i < len(self.ups):
                x = self.ups[i](nn.functional.elu(x))
        return x

    def fc_weight(self) -> torch.Tensor:
        """The first layer's (n_coarse * C_0, Z) matrix (zeros outside the blocks of a block FC)."""
        if isinstance(self.fc, BlockLinear):
            return self.fc.dense_weight()
        return self.fc.weight.detach()


class ShapeVAE(nn.Module):
    """The part-based graph VAE (or its global baseline), with its normalization as buffers.

    whole: hierarchy of the whole template; parts: name -> hierarchy of that part's sub-mesh
    (ignored by the global variant). mean_face (V, 3) mm and std (mm) normalize the data.
    """

    # Buffers, and what facegen.shape.load.load_shape_model records on a loaded model.
    mean_face: torch.Tensor
    std: torch.Tensor
    prior_mean: torch.Tensor
    prior_scale: torch.Tensor
    source: Path
    training_val_fraction: float

    def __init__(self, config: ShapeModelConfig, whole: Hierarchy, parts: dict[str, Hierarchy],
                 mean_face: np.ndarray, std: float, fc_blocks: list[np.ndarray] | None = None):
        super().__init__()
        self.config = config
        if config.kind == "part":
            self.encoders = nn.ModuleList(
                [MeshEncoder(parts[name], config.encoder_channels, config.K, d, config.encoder_head_channels)
                 for name, d in zip(config.part_names, config.dims)]
            )
            for i, name in enumerate(config.part_names):
                self.register_buffer(f"part_vertices_{i}", torch.as_tensor(parts[name].vertex_ids), persistent=False)
        elif config.kind == "global":
            self.encoders = nn.ModuleList([MeshEncoder(whole, config.encoder_channels, config.K, config.latent_size,
                                                       config.encoder_head_channels)])
        else:
            raise ValueError(f"unknown model kind '{config.kind}', expected 'part' or 'global'")
        if config.decoder_fc == "block" and fc_blocks is None:
            raise ValueError("a block FC needs each part's coarse vertices (build_model computes them)")
        blocks = (config.part_slices(), fc_blocks) if config.decoder_fc == "block" else None
        self.decoder = MeshDecoder(whole, config.decoder_channels, config.K, config.latent_size, blocks)
        self.register_buffer("mean_face", torch.as_tensor(np.asarray(mean_face), dtype=torch.float32))
        self.register_buffer("std", torch.tensor(float(std), dtype=torch.float32))
        # Sampling prior z = prior_mean + prior_scale @ eps, eps ~ N(0, I): the identity until
        # fit_prior() matches it to the training faces' latents (docs/shape-model.md).
        self.register_buffer("prior_mean", torch.zeros(config.latent_size))
        self.register_buffer("prior_scale", torch.eye(config.latent_size))

    @property
    def n_verts(self) -> int:
        return self.mean_face.shape[0]

    def normalize(self, verts_mm: torch.Tensor) -> torch.Tensor:
        return (verts_mm - self.mean_face) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean_face

    def encode_normalized(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, V, 3) normalized -> mu, logvar (B, Z)."""
        if self.config.kind == "global":
            return self.encoders[0](x)
        outs = [enc(x[:, getattr(self, f"part_vertices_{i}")]) for i, enc in enumerate(self.encoders)]
        return torch.cat([o[0] for o in outs], 1), torch.cat([o[1] for o in outs], 1)

    def decode_normalized(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def encode(self, verts_mm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """verts (B, V, 3) mm -> mu, logvar (B, Z)."""
        return self.encode_normalized(self.normalize(verts_mm))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, Z) -> verts (B, V, 3) mm."""
        return self.denormalize(self.decoder(z))


def build_model(config: ShapeModelConfig, template: Template, mean_face: np.ndarray, std: float) -> ShapeVAE:
    """Build the network for ``template`` (its hierarchies come from the content-keyed cache)."""
    from ..meshops.hierarchy import hierarchy_for_template, part_hierarchies

    if tuple(config.part_names) != tuple(template.parts.names):
        raise ValueError(f"config parts {config.part_names} differ from the template's {template.parts.names}")
    whole = hierarchy_for_template(template, config.factors)
    parts = part_hierarchies(template, config.factors) if config.kind == "part" else {}
    blocks = None
    if config.decoder_fc == "block":
        blocks = block_vertices(template.verts, template.part_ids, coarse_template_ids(whole.down),
                                len(config.part_names), config.fc_band_mm)
    return ShapeVAE(config, whole, parts, mean_face, std, blocks)


def standardize_latent(model: ShapeVAE, verts_mm: torch.Tensor) -> dict:
    """Re-express the latent so the training faces' posterior means have zero mean and unit
    variance per dimension, folding the affine change into the first and last linear layers.

    With z = m + s * z_std: decoder fc W z + b -> (W diag(s)) z_std + (W m + b); encoder
    mu -> (mu - m) / s, logvar -> logvar - 2 log s. Decoded faces are unchanged for any input;
    only what N(0, 1) means changes. Each dimension stays in its part's slice, so locality is
    kept. verts_mm: (N, V, 3) training faces. Returns the per-dimension m and s.
    """
    with torch.no_grad():
        mus = torch.cat([model.encode(verts_mm[i : i + 64])[0] for i in range(0, len(verts_mm), 64)])
        m, s = mus.mean(0), mus.std(0).clamp_min(1e-6)
        fc = model.decoder.fc
        if isinstance(fc, BlockLinear):
            fc.fold_affine(m, s)
        else:
            fc.bias += fc.weight @ m
            fc.weight *= s[None, :]
        slices = model.config.part_slices() if model.config.kind == "part" else [slice(None)]
        for enc, sl in zip(model.encoders, slices):
            enc.fc_mu.weight /= s[sl, None]
            enc.fc_mu.bias.sub_(m[sl]).div_(s[sl])
            enc.fc_logvar.bias -= 2 * torch.log(s[sl])
    return {"mean": m.tolist(), "std": s.tolist()}


OPTIONAL_BUFFERS = ("prior_mean", "prior_scale")  # absent from checkpoints made before the prior existed


def fit_prior(model: ShapeVAE, verts_mm: torch.Tensor) -> dict:
    """Fit the sampling prior to the training faces' posterior means: first the diagonal
    standardization (standardize_latent), then a full Gaussian N(m, L L^T) over the result.

    A lightly regularized VAE (the thesis's 1e-3 KL against the summed L1 of eq. 2.4) leaves the
    aggregate posterior correlated across parts; independent N(0, 1) draws then make faces too
    alike (measured in docs/shape-model.md). Drawing z = m + L eps keeps "eps ~ N(0, 1)" per
    (seed, index) and gives the data's spread; editing, which works in z, is unaffected.
    """
    stats = standardize_latent(model, verts_mm)
    with torch.no_grad():
        mus = torch.cat([model.encode(verts_mm[i : i + 64])[0] for i in range(0, len(verts_mm), 64)]).double()
        m = mus.mean(0)
        cov = torch.cov(mus.T) + 1e-6 * torch.eye(mus.shape[1], dtype=torch.float64)
        model.prior_mean.copy_(m.float())
        model.prior_scale.copy_(torch.linalg.cholesky(cov).float())
        corr = torch.corrcoef(mus.T)
        off = corr[~torch.eye(len(corr), dtype=torch.bool)].abs()
    return {"standardize": stats, "faces": int(len(verts_mm)),
            "mean_abs_correlation": float(off.mean()), "max_abs_correlation": float(off.max())}
