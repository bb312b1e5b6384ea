"""A StyleGAN2-style texture generator and discriminator for albedo atlases, small enough for a CPU.

Written from the papers' descriptions (Karras et al., "Analyzing and Improving the Image
Quality of StyleGAN", CVPR 2020, and "Training Generative Adversarial Networks with Limited
Data", NeurIPS 2020); no code of NVIDIA's implementation is used.

Generator ``G(z) -> image``:

* **mapping network**: z (N, z_dim) normalized by its second moment, then ``mapping_layers``
  equalized-learning-rate fully connected layers with leaky ReLU and a 0.01 learning-rate
  multiplier, giving w (N, w_dim), broadcast to one w per synthesis layer (N, num_ws, w_dim).
  A running mean ``w_avg`` (buffer) serves the truncation trick ``w_avg + psi (w - w_avg)``.
* **synthesis network**: a learned constant (C, base_h, base_w) (non-square: base_w = base_h x
  aspect, 4 x 8 for the 2:1 atlas), then one block per octave up to (height, width). A block
  is [bilinear x2 upsample +] two modulated 3 x 3 convolutions and a modulated 1 x 1 to-RGB
  layer whose output is added to the bilinearly upsampled RGB of the block before (the
  "skip" generator). Each convolution is *modulated* by a per-layer affine style s = A(w)
  (bias initialized to 1) and *demodulated*: output channel o is divided by
  sqrt(sum_{i,k} (W_oik s_i)^2 + 1e-8), computed as (W^2 summed over k) @ s^2. We apply the
  style to the activations and the demodulation to the outputs around a shared-weight
  convolution (the paper's non-grouped form, exactly equivalent, and fast on a CPU). After each
  convolution: per-pixel Gaussian **noise** times a learned per-layer strength, a bias, and
  leaky ReLU (slope 0.2, gain sqrt 2).
* Differences from the paper, to fit a CPU: 128-d z and w, a 4-layer mapping network,
  channel counts min(channel_max, channel_base / h) (128 ... 16), bilinear instead of FIR
  resampling, no path-length regularization.

Discriminator: the residual form of the paper. From-RGB 1 x 1 at full size, then per octave
two 3 x 3 convolutions, the second followed by 2 x 2 average pooling, plus a pooled 1 x 1 skip,
summed with gain sqrt(1/2); at the base size a minibatch standard-deviation channel (groups of
up to 4), a 3 x 3 convolution, a fully connected layer and a linear output logit (N, 1).

Images are sRGB-encoded values mapped to [-1, 1], (N, 3, height, width).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core.errors import BadInputError
from .skinparams import ParamRange, bound_params
from .upscaler import blur as gaussian_blur

LRELU_GAIN = math.sqrt(2.0)


@dataclass(frozen=True)
class GanConfig:
    """Architecture of the texture GAN (stored in config.json; rebuilds the networks).

    height, width:    output size (N, 3, height, width); width / height must be an integer
                      aspect ratio and height = base_h x 2^k
    z_dim, w_dim:     latent sizes
    mapping_layers:   fully connected layers in the mapping network
    channel_base, channel_max: channels at block height h are min(channel_max, channel_base // h)
    base_h:           height of the learned constant (its width is base_h x aspect)
    mapping_lr_mul:   learning-rate multiplier of the mapping network
    mbstd_group:      minibatch standard-deviation group size in the discriminator
    mean_base:        add a fixed image, the training maps' mean (set when training starts, kept
                      in the weights as ``base``), to the synthesis output: the network learns
                      how a map differs from the average atlas, whose layout (lips, brows,
                      hairline) it then has from the first step instead of after ~10^5 images
    output:           "rgb" (sRGB images in [-1, 1]) or "skin-params": the 10 channels of
                      :mod:`facegen.texture.skinparams`, which its decoder turns into colour
    channels:         image channels (3 for "rgb", 10 for "skin-params")
    decode_scale:     "skin-params": the colour atlas is decoded at this multiple of the size
    param_range:      "skin-params": the training maps' range (skinparams.ParamRange, JSON in
                      config.json), which the synthesis output is bounded to
                      (skinparams.bound_params); None (absent from the JSON, as in models saved
                      before it existed): unbounded, but for the decoder's clamp to [-1, 1]
    low_rank:         K > 0 (needs mean_base): the map's low frequencies come only from the training
                      maps' own K principal modes (of their maps blurred by ``low_sigma`` texels),
                      with coefficients from an affine layer of w; the synthesis network adds only
                      what is above those frequencies (its output minus its own blur). Free
                      synthesis at 24 kimg left low-frequency blotches across the atlas that no
                      training map has (the atlas features' pattern term 60x the floor's); in this
                      form a blotch is not expressible, and at the first step the generator is
                      already the training maps' Gaussian low-rank model. What the synthesis adds
                      is soft-bounded per texel and channel to HP_BOUND times the training maps'
                      own high-pass standard deviation there (``hp_bound``), so it can add texture
                      where the maps have it (hairline, brows, lips) and no mid-scale blotches
                      where they have none.
    low_sigma:        the blur (texels at ``height``) that splits low from high frequencies
    coef_bank:        N > 0 (needs low_rank): the low-rank coefficients come from a kernel density
                      estimate over the N training maps' own coefficients instead of an affine
                      layer of w: coef = sqrt(1 - h^2) c_j + h eps, j and eps from z (so item i still
                      depends on (seed, i) only), h = ``coef_bandwidth``; mean 0 and covariance I as
                      the training maps' by construction. The coefficients then replace z's first
                      K entries before the mapping network, so the synthesis is conditioned on them.
                      Adversarial training at this budget left the GAN's own coefficient head off
                      the maps' joint distribution (the atlas Fréchet distance 2.5x the floor with
                      its moments whitened; this prior's 0.9x, h = 0.3, on the same synthesis network)
    coef_bandwidth:   h in (0, 1): how far from a training map's coefficients a draw lies
    fill_outside:     "skin-params": decoded texels off the UV islands get the map's mean island
                      colour, as the painter's and the kit's maps have them (the generator's own
                      values there are never trained against anything that matters and showed as
                      a dark frame; 23 % of a 128 px atlas is off the islands)
    """

    height: int = 128
    width: int = 256
    z_dim: int = 128
    w_dim: int = 128
    mapping_layers: int = 4
    channel_base: int = 2048
    channel_max: int = 128
    base_h: int = 4
    mapping_lr_mul: float = 0.01
    mbstd_group: int = 4
    mean_base: bool = False
    output: str = "rgb"
    channels: int = 3
    decode_scale: int = 1
    param_range: ParamRange | None = None
    low_rank: int = 0
    low_sigma: float = 2.0
    fill_outside: bool = False
    coef_bank: int = 0
    coef_bandwidth: float = 0.3

    def __post_init__(self):
        if self.fill_outside and self.output != "skin-params":
            raise BadInputError("fill_outside needs output 'skin-params'", key="fill_outside")
        if self.low_rank < 0 or (self.low_rank and not self.mean_base) or self.low_sigma <= 0:
            raise BadInputError(f"low_rank must be >= 0 and needs mean_base, low_sigma > 0; got {self.low_rank}, "
                                f"{self.low_sigma}", key="low_rank")
        if self.coef_bank < 0 or (self.coef_bank and not self.low_rank) or not 0 < self.coef_bandwidth < 1:
            raise BadInputError(f"coef_bank must be >= 0 and needs low_rank, coef_bandwidth in (0, 1); got "
                                f"{self.coef_bank}, {self.coef_bandwidth}", key="coef_bank")
        if self.coef_bank and self.z_dim <= self.low_rank:
            raise BadInputError(f"coef_bank needs z_dim > low_rank ({self.low_rank}), got {self.z_dim}", key="z_dim")
        if self.param_range is not None and not isinstance(self.param_range, ParamRange):
            object.__setattr__(self, "param_range", ParamRange.from_json(self.param_range))
        if self.param_range is not None and self.output != "skin-params":
            raise BadInputError("a parameter range needs output 'skin-params'", key="param_range")
        if self.output not in ("rgb", "skin-params"):
            raise BadInputError(f"expected output 'rgb' or 'skin-params', got {self.output!r}", key="output")
        want = 3 if self.output == "rgb" else 10
        if self.channels != want:
            raise BadInputError(f"output {self.output!r} has {want} channels, got {self.channels}", key="channels")
        if self.decode_scale < 1 or (self.output == "rgb" and self.decode_scale != 1):
            raise BadInputError(f"decode_scale must be 1 for rgb and >= 1 otherwise, got {self.decode_scale}",
                                key="decode_scale")
        if self.width % self.height or self.width < self.height:
            raise BadInputError(f"width {self.width} must be a multiple of height {self.height}", key="width")
        k = math.log2(self.height / self.base_h) if self.height >= self.base_h else -1
        if k < 0 or k != int(k):
            raise BadInputError(f"height {self.height} must be base_h ({self.base_h}) times a power of 2", key="height")
        for name in ("z_dim", "w_dim", "mapping_layers", "channel_base", "channel_max", "mbstd_group"):
            if getattr(self, name) < 1:
                raise BadInputError(f"must be at least 1, got {getattr(self, name)}", key=name)

    @property
    def out_height(self) -> int:
        """Height of the colour atlas the model gives (after decoding skin parameters)."""
        return self.height * self.decode_scale

    @property
    def aspect(self) -> int:
        return self.width // self.height

    @property
    def block_heights(self) -> list[int]:
        """Heights of the synthesis blocks, base_h ... height."""
        out, h = [], self.base_h
        while h <= self.height:
            out.append(h)
            h *= 2
        return out

    def channels_at(self, h: int) -> int:
        """Feature channels of the blocks at height h."""
        return max(1, min(self.channel_max, self.channel_base // h))

    def to_json(self) -> dict:
        """The JSON of config.json's "gan"; ``param_range`` and ``low_rank`` only when set, so that a config
        without it (and a run's saved architecture, which resuming compares) stays as it was."""
        optional = ("param_range", "low_rank", "low_sigma", "fill_outside", "coef_bank", "coef_bandwidth")
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in optional}
        if self.low_rank:
            out["low_rank"], out["low_sigma"] = self.low_rank, self.low_sigma
        if self.coef_bank:
            out["coef_bank"], out["coef_bandwidth"] = self.coef_bank, self.coef_bandwidth
        if self.fill_outside:
            out["fill_outside"] = True
        if self.param_range is not None:
            out["param_range"] = self.param_range.to_json()
        return out

    @classmethod
    def from_json(cls, d: dict, path=None) -> GanConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(d) - fields)
        if extra:
            raise BadInputError(f"unknown key in the GAN architecture: {extra[0]}", path=path, key=f"gan.{extra[0]}")
        d = dict(d)
        if d.get("param_range") is not None:
            d["param_range"] = ParamRange.from_json(d["param_range"], path=path)
        return cls(**d)


