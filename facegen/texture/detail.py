"""A learned detail synthesizer for the x8 stage: seeded, region-aware fine detail whose
statistics are fitted to the training maps (issue 20, "detail that is synthesized, not predicted").

The x8 upscaler predicts what can be predicted from a 256 x 128 atlas (edges, the layout's lip,
eyelid and brow lines); the pores, freckles, stubble, brow hairs and lip furrows that a
full-size map holds lie below that resolution and differ from map to map, so no network can
predict them (benchmarks/upscale_bound.py). This stage *draws* them instead:

    out = upscaled + sum_b A_b(texel) * n_b(texel)

* ``n_b``: band ``b`` (difference-of-Gaussian filters at sigma 0 / 1 / 2 / 4 output px) of one
  non-Gaussian noise field ``q(f)``: ``f`` is white noise shaped to the training detail's mean
  spectrum, ``q`` a monotone lookup (65 quantiles) onto the distribution of the training maps'
  normalized detail, so the pits are dark and heavy-tailed as pores are, and the bands are
  coherent (a pit shows in all of them, as in the real maps: independent bands gave 0.6 of the
  real energy). Read from periodic tiles stored in the weights; each item gets its own tile
  and offset, drawn from (seed, index) only;
* ``A_b``: per band, an amplitude at every texel of a 256 x 128 grid, upsampled, times a colour
  (3,) per band: ``sqrt(alpha + beta * hair) * colour_b``, with alpha and beta fitted per texel by
  least squares over the training maps to the channel-mean energy of (real map - base) in that
  band (base: the upscaler, or bicubic + the layout map), ``colour_b`` the band's RMS per channel
  over the channel mean (one colour per band keeps the full-size work to 3 maps), and
  ``hair`` the hair opacity of the map (skin-parameter maps' channel 2; its training mean when
  the map has none). Every texel of the layout thus gets the detail energy its region has in
  the training maps (lips their furrows, brows their hairs, scalp and beard their stubble),
  and more of the hair-like part where a map has hair.

Fitted by :func:`fit_detail` in a few CPU minutes (no gradient descent) and stored with the
upscaler it completes (:func:`attach_detail`: tensors ``detail.*`` in its weights file, the
configuration under ``detail`` in its config.json), so the x8 stage is one model folder.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import BadInputError
from .upscaler import atlas_downscale

BAND_SIGMAS = (0.0, 1.0, 2.0, 4.0)  # band b is G_{s_b} - G_{s_{b+1}} (s = 0: the image itself)
QUANTILES = np.linspace(0.0, 1.0, 65)
_STREAM = 0x5D37A11  # the detail's own random stream of an item (independent of z and the GAN noise)


@dataclass(frozen=True)
class DetailConfig:
    """grid: (h, w) of the amplitude maps; tile: noise tile size; variants: tiles per band;
    scale: output px per grid px (1024-px tiles over a 128-px grid: 8);
    source_scale: how much coarser than the grid the input's own content is (1: an atlas that
    holds what a real map shrunk to the grid holds; 2: one decoded from parameter maps at half
    the grid, as the skin-parameter generator's are, whose finest grid-px content is missing too).
    The bands reach up to ``scale * source_scale`` output px, so the synthesizer draws what the
    input cannot hold at every scale it lacks.
    layout_gain: the layout map is a per-texel linear function of the input's colour (a + B x,
    B 3 x 3) instead of one mean: how sharp a lip outline or a lid line is depends on that map's
    own contrast, which one mean over the training maps gets right only on average (too strong
    on a low-contrast map: a dark ring around pale lips)."""

    grid: tuple[int, int] = (128, 256)
    scale: int = 8
    tile: int = 256
    variants: int = 4
    source_scale: int = 1
    regions: tuple[str, ...] = ()
    layout_gain: bool = False

    def __post_init__(self):
        object.__setattr__(self, "grid", tuple(int(v) for v in self.grid))
        object.__setattr__(self, "regions", tuple(str(r) for r in self.regions))
        if self.scale < 1 or self.tile < 16 or self.variants < 1 or min(self.grid) < 1:
            raise BadInputError("expected scale >= 1, tile >= 16, variants >= 1", key="detail")
        ss = self.source_scale
        if ss < 1 or ss & (ss - 1):
            raise BadInputError(f"source_scale must be a power of 2, got {ss}", key="detail.source_scale")

    @property
    def sigmas(self) -> tuple[float, ...]:
        """Band edges (output px): 0, 1, 2, 4 (source_scale 1), then two octaves per doubling."""
        levels = 3 + 2 * int(math.log2(self.source_scale))
        return (0.0,) + tuple(float(2 ** k) for k in range(levels))

    @property
    def bands(self) -> int:
        return len(self.sigmas) - 1

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["grid"] = list(self.grid)
        if self.source_scale == 1:  # configs written before it existed stay byte-identical
            del d["source_scale"]
        if self.regions:
            d["regions"] = list(self.regions)
        else:
            del d["regions"]
        if not self.layout_gain:  # configs written before it existed stay byte-identical
            del d["layout_gain"]
        return d


def _gauss_ft(n: int, sigma: float) -> np.ndarray:
    f = np.fft.fftfreq(n)
    return np.exp(-2 * (np.pi * sigma * f) ** 2)


def band_tiles(cfg: DetailConfig, band_energy: np.ndarray, tile_q: np.ndarray | None, real_q: np.ndarray | None,
               seed: int = 0, spectrum: np.ndarray | None = None) -> np.ndarray:
    """(bands, variants, tile, tile) float32 periodic noise tiles, each band unit variance.

    White noise shaped by the bands' mean energies ``band_energy`` (B,), mapped through the
    quantile lookup tile_q -> real_q (both (Q,), None: kept Gaussian), then split into bands.
    """
    rng = np.random.default_rng([seed, 7])
    t = cfg.tile
    nb = cfg.bands
    out = np.zeros((nb, cfg.variants, t, t), np.float32)
    g = [_gauss_ft(t, s)[:, None] * _gauss_ft(t, s)[None] for s in cfg.sigmas]
    # spectrum (T, T): the real detail's own mean power spectrum (its roll-off inside each band,
    # its orientation); else one level per band
    shape = np.sqrt(spectrum) if spectrum is not None else sum(np.sqrt(band_energy[b]) * (g[b] - g[b + 1])
                                                               for b in range(nb))
    for v in range(cfg.variants):
        f = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((t, t))) * shape))
        f /= f.std()
        if tile_q is not None:
            f = np.interp(f, tile_q, real_q)
        w = np.fft.fft2(f)
        for b in range(nb):
            x = np.real(np.fft.ifft2(w * (g[b] - g[b + 1])))
            out[b, v] = x / x.std()
    return out


def _band_split(x: np.ndarray, sigmas=BAND_SIGMAS) -> list[np.ndarray]:
    """The DoG bands of an image (H, W, C) (float32), the same filters as the noise tiles."""
    from scipy import ndimage

    levels = [x] + [ndimage.gaussian_filter(x, sigma=(s, s, 0), mode="nearest") for s in sigmas[1:]]
    return [levels[b] - levels[b + 1] for b in range(len(sigmas) - 1)]


def source_input(hr: torch.Tensor, scale: int, source_scale: int = 1) -> torch.Tensor:
    """(1, 3, H / scale, W / scale) sRGB: what the x8 stage's input holds of a full-size map
    (1, 3, H, W): its linear-light shrink to the grid, or (source_scale > 1) to a grid that much
    coarser, brought back to the grid size bilinearly as a decoder of coarser maps does."""
    low = atlas_downscale(hr, scale * source_scale)
    if source_scale > 1:
        low = F.interpolate(low, scale_factor=source_scale, mode="bilinear", align_corners=False)
    return low


class DetailModel:
    """The fitted synthesizer (see the module docstring)."""

    source: Path | None = None
    calibration = 1.0  # the energy gain _calibrate applied (a record: the geometric mean of band_gains)
    band_gains: tuple[float, ...] = ()

    def __init__(self, cfg: DetailConfig, tiles: np.ndarray, alpha: np.ndarray, beta: np.ndarray, colour: np.ndarray,
                 quantiles: np.ndarray, mean_hair: float, layout_index: np.ndarray | None = None,
                 layout_values: np.ndarray | None = None, region_weights: np.ndarray | None = None,
                 layout_gain: np.ndarray | None = None):
        self.cfg = cfg
        self.tiles = np.asarray(tiles, np.float32)            # (B, V, T, T); with regions (R, B, V, T, T)
        self.alpha = np.asarray(alpha, np.float32)            # (B, h, w) channel-mean energy at hair 0
        self.beta = np.asarray(beta, np.float32)              # (B, h, w) energy per unit hair
        self.colour = np.asarray(colour, np.float32)          # (B, 3) per-channel RMS / channel-mean RMS
        self.quantiles = np.asarray(quantiles, np.float32)    # (Q,) the normalized real detail (a record); (R, Q)
        # with regions: (R, h, w) each grid texel's share of each region's tiles (summing to 1)
        self.region_weights = None if region_weights is None else np.asarray(region_weights, np.float32)
        self._texels: dict = {}
        self.mean_hair = float(mean_hair)
        # bicubic base only: the training maps' mean detail at the texels where it is largest
        self.layout_index = None if layout_index is None else np.asarray(layout_index, np.int64)
        self.layout_values = None if layout_values is None else np.asarray(layout_values, np.float32)
        # (K, 3, 3) with cfg.layout_gain: the layout at texel k is layout_values[k] + gain[k] @ input colour
        self.layout_gain = None if layout_gain is None else np.asarray(layout_gain, np.float32)

    def tensors(self) -> dict:
        return {"tiles": torch.from_numpy(self.tiles).half(), "alpha": torch.from_numpy(self.alpha),
                "beta": torch.from_numpy(self.beta), "colour": torch.from_numpy(self.colour), "quantiles": torch.from_numpy(self.quantiles),
                "mean_hair": torch.tensor([self.mean_hair], dtype=torch.float32),
                **({} if self.region_weights is None else {"region_weights": torch.from_numpy(self.region_weights)}),
                **({} if self.layout_index is None else {
                    "layout_index": torch.from_numpy(self.layout_index.astype(np.int32)),
                    "layout_values": torch.from_numpy(self.layout_values).half()}),
                **({} if self.layout_gain is None else {"layout_gain": torch.from_numpy(self.layout_gain).half()})}

    @classmethod
    def from_tensors(cls, cfg: DetailConfig, t: dict, path=None) -> DetailModel:
        nb, r = cfg.bands, len(cfg.regions)
        want = {"tiles": (nb, cfg.variants, cfg.tile, cfg.tile), "alpha": (nb, *cfg.grid),
                "beta": (nb, *cfg.grid), "colour": (nb, 3), "quantiles": (len(QUANTILES),), "mean_hair": (1,)}
        if r:
            want.update(tiles=(r, *want["tiles"]), quantiles=(r, len(QUANTILES)), region_weights=(r, *cfg.grid))
        for k, shape in want.items():
            if k not in t or tuple(t[k].shape) != shape:
                got = tuple(t[k].shape) if k in t else None
                raise BadInputError(f"tensor {k} is {got}, config.json implies {shape}", path=path, key=k)
        layout = (t["layout_index"].numpy(), t["layout_values"].float().numpy()) if "layout_index" in t else (None, None)
        if cfg.layout_gain and ("layout_gain" not in t or layout[0] is None
                                or tuple(t["layout_gain"].shape) != (len(layout[0]), 3, 3)):
            raise BadInputError("config.json has layout_gain but the weights hold no (K, 3, 3) layout_gain",
                                path=path, key="layout_gain")
        return cls(cfg, t["tiles"].float().numpy(), t["alpha"].numpy(), t["beta"].numpy(), t["colour"].numpy(),
                   t["quantiles"].numpy(),
                   float(t["mean_hair"][0]), *layout, region_weights=t["region_weights"].numpy() if r else None,
                   layout_gain=t["layout_gain"].float().numpy() if cfg.layout_gain else None)

    def amplitude(self, hair: np.ndarray | None, size: tuple[int, int]) -> torch.Tensor:
        """(B, H, W) float32 amplitudes at the output size for a hair map (h, w) (or None: the mean)."""
        if hair is None:
            h = torch.tensor(self.mean_hair, dtype=torch.float32)
        else:
            h = torch.from_numpy(np.asarray(hair, np.float32))[None, None]
            if tuple(h.shape[2:]) != self.cfg.grid:
                h = F.interpolate(h, size=self.cfg.grid, mode="bilinear", align_corners=False)
        energy = (torch.from_numpy(self.alpha) + torch.from_numpy(self.beta) * h).clamp(min=0)
        return F.interpolate(energy.sqrt().reshape(1, self.cfg.bands, *self.cfg.grid), size=size, mode="bilinear",
                             align_corners=False)[0]

    def noise(self, seed: int, index: int, size: tuple[int, int]) -> np.ndarray:
        """(B, H, W) float32 detail noise of item ``index`` of ``seed``, from (seed, index) only:
        one tile variant, offset and mirror for all bands (they are bands of one field)."""
        rng = np.random.default_rng([int(seed), int(index), _STREAM])
        t = self.cfg.tile
        v = int(rng.integers(self.cfg.variants))
        dy, dx = (int(o) for o in rng.integers(0, t, 2))
        flip = bool(rng.integers(2))
        rows = (np.arange(size[0]) + dy) % t
        cols = (np.arange(size[1]) + dx) % t
        if flip:
            cols = (t - 1) - cols
        if self.region_weights is None:
            return self.tiles[:, v][:, rows[:, None], cols[None, :]]
        # each region's own tiles where it has a share, weighted by sqrt(share): the regions'
        # fields are independent, so the sum keeps unit variance where regions blend
        out = np.zeros((self.cfg.bands, size[0] * size[1]), np.float32)
        for r, (flat, w) in enumerate(self._region_texels(size)):
            out[:, flat] += w * self.tiles[r, :, v][:, rows[flat // size[1]], cols[flat % size[1]]]
        return out.reshape(self.cfg.bands, *size)

    def _region_texels(self, size: tuple[int, int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per region: the output texels (flat) where it has a share, and sqrt of the share there."""
        if size not in self._texels:
            assert self.region_weights is not None
            up = F.interpolate(torch.from_numpy(self.region_weights)[None], size=size, mode="bilinear",
                               align_corners=False)[0].clamp(min=0).reshape(len(self.region_weights), -1).numpy()
            up /= np.maximum(up.sum(0, keepdims=True), 1e-12)
            self._texels[size] = [(flat, np.sqrt(row[flat])) for row in up for flat in [np.flatnonzero(row > 1e-3)]]
        return self._texels[size]

    def synthesize(self, image_srgb: np.ndarray, seed: int, index: int, hair: np.ndarray | None = None) -> np.ndarray:
        """Add item (seed, index)'s detail to an upscaled sRGB-encoded atlas (H, W, 3) in [0, 1]."""
        size = tuple(image_srgb.shape[:2])
        if size != (self.cfg.grid[0] * self.cfg.scale, self.cfg.grid[1] * self.cfg.scale):
            raise BadInputError(f"the detail model is for {self.cfg.grid[1] * self.cfg.scale}x"
                                f"{self.cfg.grid[0] * self.cfg.scale} atlases, got {size[1]}x{size[0]}", key="size")
        amp = self.amplitude(hair, size)
        n = torch.from_numpy(self.noise(seed, index, size))
        d = (amp * n).reshape(self.cfg.bands, -1)
        detail = (torch.from_numpy(self.colour).t() @ d).reshape(3, *size)  # (3, H, W)
        out = torch.from_numpy(np.ascontiguousarray(image_srgb, np.float32)) + detail.permute(1, 2, 0)
        return out.clamp_(0.0, 1.0).numpy()


