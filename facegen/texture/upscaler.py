"""A compact ESRGAN-style super-resolution network for albedo atlases, its degradations and tiled inference.

Written from the papers' descriptions (Wang et al., "ESRGAN", ECCV workshops 2018; Wang, Xie,
Dong and Shan, "Real-ESRGAN", ICCV workshops 2021); no Real-ESRGAN code is used.

Network (:class:`Upscaler`), on sRGB-encoded values in [0, 1], (N, 3, h, w) -> (N, 3, s h, s w):

* a 3 x 3 head convolution to ``features`` channels;
* ``blocks`` residual-in-residual dense blocks (RRDB), each ``rdb_per_block`` residual dense
  blocks: ``dense_layers`` 3 x 3 convolutions of ``growth`` channels, each seeing the block
  input and all earlier outputs, fused back to ``features`` by a 1 x 1 convolution (a "lite"
  choice: ESRGAN fuses with a 3 x 3), scaled by 0.2 and added to the input; the RRDB adds its
  own residual, also scaled by 0.2; then a 3 x 3 trunk convolution and the long skip;
* log2(scale) stages of x2: a 3 x 3 convolution to 4 c channels and a pixel shuffle, the
  channels halving each stage (not under 8); the last stage produces the RGB residual
  directly (3 x 4 channels, shuffled);
* the output is that residual plus the bilinear upsampling of the input, so an untrained
  network is a bilinear upscaler;
* optionally a **layout detail map** for atlases of one fixed UV layout: the mean, over the
  training maps, of what the real map has that the bilinear upsampling of its shrunk copy lacks
  (lip and eyelid lines, brow edges, island borders sit at the same texels in every map),
  stored for the ``layout_texels`` output texels where it is largest, and added times a gain
  per texel and channel that a 1 x 1 convolution predicts from the trunk's features (1 before
  training), so each map gets its own contrast. It applies where the input is the whole atlas
  (``layout`` pixels) or a crop of it whose ``offset`` is given.

No batch normalization (as in ESRGAN), so a tile's result depends only on the pixels within
the receptive field: :func:`upscale_tiled` runs bounded-memory tiles with ``pad`` pixels of
context (at least the receptive radius) and cross-fades the tiles' overlaps linearly, giving
the untiled result up to float rounding.

Training pairs come from :func:`degrade` (second-order degradations in the Real-ESRGAN manner,
simplified): Gaussian blur, bicubic (antialiased) downsampling by the scale, Gaussian noise,
an 8 x 8 DCT quantization (JPEG-like, quality 60-95) and 8-bit rounding.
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


@dataclass(frozen=True)
class UpscalerConfig:
    """Architecture (stored in config.json)."""

    scale: int = 8
    features: int = 32
    blocks: int = 2
    rdb_per_block: int = 2
    dense_layers: int = 2
    growth: int = 16
    up_features: int = 32
    layout: tuple[int, int] | None = None   # input atlas (h, w) the layout detail map covers
    layout_texels: int = 0                   # output texels it stores; 0: no layout detail

    def __post_init__(self):
        if self.scale not in (2, 4, 8):
            raise BadInputError(f"scale must be 2, 4 or 8, got {self.scale}", key="scale")
        for name in ("features", "blocks", "rdb_per_block", "dense_layers", "growth", "up_features"):
            if getattr(self, name) < 1:
                raise BadInputError(f"must be at least 1, got {getattr(self, name)}", key=name)
        if self.layout is not None:
            object.__setattr__(self, "layout", tuple(int(v) for v in self.layout))
            if len(self.layout) != 2 or min(self.layout) < 1:
                raise BadInputError(f"expected the atlas size [h, w], got {list(self.layout)}", key="layout")
        texels = 0 if self.layout is None else self.layout[0] * self.layout[1] * self.scale ** 2
        if not 0 <= self.layout_texels <= texels or (self.layout is not None and self.layout_texels == 0):
            raise BadInputError(f"layout_texels must be 1 .. {texels} with a layout and 0 without one, got "
                                f"{self.layout_texels}", key="layout_texels")

    @property
    def stages(self) -> int:
        return int(math.log2(self.scale))

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["layout"] = None if self.layout is None else list(self.layout)
        return d

    @classmethod
    def from_json(cls, d: dict, path=None) -> UpscalerConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(d) - fields)
        if extra:
            raise BadInputError(f"unknown key in the upscaler architecture: {extra[0]}", path=path,
                                key=f"upscaler.{extra[0]}")
        return cls(**d)


def _act(x):
    return F.leaky_relu(x, 0.2, inplace=not torch.is_grad_enabled())


class DenseBlock(nn.Module):
    def __init__(self, features: int, growth: int, layers: int):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(features + k * growth, growth, 3, padding=1) for k in range(layers))
        self.fuse = nn.Conv2d(features + layers * growth, features, 1)

    def forward(self, x):
        feats = [x]
        for conv in self.convs:
            feats.append(_act(conv(torch.cat(feats, 1))))
        return x + 0.2 * self.fuse(torch.cat(feats, 1))


class RRDB(nn.Module):
    def __init__(self, cfg: UpscalerConfig):
        super().__init__()
        self.rdbs = nn.Sequential(*[DenseBlock(cfg.features, cfg.growth, cfg.dense_layers)
                                    for _ in range(cfg.rdb_per_block)])

    def forward(self, x):
        return x + 0.2 * self.rdbs(x)


class Upscaler(nn.Module):
    """(N, 3, h, w) sRGB in [0, 1] -> (N, 3, scale h, scale w), not clamped."""

    # Recorded by facegen.texture.sample.load_upscaler on a loaded model.
    source: Path
    model_config: dict
    detail = None  # the detail synthesizer stored with it (facegen.texture.detail.DetailModel), if any

    def __init__(self, cfg: UpscalerConfig = UpscalerConfig()):
        super().__init__()
        self.cfg = cfg
        self.head = nn.Conv2d(3, cfg.features, 3, padding=1)
        self.body = nn.Sequential(*[RRDB(cfg) for _ in range(cfg.blocks)])
        self.trunk = nn.Conv2d(cfg.features, cfg.features, 3, padding=1)
        ups, c = [], cfg.features
        for k in range(cfg.stages):
            last = k == cfg.stages - 1
            out_c = 3 if last else max(8, (cfg.up_features if k == 0 else c) // 2)
            ups.append(nn.Conv2d(c, 4 * out_c, 3, padding=1))
            c = out_c
        self.ups = nn.ModuleList(ups)
        with torch.no_grad():  # start as the bilinear upscaler
            self.ups[-1].weight.mul_(0.1)
            self.ups[-1].bias.zero_()
        if cfg.layout_texels:
            self.gain = nn.Conv2d(cfg.features, 3, 1)
            nn.init.zeros_(self.gain.weight)
            nn.init.zeros_(self.gain.bias)
            # Sparse: flat output-texel indices and their RGB detail (the rest of the map is 0).
            self.register_buffer("layout_index", torch.zeros(cfg.layout_texels, dtype=torch.int32))
            self.register_buffer("layout_value", torch.zeros(cfg.layout_texels, 3))
        self._texel_key, self._texel_rc = None, None

    def set_layout_detail(self, detail: torch.Tensor) -> float:
        """Keep the ``layout_texels`` largest texels of a dense (3, s h, s w) detail map;
        returns the fraction of its energy kept."""
        if not self.cfg.layout_texels:
            raise ValueError("this upscaler has no layout detail (layout_texels is 0)")
        h, w = self.cfg.layout
        s = self.cfg.scale
        if tuple(detail.shape) != (3, s * h, s * w):
            raise ValueError(f"expected a detail map (3, {s * h}, {s * w}), got {tuple(detail.shape)}")
        flat = detail.reshape(3, -1).float()
        energy = (flat ** 2).sum(0)
        keep = torch.topk(energy, self.cfg.layout_texels).indices.sort().values
        with torch.no_grad():
            self.layout_index.copy_(keep.to(torch.int32))
            self.layout_value.copy_(flat[:, keep].T)
        return float(energy[keep].sum() / energy.sum().clamp(min=1e-30))

    def layout_detail(self) -> torch.Tensor | None:
        """The dense (1, 3, s h, s w) layout detail map, for pictures and checks (forward uses the sparse form)."""
        if not self.cfg.layout_texels:
            return None
        h, w = self.cfg.layout
        s = self.cfg.scale
        d = torch.zeros(3, s * h * s * w)
        d[:, self.layout_index.long()] = self.layout_value.float().T
        return d.view(1, 3, s * h, s * w)

    def _layout_rows_cols(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Output row and column of each stored texel (kept until the buffers change)."""
        key = (self.layout_index.data_ptr(), self.layout_index._version)
        if self._texel_key != key:
            width = self.cfg.layout[1] * self.cfg.scale
            idx = self.layout_index.long()
            self._texel_rc, self._texel_key = (idx // width, idx % width), key
        return self._texel_rc

    def _add_layout(self, out: torch.Tensor, gain: torch.Tensor, corners: list[tuple[int, int]]) -> None:
        """out += (1 + bilinear(gain)) * detail on the stored texels inside each image's window.

        The same as upsampling the gain like F.interpolate(bilinear, align_corners=False) and
        multiplying the dense map, but only at the 8 % of texels that hold detail (a full-size
        3-channel bilinear upsampling costs more than the rest of the layout branch together).
        """
        s = self.cfg.scale
        (H, W), (h, w) = self.cfg.layout, gain.shape[2:]
        rows, cols = self._layout_rows_cols()
        flat_out = out.view(out.shape[0], 3, -1)
        flat_gain = gain.reshape(gain.shape[0], 3, -1)

        def taps(pos: torch.Tensor, size: int):
            src = ((pos.float() + 0.5) / s - 0.5).clamp(min=0.0)
            lo = src.floor().long().clamp(max=size - 1)
            return lo, (lo + 1).clamp(max=size - 1), src - lo.float()

        for i, (oy, ox) in enumerate(corners):
            if oy < 0 or ox < 0 or oy + h > H or ox + w > W:
                raise ValueError(f"a {h} x {w} input at {(oy, ox)} does not lie in the {H} x {W} layout")
            inside = (rows >= oy * s) & (rows < (oy + h) * s) & (cols >= ox * s) & (cols < (ox + w) * s)
            sel = inside.nonzero().squeeze(1)
            ly, lx = rows[sel] - oy * s, cols[sel] - ox * s
            y0, y1, fy = taps(ly, h)
            x0, x1, fx = taps(lx, w)
            g = flat_gain[i]
            g = ((g[:, y0 * w + x0] * (1 - fx) + g[:, y0 * w + x1] * fx) * (1 - fy)
                 + (g[:, y1 * w + x0] * (1 - fx) + g[:, y1 * w + x1] * fx) * fy)
            flat_out[i].index_add_(1, ly * (w * s) + lx, (1 + g) * self.layout_value[sel].T.to(out.dtype))

    def receptive_radius(self) -> float:
        """Half-width of the receptive field in input pixels (3 x 3 convolutions at each scale)."""
        cfg = self.cfg
        low = 1 + cfg.blocks * cfg.rdb_per_block * cfg.dense_layers + 1 + 1  # head, dense, trunk, first up
        return low + sum(0.5 ** k for k in range(1, cfg.stages)) + 1  # +1 for bilinear sampling

    def forward(self, x, offset=None):
        """``offset``: where (row, column, input pixels) ``x`` lies in the layout's atlas, or a list
        of such corners, one per image; without it the layout detail applies only when ``x`` is
        the whole atlas."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected images (N, 3, h, w), got {tuple(x.shape)}")
        s = self.cfg.scale
        base = F.interpolate(x, scale_factor=s, mode="bilinear", align_corners=False)
        f = self.head(x.contiguous(memory_format=torch.channels_last))
        trunk = f = f + self.trunk(self.body(f))
        for k, conv in enumerate(self.ups):
            f = F.pixel_shuffle(conv(f), 2)
            if k < len(self.ups) - 1:
                f = _act(f)
        out = base + f
        if self.cfg.layout_texels and offset is None and tuple(x.shape[2:]) == self.cfg.layout:
            offset = (0, 0)
        if self.cfg.layout_texels and offset is not None:
            corners = list(offset) if isinstance(offset, list) else [tuple(offset)] * x.shape[0]
            if len(corners) != x.shape[0]:
                raise ValueError(f"{len(corners)} offsets for {x.shape[0]} images")
            out = out.contiguous()  # _add_layout writes through a flat view
            self._add_layout(out, self.gain(trunk), corners)
        return out


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# --------------------------------------------------------------------------------------------
# Tiled inference


def _ramp(length: int, fade: int, start_edge: bool, end_edge: bool) -> torch.Tensor:
    """1-D blending weights: linear fades of ``fade`` px at inner ends, 1 at image edges."""
    w = torch.ones(length)
    if fade > 0:
        ramp = (torch.arange(fade, dtype=torch.float32) + 0.5) / fade
        if not start_edge:
            w[:fade] = ramp
        if not end_edge:
            w[-fade:] = ramp.flip(0)
    return w


def _tile_starts(size: int, tile: int, overlap: int) -> list[int]:
    if size <= tile:
        return [0]
    step = tile - overlap
    starts = list(range(0, size - tile, step)) + [size - tile]
    return sorted(set(starts))


@torch.no_grad()
def upscale_tiled(net: Upscaler, x: torch.Tensor, tile: int = 128, overlap: int = 8, pad: int | None = None) -> torch.Tensor:
    """Upscale (N, 3, h, w) in tiles of ``tile`` x ``tile`` input pixels.

    Each tile is run with ``pad`` pixels of context on every side (default: the receptive
    radius, rounded up, + 2; clipped at the image border), the context is cropped from its
    output, and neighbouring tiles, which overlap by ``overlap`` pixels, are cross-faded
    linearly. Peak memory is that of one padded tile. Returns (N, 3, s h, s w).
    """
    s = net.cfg.scale
    n, c, h, w = x.shape
    if pad is None:
        pad = int(math.ceil(net.receptive_radius())) + 2
    if tile <= overlap:
        raise BadInputError(f"tile {tile} must be larger than the overlap {overlap}", key="tile")
    if h <= tile and w <= tile:
        return net(x)
    whole_layout = net.cfg.layout_texels and (h, w) == net.cfg.layout
    out = torch.zeros(n, c, h * s, w * s)
    weight = torch.zeros(1, 1, h * s, w * s)
    for y0 in _tile_starts(h, tile, overlap):
        th = min(tile, h)
        for x0 in _tile_starts(w, tile, overlap):
            tw = min(tile, w)
            py0, px0 = max(0, y0 - pad), max(0, x0 - pad)
            py1, px1 = min(h, y0 + th + pad), min(w, x0 + tw + pad)
            y = net(x[:, :, py0:py1, px0:px1], offset=(py0, px0) if whole_layout else None)
            oy, ox = (y0 - py0) * s, (x0 - px0) * s
            y = y[:, :, oy: oy + th * s, ox: ox + tw * s]
            fade = overlap * s
            wy = _ramp(th * s, fade, y0 == 0, y0 + th >= h)
            wx = _ramp(tw * s, fade, x0 == 0, x0 + tw >= w)
            wt = (wy[:, None] * wx[None, :])[None, None]
            out[:, :, y0 * s: (y0 + th) * s, x0 * s: (x0 + tw) * s] += y * wt
            weight[:, :, y0 * s: (y0 + th) * s, x0 * s: (x0 + tw) * s] += wt
    return out / weight


def upscale_image(net: Upscaler, image: np.ndarray, tile: int = 128, overlap: int = 8) -> np.ndarray:
    """Upscale one (h, w, 3) sRGB-encoded float image in [0, 1] -> (s h, s w, 3) float32 in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32).transpose(2, 0, 1))[None]
    y = upscale_tiled(net.eval(), x, tile=tile, overlap=overlap)
    return y[0].clamp(0, 1).permute(1, 2, 0).contiguous().numpy()