# --------------------------------------------------------------------------------------------
# Equalized-learning-rate layers


def _inference() -> bool:
    return not torch.is_grad_enabled()


class EqLinear(nn.Module):
    """y = x W^T (lr_mul / sqrt(in)) + b lr_mul; weights stored as N(0, 1) / lr_mul."""

    def __init__(self, in_features: int, out_features: int, bias_init: float = 0.0, lr_mul: float = 1.0,
                 activation: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_features, in_features) / lr_mul)
        self.bias = nn.Parameter(torch.full((out_features,), float(bias_init) / lr_mul))
        self.gain = lr_mul / math.sqrt(in_features)
        self.lr_mul = lr_mul
        self.activation = activation

    def forward(self, x):
        """x: (N, in) -> (N, out)."""
        y = F.linear(x, self.weight * self.gain, self.bias * self.lr_mul)
        return F.leaky_relu(y, 0.2) * LRELU_GAIN if self.activation else y


class EqConv(nn.Module):
    """Equalized-learning-rate convolution (stride 1, same padding), optional 2 x 2 average pool after."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, bias: bool = True, activation: bool = True,
                 down: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_ch, in_ch, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(out_ch)) if bias else None
        self.gain = 1.0 / math.sqrt(in_ch * kernel * kernel)
        self.activation = activation
        self.down = down
        self.pad = kernel // 2

    def forward(self, x):
        x = F.conv2d(x, self.weight * self.gain, self.bias, padding=self.pad)
        if self.down:
            x = F.avg_pool2d(x, 2)
        return F.leaky_relu(x, 0.2) * LRELU_GAIN if self.activation else x


# --------------------------------------------------------------------------------------------
# Generator


class MappingNetwork(nn.Module):
    def __init__(self, cfg: GanConfig, num_ws: int):
        super().__init__()
        dims = [cfg.z_dim] + [cfg.w_dim] * cfg.mapping_layers
        self.layers = nn.ModuleList(EqLinear(a, b, lr_mul=cfg.mapping_lr_mul, activation=True)
                                    for a, b in zip(dims[:-1], dims[1:]))
        self.num_ws = num_ws
        self.register_buffer("w_avg", torch.zeros(cfg.w_dim))

    def forward(self, z, psi: float = 1.0, update_avg_beta: float | None = None):
        """z: (N, z_dim) -> ws (N, num_ws, w_dim)."""
        x = z * torch.rsqrt(z.pow(2).mean(1, keepdim=True) + 1e-8)
        for layer in self.layers:
            x = layer(x)
        if update_avg_beta is not None:
            with torch.no_grad():
                self.w_avg.copy_(x.detach().mean(0).lerp(self.w_avg, update_avg_beta))
        if psi != 1.0:
            x = self.w_avg.lerp(x, psi)
        return x.unsqueeze(1).expand(-1, self.num_ws, -1)


class ModulatedConv(nn.Module):
    """Modulated (and optionally demodulated) convolution; ``up`` upsamples x2 bilinearly first."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, w_dim: int, demodulate: bool = True, up: bool = False):
        super().__init__()
        self.affine = EqLinear(w_dim, in_ch, bias_init=1.0)
        self.weight = nn.Parameter(torch.randn(out_ch, in_ch, kernel, kernel))
        self.gain = 1.0 / math.sqrt(in_ch * kernel * kernel)
        self.demodulate = demodulate
        self.up = up
        self.pad = kernel // 2

    def forward(self, x, w):
        """x: (N, in_ch, H, W), w: (N, w_dim) -> (N, out_ch, H', W')."""
        styles = self.affine(w)  # (N, in)
        weight = self.weight * self.gain
        if self.up:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        x = x * styles[:, :, None, None]
        x = F.conv2d(x, weight, padding=self.pad)
        if self.demodulate:
            wsq = weight.pow(2).sum((2, 3))  # (out, in)
            dcoefs = torch.rsqrt(styles.pow(2) @ wsq.t() + 1e-8)  # (N, out)
            x = x.mul_(dcoefs[:, :, None, None]) if _inference() else x * dcoefs[:, :, None, None]
        return x