def apply_layout(up: np.ndarray, index: np.ndarray, values: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    """(H, W, 3) bicubic upsampled sRGB plus the layout map: ``values`` (K, 3) at the flat texels
    ``index``, plus ``gain`` (K, 3, 3) times the texel's own colour when there is a gain."""
    flat = np.array(up, np.float32).reshape(-1, 3)
    add = values if gain is None else values + np.einsum("kij,kj->ki", gain, np.clip(flat[index], 0, 1))
    flat[index] += add
    return flat.reshape(up.shape)


def fit_detail(dataset, upscaler=None, *, maps: int = 32, hair_maps: np.ndarray | None = None, seed: int = 0,
               scale: int = 8, layout_fraction: float = 0.08, source_scale: int = 1, template=None,
               layout_gain: bool = False, progress: bool = True) -> DetailModel:
    """Fit a :class:`DetailModel` to the first ``maps`` full-size maps of an albedo set.

    ``upscaler`` None: the base is bicubic upsampling plus the layout map (the maps' mean of
    real - bicubic at the ``layout_fraction`` of texels where it is largest, measured in a first
    pass over the same maps), and the synthesized detail models what is left.

    ``hair_maps``: (N, h', w') hair opacities in [0, 1] of those maps (e.g. skin-parameter fits),
    resampled to the grid; None fits alpha alone (beta 0).

    ``source_scale`` (bicubic base only): the input holds only what the map shrunk that much
    further holds (:func:`source_input`; DetailConfig.source_scale).

    ``layout_gain`` (bicubic base only): the layout map is a per-texel linear function of the
    input's colour, fitted by ridge regression over the same maps (DetailConfig.layout_gain);
    the texels kept are those where the mean plus what the colour explains is largest.

    ``template``: region-aware noise. Each of the layout's regions (face, lips, eyes, scalp,
    neck: masks.full_region_masks) gets its own tiles, shaped to the power spectrum of that
    region's real detail (64 px windows: its roll-off and its orientation, the lips' vertical
    furrows) and mapped onto that region's distribution of detail (the skew of pits and furrows);
    texels in no region count as face, and regions blend over a grid texel or two.
    """
    from tqdm import tqdm

    from .threads import single_thread
    from .upscaler import bicubic_up, upscale_tiled

    s = scale if upscaler is None else upscaler.cfg.scale
    if source_scale != 1 and upscaler is not None:
        raise BadInputError("source_scale needs the bicubic base (no upscaler)", key="source_scale")
    n = min(maps, len(dataset))
    if n < 2:
        raise BadInputError("needs at least 2 full-size maps", path=dataset.path)
    full = dataset.tile_px
    regions: tuple[str, ...] = ()
    if template is not None:
        from .masks import FULL_REGIONS, full_region_masks

        regions = FULL_REGIONS
        full_masks = full_region_masks(template, full)
    if layout_gain and upscaler is not None:
        raise BadInputError("layout_gain needs the bicubic base (no upscaler)", key="layout_gain")
    cfg = DetailConfig(grid=(full // s, 2 * full // s), scale=s, source_scale=source_scale, regions=regions,
                       variants=2 if regions else 4, layout_gain=layout_gain)
    region_grid = None
    if regions:
        region_grid = _region_grid(full_masks, regions, cfg.grid, s)
        pixel_region = np.argmax(region_grid.repeat(s, 1).repeat(s, 2), 0).ravel()
        spectra = np.zeros((len(regions), SPECTRUM_PX, SPECTRUM_PX))
        region_samples: list[list] = [[] for _ in regions]
    nb = cfg.bands
    e_sum = np.zeros((nb, *cfg.grid))
    eh_sum, h_sum, hh_sum = np.zeros_like(e_sum), np.zeros(cfg.grid), np.zeros(cfg.grid)
    ch_energy = np.zeros((nb, 3))
    samples = []
    hair_grids: list = []  # each map's hair opacity on the grid, for the energy calibration
    rng = np.random.default_rng([seed, 11])
    layout, layout_index, layout_values, gain = None, None, None, None
    if upscaler is None:
        layout_index, layout_values, gain = _layout_map(dataset, n, s, layout_fraction, progress, source_scale,
                                                        layout_gain)
        layout = (layout_index, layout_values, gain)
    for j in tqdm(range(n), desc="fitting detail", unit="map", disable=not progress):
        hr = dataset.image(j, linear=False).astype(np.float32) / 255.0
        t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1)))[None]
        with torch.no_grad(), single_thread():
            low = source_input(t, s, source_scale)
            base = bicubic_up(low, s) if upscaler is None else upscale_tiled(upscaler, low, tile=256)
            up = base.clamp(0, 1)[0].permute(1, 2, 0).numpy()
        if layout is not None:
            up = apply_layout(up, *layout)
        bands = _band_split(hr - up, cfg.sigmas)
        e3 = np.stack([(b ** 2).reshape(cfg.grid[0], s, cfg.grid[1], s, 3).mean((1, 3)).transpose(2, 0, 1)
                       for b in bands])  # (B, 3, h, w)
        ch_energy += e3.mean((2, 3))
        e = e3.mean(1)  # (B, h, w)
        h = np.zeros(cfg.grid)
        if hair_maps is not None:
            hm = torch.from_numpy(np.asarray(hair_maps[j], np.float32))[None, None]
            h = F.interpolate(hm, size=cfg.grid, mode="bilinear", align_corners=False)[0, 0].numpy().astype(np.float64)
        hair_grids.append(None if hair_maps is None else h)
        e_sum += e
        eh_sum += e * h
        h_sum += h
        hh_sum += h * h
        # the normalized broadband luminance detail at a sample of texels, for the quantile lookup
        pick = rng.integers(0, hr.shape[0] * hr.shape[1], 20000)
        detail_lum = sum(bands).mean(2)
        lum = detail_lum.ravel()[pick]
        amp = np.sqrt(np.maximum(e.sum(0), 1e-12)).repeat(s, 0).repeat(s, 1).ravel()[pick]
        samples.append(lum / amp)
        if regions:
            norm = detail_lum / np.sqrt(np.maximum(e.sum(0), 1e-12)).repeat(s, 0).repeat(s, 1)
            for r in range(len(regions)):
                spectra[r] += _window_spectrum(norm, full_masks[regions[r]], rng)
                own = pick[pixel_region[pick] == r]
                region_samples[r].append(norm.ravel()[own])
    mean_e, mean_h = e_sum / n, h_sum / n
    var_h = hh_sum / n - mean_h ** 2
    cov = eh_sum / n - mean_e * mean_h
    beta = np.where(var_h > 1e-3, cov / np.maximum(var_h, 1e-3), 0.0)
    alpha = mean_e - beta * mean_h
    z = np.concatenate(samples)
    real_q = np.quantile(z / np.sqrt((z ** 2).mean()), QUANTILES)
    gauss_q = np.quantile(np.random.default_rng([seed, 12]).standard_normal(200000), QUANTILES)
    band_energy = mean_e.mean((1, 2))
    colour = np.sqrt(ch_energy / np.maximum(ch_energy.mean(1, keepdims=True), 1e-20))
    if regions:
        qs, tiles_r = [], []
        for r in range(len(regions)):
            zr = np.concatenate(region_samples[r])
            zr = zr if len(zr) >= 100 else z  # a region too small to sample: the broadband lookup
            q = np.quantile(zr / np.sqrt((zr ** 2).mean()), QUANTILES)
            qs.append(q)
            tiles_r.append(band_tiles(cfg, band_energy, gauss_q, q, seed + 1000 * r,
                                      spectrum=_tile_spectrum(spectra[r], cfg.tile)))
        tiles, real_q = np.stack(tiles_r), np.stack(qs)
    else:
        tiles = band_tiles(cfg, band_energy, gauss_q, real_q, seed)
    model = DetailModel(cfg, tiles, alpha, beta, colour, real_q, float(mean_h.mean()), layout_index, layout_values,
                        region_weights=region_grid, layout_gain=gain)
    _calibrate(model, dataset, n, s, upscaler, layout, hair_grids, source_scale)
    return model