# --------------------------------------------------------------------------------------------
# Degradations for training pairs


def gaussian_kernel(sigma: float, radius: int | None = None) -> torch.Tensor:
    radius = max(1, int(math.ceil(3 * sigma))) if radius is None else radius
    t = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (t / max(sigma, 1e-6)) ** 2)
    return k / k.sum()


def blur(x: torch.Tensor, sigma: float, mode: str = "reflect") -> torch.Tensor:
    """Separable Gaussian blur of (N, C, H, W), edges padded by ``mode`` ("reflect", or
    "replicate"; reflect falls back to replicate on images smaller than the kernel). Each item
    on its own: batch-independent."""
    if sigma <= 0:
        return x
    k = gaussian_kernel(sigma).to(x.dtype)
    r = len(k) // 2
    c = x.shape[1]
    if mode == "reflect" and min(x.shape[2:]) <= r:
        mode = "replicate"
    x = F.pad(x, (r, r, r, r), mode=mode)
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)


def downscale(x: torch.Tensor, scale: int) -> torch.Tensor:
    """Antialiased bicubic downscaling of (N, C, H, W) by an integer factor."""
    return F.interpolate(x, size=(x.shape[2] // scale, x.shape[3] // scale), mode="bicubic", antialias=True,
                         align_corners=False)


def bicubic_up(x: torch.Tensor, scale: int) -> torch.Tensor:
    return F.interpolate(x, scale_factor=scale, mode="bicubic", align_corners=False)


_JPEG_LUMA = torch.tensor([
    [16, 11, 10, 16, 24, 40, 51, 61], [12, 12, 14, 19, 26, 58, 60, 55], [14, 13, 16, 24, 40, 57, 69, 56],
    [14, 17, 22, 29, 51, 87, 80, 62], [18, 22, 37, 56, 68, 109, 103, 77], [24, 35, 55, 64, 81, 104, 113, 92],
    [49, 64, 78, 87, 103, 121, 120, 101], [72, 92, 95, 98, 112, 100, 103, 99]], dtype=torch.float32)
_JPEG_CHROMA = torch.full((8, 8), 99.0)
_JPEG_CHROMA[:4, :4] = torch.tensor([[17, 18, 24, 47], [18, 21, 26, 66], [24, 26, 56, 99], [47, 66, 99, 99]],
                                    dtype=torch.float32)


def _dct_matrix(n: int = 8) -> torch.Tensor:
    k = torch.arange(n, dtype=torch.float32)
    m = torch.cos(math.pi * (2 * k[None] + 1) * k[:, None] / (2 * n)) * math.sqrt(2.0 / n)
    m[0] /= math.sqrt(2.0)
    return m  # orthonormal DCT-II: coefficients = m @ block @ m.T


def jpeg_like(x: torch.Tensor, quality: float) -> torch.Tensor:
    """Quantize 8 x 8 DCT blocks of YCbCr (no chroma subsampling) with the JPEG tables at ``quality``.

    x: (N, 3, H, W) in [0, 1], H and W padded internally to multiples of 8.
    """
    n, _, h, w = x.shape
    ph, pw = (-h) % 8, (-w) % 8
    x = F.pad(x, (0, pw, 0, ph), mode="replicate") * 255.0
    r, g, b = x[:, 0], x[:, 1], x[:, 2]
    ycc = torch.stack([0.299 * r + 0.587 * g + 0.114 * b - 128,
                       -0.168736 * r - 0.331264 * g + 0.5 * b,
                       0.5 * r - 0.418688 * g - 0.081312 * b], 1)
    q = 5000.0 / quality if quality < 50 else 200.0 - 2 * quality
    tables = torch.stack([_JPEG_LUMA, _JPEG_CHROMA, _JPEG_CHROMA]) * q / 100.0
    tables = tables.clamp(min=1.0)
    H, W = ycc.shape[2:]
    blocks = ycc.reshape(n, 3, H // 8, 8, W // 8, 8).permute(0, 1, 2, 4, 3, 5)  # (n, 3, bh, bw, 8, 8)
    m = _dct_matrix()
    coef = m @ blocks @ m.T
    t = tables[None, :, None, None]
    coef = torch.round(coef / t) * t
    blocks = m.T @ coef @ m
    ycc = blocks.permute(0, 1, 2, 4, 3, 5).reshape(n, 3, H, W)
    y, cb, cr = ycc[:, 0] + 128, ycc[:, 1], ycc[:, 2]
    rgb = torch.stack([y + 1.402 * cr, y - 0.344136 * cb - 0.714136 * cr, y + 1.772 * cb], 1) / 255.0
    return rgb[:, :, :h, :w]


def srgb_decode(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0, 1)
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def srgb_encode(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0, 1)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=1e-12) ** (1 / 2.4) - 0.055)