class SynthesisLayer(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, w_dim: int, size: tuple[int, int], up: bool = False):
        super().__init__()
        self.conv = ModulatedConv(in_ch, out_ch, 3, w_dim, up=up)
        self.noise_strength = nn.Parameter(torch.zeros(()))
        self.bias = nn.Parameter(torch.zeros(out_ch))
        self.size = size  # (H, W) of the output
        self.register_buffer("noise_const", torch.randn(1, 1, *size))

    def forward(self, x, w, noise):
        """noise: (N, 1, H, W), 'const' or None (fresh torch.randn)."""
        x = self.conv(x, w)
        if isinstance(noise, str):
            noise = self.noise_const
        elif noise is None:
            noise = torch.randn(x.shape[0], 1, *self.size, device=x.device, dtype=x.dtype)
        if _inference():  # the same arithmetic in place: these layers are memory-bound on a CPU
            x.add_(noise * self.noise_strength).add_(self.bias[None, :, None, None])
            return F.leaky_relu_(x, 0.2).mul_(LRELU_GAIN)
        x = x + noise * self.noise_strength
        return F.leaky_relu(x + self.bias[None, :, None, None], 0.2) * LRELU_GAIN


class ToRGB(nn.Module):
    """Modulated 1 x 1 to the output channels (RGB, or the skin-parameter channels)."""

    def __init__(self, in_ch: int, w_dim: int, channels: int = 3):
        super().__init__()
        self.conv = ModulatedConv(in_ch, channels, 1, w_dim, demodulate=False)
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x, w):
        return self.conv(x, w) + self.bias[None, :, None, None]


class SynthesisBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, w_dim: int, size: tuple[int, int], first: bool, channels: int = 3):
        super().__init__()
        self.first = first
        if first:
            self.const = nn.Parameter(torch.randn(out_ch, *size))
            self.conv0 = None
        else:
            self.conv0 = SynthesisLayer(in_ch, out_ch, w_dim, size, up=True)
        self.conv1 = SynthesisLayer(out_ch, out_ch, w_dim, size)
        self.torgb = ToRGB(out_ch, w_dim, channels)
        self.num_conv = 1 if first else 2

    def forward(self, x, img, ws, noises):
        """ws: (N, num_conv + 1, w_dim) for this block's convolutions and to-RGB."""
        k = 0
        if self.first:
            # channels-last activations run the convolutions about twice as fast on a CPU
            x = self.const.unsqueeze(0).expand(ws.shape[0], -1, -1, -1).contiguous(memory_format=torch.channels_last)
        else:
            x = self.conv0(x, ws[:, 0], noises[0])
            k = 1
        x = self.conv1(x, ws[:, k], noises[k])
        rgb = self.torgb(x, ws[:, k + 1])
        if img is not None:
            img = F.interpolate(img, scale_factor=2, mode="bilinear", align_corners=False)
            rgb = rgb + img
        return x, rgb