SPECTRUM_PX = 64  # windows for the regions' detail spectra (the evaluation's patch size)


def _region_grid(masks: dict, regions: tuple[str, ...], grid: tuple[int, int], s: int) -> np.ndarray:
    """(R, h, w) each grid texel's share of each region: the masks' cover of the texel, blurred
    by one grid texel; what no region covers goes to the first (face); shares sum to 1."""
    from scipy import ndimage

    cover = np.stack([masks[r].reshape(grid[0], s, grid[1], s).mean((1, 3)) for r in regions])
    cover = ndimage.gaussian_filter(cover, sigma=(0, 1.0, 1.0), mode="nearest")
    cover[0] += np.clip(1.0 - cover.sum(0), 0.0, None)
    return (cover / cover.sum(0, keepdims=True)).astype(np.float32)


def _window_spectrum(x: np.ndarray, mask: np.ndarray, rng, windows: int = 24) -> np.ndarray:
    """Mean power spectrum (P, P) of Hann-windowed P x P windows of x (H, W) lying at least
    70 % in ``mask``, at most ``windows`` of them (zeros if there are none)."""
    from .masks import window_cover

    p = SPECTRUM_PX
    r, q, share = window_cover(mask, p)
    ok = np.flatnonzero(share >= 0.7)
    if len(ok) == 0:
        return np.zeros((p, p))
    ok = rng.choice(ok, min(windows, len(ok)), replace=False)
    win = np.hanning(p)[:, None] * np.hanning(p)[None]
    out = np.zeros((p, p))
    for k in ok:
        w = x[r[k]: r[k] + p, q[k]: q[k] + p]
        out += np.abs(np.fft.fft2((w - w.mean()) * win)) ** 2
    return out / len(ok)