def atlas_downscale(x: torch.Tensor, scale: int) -> torch.Tensor:
    """Box-filter (N, 3, H, W) sRGB by ``scale`` in linear light: how GAN training stacks are made
    (:func:`facegen.texture.pixels.downsample_atlas`), so the GAN's output looks like these."""
    return srgb_encode(F.avg_pool2d(srgb_decode(x), scale))


@dataclass(frozen=True)
class DegradeConfig:
    """Ranges of the training degradations (each draw per image).

    clean_prob: chance of the plain linear-light box downscale (:func:`atlas_downscale`, what
    the GAN learned from) instead of blur + bicubic + noise + JPEG.
    """

    clean_prob: float = 0.5

    blur_sigma: tuple[float, float] = (0.2, 1.2)   # in output pixels, before downscaling
    noise_prob: float = 0.5
    noise_sigma: tuple[float, float] = (0.0, 0.015)
    jpeg_prob: float = 0.5
    jpeg_quality: tuple[float, float] = (60.0, 95.0)


def degrade(hr: torch.Tensor, scale: int, generator: torch.Generator | None = None,
            cfg: DegradeConfig = DegradeConfig()) -> torch.Tensor:
    """Low-resolution training inputs for high-resolution (N, 3, H, W) sRGB in [0, 1] -> (N, 3, H/s, W/s)."""

    def uniform(lo_hi):
        lo, hi = lo_hi
        return float(lo + (hi - lo) * torch.rand((), generator=generator))

    out = []
    for img in hr:
        if torch.rand((), generator=generator) < cfg.clean_prob:
            out.append(torch.round(atlas_downscale(img[None], scale) * 255.0) / 255.0)
            continue
        x = blur(img[None], uniform(cfg.blur_sigma))
        x = downscale(x, scale)
        if torch.rand((), generator=generator) < cfg.noise_prob:
            x = x + torch.randn(x.shape, generator=generator) * uniform(cfg.noise_sigma)
        x = x.clamp(0, 1)
        if torch.rand((), generator=generator) < cfg.jpeg_prob:
            x = jpeg_like(x, uniform(cfg.jpeg_quality)).clamp(0, 1)
        out.append(torch.round(x * 255.0) / 255.0)
    return torch.cat(out)