class Generator(nn.Module):
    """z (N, z_dim) -> images (N, 3, height, width) in about [-1, 1] (sRGB-encoded / 2 - 1)."""

    # Recorded by facegen.texture.sample.load_texture_gan on a loaded model.
    source: Path
    model_config: dict

    def __init__(self, cfg: GanConfig):
        super().__init__()
        self.cfg = cfg
        blocks, in_ch = [], 0
        for j, h in enumerate(cfg.block_heights):
            out_ch = cfg.channels_at(h)
            blocks.append(SynthesisBlock(in_ch, out_ch, cfg.w_dim, (h, h * cfg.aspect), first=(j == 0),
                                         channels=cfg.channels))
            in_ch = out_ch
        self.blocks = nn.ModuleList(blocks)
        # w indices: block 0 uses [0, 1]; block j >= 1 uses [2j - 1, 2j, 2j + 1] (to-RGB shares the next conv's w).
        self.num_ws = 2 * len(blocks)
        self.mapping = MappingNetwork(cfg, self.num_ws)
        if cfg.mean_base:
            self.register_buffer("base", torch.zeros(1, cfg.channels, cfg.height, cfg.width))
            # Start from the mean map itself: the to-RGB weights begin at zero (they get gradients
            # from the first step), else the untrained synthesis' saturated colours swamp the base.
            with torch.no_grad():
                for b in self.blocks:
                    b.torgb.conv.weight.zero_()
        if cfg.output == "skin-params":
            # The islands' texels (1) at the generator's size, set from the template when training
            # starts: the per-map channels are averaged over them when decoding.
            self.register_buffer("inside", torch.ones(cfg.height, cfg.width))
            # Per-texel bound of the decoded residual (skinparams.residual_bound of the training
            # maps, set by training; RESIDUAL, no bound, until then).
            self.register_buffer("residual_bound", torch.full((cfg.height, cfg.width), 0.1))
        if cfg.low_rank:
            # The training maps' low-frequency principal modes, each scaled by its standard deviation
            # (set when training starts, :func:`low_rank_basis`), so coefficients ~ N(0, 1) span the data.
            self.register_buffer("basis", torch.zeros(cfg.low_rank, cfg.channels, cfg.height, cfg.width))
            self.register_buffer("hp_bound", torch.ones(cfg.channels, cfg.height, cfg.width))
            self.coef = EqLinear(cfg.w_dim, cfg.low_rank)
            # Calibration of the coefficients' first two moments to the training maps' (mean 0,
            # covariance I by construction of the basis): coef' = (coef - shift) @ matrix.
            # Identity while training; set on the exported generator (calibrate_coefficients).
            self.register_buffer("coef_shift", torch.zeros(cfg.low_rank))
            self.register_buffer("coef_matrix", torch.eye(cfg.low_rank))
        if cfg.coef_bank:
            # the training maps' own coefficients (set when training starts, low_rank_coefficients)
            self.register_buffer("coef_values", torch.zeros(cfg.coef_bank, cfg.low_rank))

    def decode(self, x: torch.Tensor) -> torch.Tensor:
        """Generator output -> sRGB-encoded colour (N, 3, out_height, out_width) in [-1, 1]."""
        if self.cfg.output == "rgb":
            return x
        from .skinparams import decode, linear_to_srgb_torch

        h = self.cfg.out_height
        lin = decode(x, self.inside > 0.5, (h, h * self.cfg.aspect), self.residual_bound)
        if self.cfg.fill_outside:
            m = F.interpolate(self.inside[None, None], size=lin.shape[2:], mode="nearest") > 0.5
            mean = (lin * m).sum((2, 3), keepdim=True) / m.sum().clamp(min=1)
            lin = torch.where(m, lin, mean)
        return linear_to_srgb_torch(lin) * 2 - 1

    def noise_shapes(self) -> list[tuple[int, int]]:
        """(H, W) of each noise input, in layer order."""
        out = []
        for b in self.blocks:
            out += [b.conv1.size] if b.first else [b.conv0.size, b.conv1.size]
        return out

    def make_noise(self, generators: list[torch.Generator]) -> list[torch.Tensor]:
        """One noise tensor (N, 1, H, W) per layer, item n drawn from ``generators[n]`` only."""
        per_item = [[torch.randn(1, 1, h, w, generator=g) for h, w in self.noise_shapes()] for g in generators]
        return [torch.cat([items[k] for items in per_item]) for k in range(len(self.noise_shapes()))]

    def prior_coefficients(self, z: torch.Tensor) -> torch.Tensor | None:
        """(N, K) low-rank coefficients of latents z from the training maps' kernel density
        (``coef_bank``; None without one): map j = the quantile of z[:, K] among the N maps, the
        offset z[:, :K]. Elementwise in the batch (item i depends on its own z only)."""
        if not self.cfg.coef_bank:
            return None
        k, h = self.cfg.low_rank, self.cfg.coef_bandwidth
        j = (torch.special.ndtr(z[:, k].double()) * self.cfg.coef_bank).long().clamp(0, self.cfg.coef_bank - 1)
        return math.sqrt(1 - h * h) * self.coef_values[j] + h * z[:, :k]

    def latent_input(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(mapping input, coefficients): with a coefficient bank the coefficients replace z's
        first K entries, so w (and the synthesis) knows the low-rank base it adds to."""
        coef = self.prior_coefficients(z)
        return (z if coef is None else torch.cat([coef, z[:, self.cfg.low_rank:]], 1)), coef

    def synthesis(self, ws, noise=None, coef: torch.Tensor | None = None):
        """ws: (N, num_ws, w_dim); noise: list of (N, 1, H, W) per layer, 'const' or None (random);
        coef: (N, K) low-rank coefficients (a coefficient bank's, :meth:`latent_input`; None: the
        affine layer of w's)."""
        x = img = None
        layer = 0
        w_index = 0
        for b in self.blocks:
            noises = [noise[layer + k] if isinstance(noise, list) else noise for k in range(b.num_conv)]
            x, img = b(x, img, ws[:, w_index: w_index + b.num_conv + 1], noises)
            layer += b.num_conv
            w_index += b.num_conv
        if self.cfg.low_rank:
            if coef is None:
                coef = (self.coef(ws[:, 0]) - self.coef_shift) @ self.coef_matrix
            high = self.hp_bound * torch.tanh((img - blur(img, self.cfg.low_sigma)) / self.hp_bound)
            img = high + self.base + torch.einsum("nk,kchw->nchw", coef, self.basis)
        elif self.cfg.mean_base:
            img = img + self.base
        if self.cfg.param_range is not None:  # the training maps' range (elementwise per item: batch-independent)
            img = bound_params(img, self.cfg.param_range, self.inside > 0.5)
        return img

    def forward(self, z, psi: float = 1.0, noise=None, update_avg_beta: float | None = None):
        """z: (N, z_dim) -> (N, 3, height, width)."""
        if z.ndim != 2 or z.shape[1] != self.cfg.z_dim:
            raise ValueError(f"expected z of shape (N, {self.cfg.z_dim}), got {tuple(z.shape)}")
        z, coef = self.latent_input(z)
        ws = self.mapping(z, psi, update_avg_beta)
        return self.synthesis(ws, noise, coef)


def blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """The low-rank split's Gaussian blur: upscaler.blur with edges replicated."""
    return gaussian_blur(x, sigma, mode="replicate")


@torch.no_grad()
def calibrate_coefficients(G: Generator, count: int = 4096, seed: int = 0) -> dict:
    """Set a low-rank generator's coefficient calibration so that over ``count`` latents its
    coefficients have the training maps' mean (0) and covariance (I): whitening by the
    generated covariance's inverse square root. Adversarial training leaves the mapping
    network's coefficient distribution under-dispersed (0.77 of the training maps' spread
    in every colour feature after 43 kimg); the calibration keeps its learned shape and
    corrects its first two moments, from the training maps' known moments only. Returns the
    generated coefficients' mean |shift| and standard deviations before calibration."""
    z = torch.randn(count, G.cfg.z_dim, generator=torch.Generator().manual_seed(seed))
    c = G.coef(G.mapping(z)[:, 0]).double()
    mean = c.mean(0)
    cov = torch.cov(c.T)
    vals, vecs = torch.linalg.eigh(cov)
    inv_sqrt = vecs @ torch.diag(vals.clamp(min=1e-8).rsqrt()) @ vecs.T
    G.coef_shift.copy_(mean.float())
    G.coef_matrix.copy_(inv_sqrt.float())
    return {"count": count, "std_before": [round(float(v), 4) for v in cov.diagonal().sqrt()],
            "mean_before_abs": round(float(mean.abs().mean()), 4)}


HP_BOUND = 3.0  # high-pass bound of a low-rank generator, in the training maps' standard deviations
HP_FLOOR = 0.02  # ... and at least this (model units), where the maps have next to none


def high_pass_bound(maps: np.ndarray, sigma: float) -> torch.Tensor:
    """(C, H, W): HP_BOUND x the per-texel root mean square over ``maps`` (N, C, H, W) of their
    high-pass part (map minus its blur by sigma; its mean over the maps is near 0, so about its
    standard deviation), at least HP_FLOOR."""
    with torch.no_grad():
        x = torch.from_numpy(np.asarray(maps, np.float32))
        high = x - blur(x, sigma)
    return (HP_BOUND * high.double().square().mean(0).sqrt()).clamp(min=HP_FLOOR).float()


def low_rank_coefficients(maps: np.ndarray, basis: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, K): each of ``maps`` (N, C, H, W)' coefficients on a :func:`low_rank_basis` of them
    (least squares on the maps blurred by sigma, about their mean): mean 0, covariance I."""
    with torch.no_grad():
        low = blur(torch.from_numpy(np.asarray(maps, np.float32)), sigma).double()
        flat = (low - low.mean(0, keepdim=True)).reshape(len(low), -1)
        b = basis.reshape(len(basis), -1).double()
        return torch.linalg.solve(b @ b.T, b @ flat.T).T.float()


def low_rank_basis(maps: np.ndarray, k: int, sigma: float) -> torch.Tensor:
    """(k, C, H, W): the top k principal modes of ``maps`` (N, C, H, W) blurred by sigma, each
    times its standard deviation over the maps (unit coefficients span the data)."""
    with torch.no_grad():
        low = blur(torch.from_numpy(np.asarray(maps, np.float32)), sigma).double()
    n = low.shape[0]
    if k > n - 1:
        raise BadInputError(f"low_rank {k} needs more than {k} training maps, got {n}", key="low_rank")
    flat = (low - low.mean(0, keepdim=True)).reshape(n, -1)
    _, s, vt = torch.linalg.svd(flat, full_matrices=False)
    return (vt[:k] * (s[:k, None] / math.sqrt(n - 1))).reshape(k, *low.shape[1:]).float()


# --------------------------------------------------------------------------------------------
# Discriminator


class DBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv0 = EqConv(in_ch, in_ch, 3)
        self.conv1 = EqConv(in_ch, out_ch, 3, down=True)
        self.skip = EqConv(in_ch, out_ch, 1, bias=False, activation=False, down=True)

    def forward(self, x):
        return (self.skip(x) + self.conv1(self.conv0(x))) * math.sqrt(0.5)


class Discriminator(nn.Module):
    """images (N, 3, height, width) -> logits (N, 1)."""

    def __init__(self, cfg: GanConfig):
        super().__init__()
        self.cfg = cfg
        heights = cfg.block_heights[::-1]  # height ... base_h
        self.fromrgb = EqConv(cfg.channels, cfg.channels_at(heights[0]), 1)
        self.blocks = nn.ModuleList(DBlock(cfg.channels_at(h), cfg.channels_at(h // 2)) for h in heights[:-1])
        c = cfg.channels_at(cfg.base_h)
        self.conv = EqConv(c + 1, c, 3)
        self.fc = EqLinear(c * cfg.base_h * cfg.base_h * cfg.aspect, c, activation=True)
        self.out = EqLinear(c, 1)

    def minibatch_std(self, x):
        n, c, h, w = x.shape
        g = min(self.cfg.mbstd_group, n)
        while n % g:
            g -= 1
        y = x.reshape(g, n // g, c, h, w)
        y = (y - y.mean(0)).pow(2).mean(0).add(1e-8).sqrt().mean((1, 2, 3))  # (n // g,)
        y = y.reshape(1, n // g, 1, 1, 1).expand(g, -1, 1, h, w).reshape(n, 1, h, w)
        return torch.cat([x, y], 1)

    def forward(self, img):
        cfg = self.cfg
        if img.ndim != 4 or tuple(img.shape[1:]) != (cfg.channels, cfg.height, cfg.width):
            raise ValueError(f"expected images (N, {cfg.channels}, {cfg.height}, {cfg.width}), got {tuple(img.shape)}")
        x = self.fromrgb(img.contiguous(memory_format=torch.channels_last))
        for b in self.blocks:
            x = b(x)
        x = self.conv(self.minibatch_std(x))
        return self.out(self.fc(x.flatten(1)))


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# --------------------------------------------------------------------------------------------
# Per-item randomness


def item_generator(seed: int, index: int) -> torch.Generator:
    """A torch generator seeded from (seed, index) only (numpy SeedSequence, 63 bits)."""
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(2, np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 31 | int(state[1]) >> 1)


def item_inputs(G: Generator, seed: int, indices) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """z (N, z_dim) and per-layer noise for items ``indices`` of ``seed``; each item's draws
    come from its own generator, z first, then the noise maps in layer order."""
    gens = [item_generator(seed, i) for i in indices]
    z = torch.stack([torch.randn(G.cfg.z_dim, generator=g) for g in gens])
    return z, G.make_noise(gens)