def _tile_spectrum(spec: np.ndarray, tile: int) -> np.ndarray:
    """A (P, P) power spectrum resampled onto a tile's (T, T) frequency grid (bilinear in the
    centred spectrum); a flat one where the region had no windows."""
    if not spec.any():
        return np.ones((tile, tile))
    p = spec.shape[0]
    centred = torch.from_numpy(np.fft.fftshift(spec))[None, None].float()
    # frequency k/T of the tile sits at position k * P / T in the window's centred grid
    f = (np.fft.fftshift(np.fft.fftfreq(tile)) * p + p // 2).astype(np.float32)
    gy, gx = np.meshgrid(f, f, indexing="ij")
    grid = torch.from_numpy(np.stack([gx / (p - 1) * 2 - 1, gy / (p - 1) * 2 - 1], -1))[None]
    out = F.grid_sample(centred, grid, mode="bilinear", padding_mode="border", align_corners=True)[0, 0].numpy()
    return np.fft.ifftshift(np.maximum(out, 1e-12)).astype(np.float64)


def _calibrate(model: DetailModel, dataset, n: int, s: int, upscaler, layout, hair_grids: list,
               source_scale: int = 1, maps: int = 8, passes: int = 3) -> None:
    """Scale each band's amplitudes so that, over the first ``maps`` fitted maps, the output's
    energy in that band (the same DoG filters) equals the real maps'.

    The fit sets each noise band to the real residual's energy in its band, but a DoG band of
    the sum is not that: the bands overlap (a DoG's peak gain is well under 1, and a band leaks
    into its neighbours) and are coherent (bands of one field). The output's band energies are
    close to linear in the gains, so a few multiplicative passes settle them."""
    from .upscaler import bicubic_up, upscale_tiled

    sig = model.cfg.sigmas
    m = min(n, maps)
    bases, real = [], []
    for j in range(m):
        hr = dataset.image(j, linear=False).astype(np.float32) / 255.0
        t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1)))[None]
        with torch.no_grad():
            low = source_input(t, s, source_scale)
            base = bicubic_up(low, s) if upscaler is None else upscale_tiled(upscaler, low, tile=256)
            up = base.clamp(0, 1)[0].permute(1, 2, 0).numpy()
        if layout is not None:
            up = np.clip(apply_layout(up, *layout), 0, 1)
        bases.append(up)
        real.append([float(np.square(b).mean()) for b in _band_split(hr, sig)])
    target = np.mean(real, 0)
    total = np.ones(model.cfg.bands)
    for _ in range(passes):
        got = np.mean([[float(np.square(b).mean()) for b in _band_split(
            model.synthesize(up, 0, 10_000 + j, hair_grids[j]), sig)] for j, up in enumerate(bases)], 0)
        gain = np.clip(target / np.maximum(got, 1e-12), 0.1, 10.0)
        model.alpha *= gain[:, None, None].astype(np.float32)
        model.beta *= gain[:, None, None].astype(np.float32)
        total *= gain
    model.calibration = float(np.exp(np.log(total).mean()))
    model.band_gains = tuple(round(float(g), 4) for g in total)


LAYOUT_RIDGE = 1e-3  # (sRGB units)^2 added to each texel's input covariance in the layout_gain fit


def _layout_map(dataset, n: int, s: int, fraction: float, progress: bool, source_scale: int = 1,
                gain: bool = False):
    """(flat index (K,), sRGB values (K, 3), gain (K, 3, 3) or None) of the layout map over n maps:
    the mean of real - bicubic(input), or with ``gain`` its ridge regression on the bicubic
    input's colour (values = mean residual - gain @ mean input), at the ``fraction`` of texels
    where the mean (plus what the colour explains) is largest."""
    from tqdm import tqdm

    from .upscaler import bicubic_up

    sr = su = sru = suu = None
    for j in tqdm(range(n), desc="layout detail", unit="map", disable=not progress):
        hr = dataset.image(j, linear=False).astype(np.float32) / 255.0
        t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1)))[None]
        with torch.no_grad():
            bi = bicubic_up(source_input(t, s, source_scale), s).clamp(0, 1)[0].permute(1, 2, 0).numpy()
        r, u = (hr - bi).reshape(-1, 3).astype(np.float64), bi.reshape(-1, 3).astype(np.float64)
        sr = r if sr is None else sr + r
        if gain:
            su = u if su is None else su + u
            sru = np.einsum("pi,pj->pij", r, u) + (0 if sru is None else sru)
            suu = np.einsum("pi,pj->pij", u, u) + (0 if suu is None else suu)
    mean = sr / n
    score = (mean ** 2).sum(1)
    if gain:
        mu = su / n
        cuu = suu / n - np.einsum("pi,pj->pij", mu, mu)
        b = (sru / n - np.einsum("pi,pj->pij", mean, mu)) @ np.linalg.inv(cuu + LAYOUT_RIDGE * np.eye(3))
        score = score + np.einsum("pij,pjk,pik->p", b, cuu, b)  # + the variance the colour explains
    k = max(1, int(round(fraction * len(mean))))
    index = np.sort(np.argpartition(-score, k - 1)[:k])
    if not gain:
        return index, mean[index].astype(np.float32), None
    b = b[index]
    return index, (mean[index] - np.einsum("kij,kj->ki", b, mu[index])).astype(np.float32), b.astype(np.float32)


class BicubicDetail:
    """The x8 stage with no network: bicubic upsampling, the layout map and synthesized detail
    (a DetailModel fitted with ``upscaler=None``). Stands in for an Upscaler in sampling."""

    source: Path | None = None
    model_config: dict

    def __init__(self, detail: DetailModel):
        if detail.layout_index is None:
            raise BadInputError("this detail model was fitted on an upscaler's output, not on bicubic", key="detail")
        self.detail = detail
        self.cfg = _ScaleOnly(detail.cfg.scale)
        self.size = (detail.cfg.grid[0] * detail.cfg.scale, detail.cfg.grid[1] * detail.cfg.scale)

    def upscale(self, x: torch.Tensor) -> torch.Tensor:
        """(1, 3, h, w) sRGB in [0, 1] -> (1, 3, 8h, 8w): bicubic + the layout map (no detail yet)."""
        from .upscaler import bicubic_up

        y = bicubic_up(x, self.cfg.scale)
        if tuple(y.shape[2:]) != self.size:
            raise BadInputError(f"the layout map is for {self.size[1]}x{self.size[0]} atlases, got "
                                f"{y.shape[3]}x{y.shape[2]}", key="size")
        d = self.detail
        out = apply_layout(y[0].permute(1, 2, 0).numpy(), d.layout_index, d.layout_values, d.layout_gain)
        return torch.from_numpy(out).permute(2, 0, 1)[None]


@dataclass(frozen=True)
class _ScaleOnly:
    scale: int


PREFIX = "detail."


def attach_detail(upscaler_folder: str | os.PathLike, model: DetailModel, out: str | os.PathLike,
                  extra: dict | None = None) -> Path:
    """Write a texture-upscaler model folder ``out``: the upscaler of ``upscaler_folder`` with the
    detail synthesizer stored beside it (tensors ``detail.*`` in the same weights file, its
    config under ``detail``), so the x8 stage is one model: predict, then synthesize."""
    from ..io.checkpoint import save_checkpoint
    from ..io.modelstore import read_model

    folder, config, weights = read_model(upscaler_folder, "texture-upscaler")
    state = {k: v for k, v in weights.items() if not k.startswith(PREFIX)}
    state.update({PREFIX + k: v for k, v in model.tensors().items()})
    config = {k: v for k, v in config.items() if k not in ("detail", "detail_fit")}
    config["detail"] = model.cfg.to_json()
    config["detail_fit"] = {"upscaler": str(folder), **(extra or {})}
    save_checkpoint(out, state, config)
    return Path(out)


def save_bicubic_detail(model: DetailModel, out: str | os.PathLike, extra: dict | None = None) -> Path:
    """Write a texture-upscaler folder whose x8 stage is bicubic + layout map + synthesized detail."""
    from ..io.checkpoint import save_checkpoint

    config = {"kind": "texture-upscaler", "upscaler": {"network": "none", "scale": model.cfg.scale},
              "detail": model.cfg.to_json(), "detail_fit": {"base": "bicubic", **(extra or {})}}
    save_checkpoint(out, {PREFIX + k: v for k, v in model.tensors().items()}, config)
    return Path(out)


def split_detail(config: dict, weights: dict, folder: Path) -> tuple[dict, DetailModel | None]:
    """Upscaler weights without the ``detail.*`` tensors, and the detail model if the folder has one."""
    own = {k: v for k, v in weights.items() if not k.startswith(PREFIX)}
    if "detail" not in config:
        return own, None
    try:
        cfg = DetailConfig(**config["detail"])
    except TypeError as e:
        raise BadInputError(f"bad detail configuration ({e})", path=folder / "config.json", key="detail") from None
    t = {k[len(PREFIX):]: v for k, v in weights.items() if k.startswith(PREFIX)}
    model = DetailModel.from_tensors(cfg, t, folder / "weights.safetensors")
    model.source = folder
    return own, model
