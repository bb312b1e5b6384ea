"""Skin-parameter maps: the low-dimensional maps the parameter texture GAN learns, their colour, and
the per-texel fitting that turns any albedo atlas (procedural or a studio import) into them.

A parameter map is (10, h, w) float32, every channel normalized to [-1, 1] (values outside are
clamped when decoded, so no map can leave the ranges below):

=====  ======================  =====================================================================
 ch     name                    meaning (range mapped linearly onto [-1, 1])
=====  ======================  =====================================================================
 0      log_melanin             ln epidermal melanosome fraction, ln 0.002 .. ln 0.8 (skin.py)
 1      log_hemoglobin          ln dermal blood fraction, ln 0.0005 .. ln 0.4
 2      hair                    opacity of hair (scalp hair, brows, stubble, beard shadow), 0 .. 1
 3-5    residual                linear-RGB residual RESIDUAL x v^3 for model value v (what the model misses)
 6      eumelanin_fraction      eumelanin share of the skin's melanin, 0.5 .. 1 (per map)
 7      hair_log_eumelanin      ln hair eumelanin (d'Eon et al. units), ln 0.1 .. ln 16 (per map)
 8      hair_log_pheomelanin    ln hair pheomelanin, ln 0.005 .. ln 4 (per map)
 9      hair_grey               share of grey hair, 0 .. 1 (per map)
=====  ======================  =====================================================================

Channels 6-9 are per map: the decoder averages them over the islands' texels, so a generator
emits them as images like the rest. Colour (:func:`decode`, linear sRGB):

    colour = (1 - hair) * skin(melanin, hemoglobin; eumelanin_fraction) + hair * hair_rgb(...) + residual

with ``skin`` the two-layer spectral model of :mod:`facegen.texture.skin` (oxygenation fixed at
OXYGENATION; a trilinear table over log melanin x log hemoglobin x eumelanin fraction) and
``hair_rgb`` its hair model mixed toward grey. Without the residual every colour is a skin
colour of the model or a blend of one with a hair colour of the model; the residual is bounded
by RESIDUAL (linear) and is what :func:`gamut_report` measures.

Fitting (:func:`fit_params`), per map: the eumelanin fraction that best explains the cheeks and
forehead, the typical melanin there (a prior, so that dark hair is not read as dark skin), the
hair colour that best explains the scalp, then per texel the hair opacity (21 levels), melanin
and hemoglobin minimizing CIELAB error + a melanin prior + a small hair cost; the residual takes
what is left, so ``decode(fit_params(x))`` gives ``x`` back (within the residual's bound).

Range (:func:`fit_param_range`, :func:`bound_params`; a generator's ``GanConfig.param_range``):
the [-1, 1] above is the decoder's nominal range, wider than what the training maps use. An
under-trained generator's far latents left it *jointly* (issue 20's near-white maps: lowest
melanin with almost no haemoglobin and a pheomelanin-rich blend, each alone within range, a
combination no training map has — light skin always shows blood). The range records per
channel the training texels' 0.1 / 99.9 % quantiles and, as piecewise-linear tables, melanin's
range given the pigment blend and haemoglobin's given melanin; the generator's output is kept
to it with a smooth knee (identity inside, at most ``knee`` beyond).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import BadInputError
from .skin import (
    HAIR_EUMELANIN_RGB,
    HAIR_FLOOR,
    HAIR_PHEOMELANIN_RGB,
    HEMOGLOBIN_RANGE,
    MELANIN_RANGE,
    linear_rgb_to_lab,
    skin_rgb,
)

if TYPE_CHECKING:
    from ..template import Template

CHANNELS = ("log_melanin", "log_hemoglobin", "hair", "res_r", "res_g", "res_b", "eumelanin_fraction",
            "hair_log_eumelanin", "hair_log_pheomelanin", "hair_grey")
N_CHANNELS = len(CHANNELS)
PER_MAP = slice(6, 10)
RESIDUAL = 0.1
OXYGENATION = 0.75
RANGES = {
    "log_melanin": tuple(np.log(MELANIN_RANGE)),
    "log_hemoglobin": tuple(np.log(HEMOGLOBIN_RANGE)),
    "hair": (0.0, 1.0),
    "res_r": (-RESIDUAL, RESIDUAL), "res_g": (-RESIDUAL, RESIDUAL), "res_b": (-RESIDUAL, RESIDUAL),
    "eumelanin_fraction": (0.5, 1.0),
    "hair_log_eumelanin": (float(np.log(0.1)), float(np.log(16.0))),
    "hair_log_pheomelanin": (float(np.log(0.005)), float(np.log(4.0))),
    "hair_grey": (0.0, 1.0),
}
# (the residual channels' entries are nominal: they are cubed, not mapped linearly; see decode)
_LO = np.array([RANGES[c][0] for c in CHANNELS], np.float64)
_HI = np.array([RANGES[c][1] for c in CHANNELS], np.float64)
_GREY_HAIR = np.array([0.78, 0.76, 0.72])  # as params._GREY_HAIR
LUT_SIZE = (6, 48, 48)  # eumelanin fraction x log melanin x log hemoglobin
# Gamut: a skin texel whose colour lies farther than this (CIELAB ΔE*ab) from every colour of
# the skin model (any melanin, hemoglobin, pigment blend) is out of gamut.
GAMUT_DELTA_E = 6.0


def normalize(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Physical values (channels along ``axis``) -> [-1, 1] model values."""
    shape = [1] * np.ndim(values)
    shape[axis] = N_CHANNELS
    lo, hi = _LO.reshape(shape), _HI.reshape(shape)
    return (2.0 * (np.asarray(values, np.float64) - lo) / (hi - lo) - 1.0).astype(np.float32)


def denormalize(values, axis: int = 0):
    """[-1, 1] model values -> physical values (numpy or torch, channels along ``axis``)."""
    shape = [1] * values.ndim
    shape[axis] = N_CHANNELS
    if isinstance(values, torch.Tensor):
        lo = torch.tensor(_LO, dtype=values.dtype).reshape(shape)
        hi = torch.tensor(_HI, dtype=values.dtype).reshape(shape)
        return lo + (values.clamp(-1, 1) + 1) * 0.5 * (hi - lo)
    return _LO.reshape(shape) + (np.clip(values, -1, 1) + 1) * 0.5 * (_HI - _LO).reshape(shape)


@functools.lru_cache(maxsize=1)
def skin_table() -> np.ndarray:
    """(E, M, H, 3) float32 linear sRGB of the skin model on the decoder's grid (see LUT_SIZE)."""
    ne, nm, nh = LUT_SIZE
    e = np.linspace(*RANGES["eumelanin_fraction"], ne)
    m = np.exp(np.linspace(*RANGES["log_melanin"], nm))
    h = np.exp(np.linspace(*RANGES["log_hemoglobin"], nh))
    return np.stack([skin_rgb(m[:, None], h[None, :], float(ek), OXYGENATION) for ek in e]).astype(np.float32)


def _hair_rgb_torch(log_eu, log_ph, grey):
    eu = torch.tensor(HAIR_EUMELANIN_RGB, dtype=log_eu.dtype)
    ph = torch.tensor(HAIR_PHEOMELANIN_RGB, dtype=log_eu.dtype)
    rgb = torch.exp(-2.0 * (log_eu.exp()[..., None] * eu + log_ph.exp()[..., None] * ph))
    lum = (rgb * torch.tensor([0.2126, 0.7152, 0.0722], dtype=rgb.dtype)).sum(-1, keepdim=True)
    rgb = HAIR_FLOOR + (1 - HAIR_FLOOR) * (0.7 * rgb + 0.3 * lum)
    g = grey[..., None]
    return (1 - g) * rgb + g * torch.tensor(_GREY_HAIR, dtype=rgb.dtype)


def hair_colour(log_eu, log_ph, grey) -> np.ndarray:
    """(..., 3) linear RGB of hair (numpy in, numpy out), as the decoder computes it."""
    t = _hair_rgb_torch(*(torch.as_tensor(np.asarray(v, np.float64)) for v in (log_eu, log_ph, grey)))
    return t.numpy()


def per_map_values(params: torch.Tensor, inside: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 4) model values of the per-map channels 6-9: their mean over ``inside`` (h, w) texels."""
    x = params[:, PER_MAP]
    if inside is None:
        return x.mean((2, 3))
    m = inside.to(x.dtype)
    return (x * m).sum((2, 3)) / m.sum().clamp(min=1)


def residual_bound(stack: np.ndarray, quantile: float = 0.95) -> np.ndarray:
    """(h, w) float32 per-texel bound of the residual, from fitted maps (N, 10, h, w): the
    ``quantile`` over the maps of the largest channel's |residual|, widened by a 3 x 3 maximum.
    (At the 99th percentile the low-rank generator's out-of-gamut skin texels, 1.5 %, were a few
    maps whose residual ran to the bound where one training map in a hundred needed it; at the
    95th, 0.7 %.)

    Where the skin model explains the training maps (skin: about 0.02 linear) a generator can
    then add no more residual than they needed, so no colour cast; where it does not (the lips'
    own layer, up to RESIDUAL) the residual keeps its reach."""
    from scipy import ndimage

    r = (np.abs(np.asarray(stack[:, 3:6], np.float32)) ** 3 * RESIDUAL).max(1)
    return ndimage.maximum_filter(np.quantile(r, quantile, axis=0), size=3, mode="nearest").astype(np.float32)


def decode(params: torch.Tensor, inside: torch.Tensor | None = None, size: tuple[int, int] | None = None,
           bound: torch.Tensor | None = None) -> torch.Tensor:
    """Parameter maps (N, 10, h, w) in model values -> linear sRGB (N, 3, H, W) in [0, 1].

    ``size`` (H, W): the per-texel channels are upsampled bilinearly to it first (the per-map
    channels are per map anyway). Differentiable; ``inside`` (h, w) bool: the texels the
    per-map channels are averaged over (None: all); ``bound`` (h, w): the residual is clamped
    to it per texel (:func:`residual_bound`; None: RESIDUAL).
    """
    if params.ndim != 4 or params.shape[1] != N_CHANNELS:
        raise BadInputError(f"expected parameter maps (N, {N_CHANNELS}, h, w), got {tuple(params.shape)}", key="params")
    x = params.clamp(-1, 1)
    glob = per_map_values(x, inside)  # (N, 4)
    tex = x[:, :6]
    if bound is not None:  # clamp the residual (linear units) to the per-texel bound, back in model values
        lim = torch.pow((bound.to(x.dtype) / RESIDUAL).clamp(1e-9, 1), 1 / 3)[None, None]
        tex = torch.cat([tex[:, :3], torch.maximum(torch.minimum(tex[:, 3:6], lim), -lim)], 1)
    if size is not None and tuple(size) != tuple(tex.shape[2:]):
        tex = F.interpolate(tex, size=size, mode="bilinear", align_corners=False).clamp(-1, 1)
    n, _, hh, ww = tex.shape
    table = torch.from_numpy(skin_table()).to(x.dtype).permute(3, 0, 1, 2)[None].expand(n, -1, -1, -1, -1)
    # grid_sample on (N, 3, E, M, H): the last grid coordinate indexes E, then M, then H (x, y, z = H, M, E).
    e = glob[:, 0][:, None, None].expand(-1, hh, ww)
    grid = torch.stack([tex[:, 1], tex[:, 0], e], -1)[:, None]  # (N, 1, hh, ww, 3)
    skin = F.grid_sample(table, grid, mode="bilinear", align_corners=True, padding_mode="border")[:, :, 0]
    lo, hi = torch.tensor(_LO[PER_MAP], dtype=x.dtype), torch.tensor(_HI[PER_MAP], dtype=x.dtype)
    g = lo + (glob + 1) * 0.5 * (hi - lo)  # physical per-map values
    hair = _hair_rgb_torch(g[:, 1], g[:, 2], g[:, 3])[:, :, None, None]  # (N, 3, 1, 1)
    a = (tex[:, 2:3] + 1) * 0.5
    # cubed: an under-trained generator's small channel noise (|v| ~ 0.2) changes colour by < 0.001,
    # while a fitted map can still reach +-RESIDUAL where the model misses (the lips' own layer)
    res = tex[:, 3:6].pow(3) * RESIDUAL
    return ((1 - a) * skin + a * hair + res).clamp(0, 1)


def linear_to_srgb_torch(x: torch.Tensor) -> torch.Tensor:
    """sRGB transfer function on a tensor in [0, 1] (differentiable)."""
    x = x.clamp(0, 1)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=0.0031308).pow(1 / 2.4) - 0.055)


def decode_numpy(params: np.ndarray, inside: np.ndarray | None = None, size=None) -> np.ndarray:
    """(10, h, w) model values -> (H, W, 3) float32 linear sRGB (numpy wrapper of :func:`decode`)."""
    with torch.no_grad():
        t = decode(torch.from_numpy(np.ascontiguousarray(params, np.float32))[None],
                   None if inside is None else torch.from_numpy(np.asarray(inside)), size)
    return t[0].permute(1, 2, 0).numpy()


# --------------------------------------------------------------------------------------------
# The range the training maps occupy (a generator's output is bounded to it)


@dataclass(frozen=True)
class RangeCondition:
    """Range of ``channel`` given the value of channel ``given``: [lo, hi] piecewise linear over
    ``knots`` (constant beyond them), in model values. A per-map ``given`` (channels 6-9) is
    taken as its per-map value (the mean over the islands, as the decoder takes it)."""

    channel: str
    given: str
    knots: tuple[float, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def to_json(self) -> dict:
        return {"channel": self.channel, "given": self.given, "knots": [round(float(v), 5) for v in self.knots],
                "lo": [round(float(v), 5) for v in self.lo], "hi": [round(float(v), 5) for v in self.hi]}


@dataclass(frozen=True)
class ParamRange:
    """Where the training maps' fitted parameters lie (:func:`fit_param_range`), model values.

    lo, hi:      per channel (CHANNELS order), the ``quantiles`` of the training texels
    knee:        width (model units) of the smooth saturation outside each bound
                 (:func:`soft_clamp`): identity on [lo, hi], never more than ``knee`` beyond
    conditions:  ranges of one channel given another (:class:`RangeCondition`), applied in order
                 after the per-channel bounds: the training maps' joint range, which the
                 per-channel ranges miss (light skin always has blood in it; see bound_params)
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    knee: float = 0.02
    quantiles: tuple[float, float] = (0.001, 0.999)
    conditions: tuple[RangeCondition, ...] = ()

    def to_json(self) -> dict:
        return {"quantiles": [float(q) for q in self.quantiles], "knee": float(self.knee),
                "lo": [round(float(v), 5) for v in self.lo], "hi": [round(float(v), 5) for v in self.hi],
                "conditions": [c.to_json() for c in self.conditions]}

    @classmethod
    def from_json(cls, d, path=None, key: str = "gan.param_range") -> ParamRange:
        def bad(msg: str, k: str = ""):
            return BadInputError(msg, path=path, key=key + (f".{k}" if k else ""))

        if not isinstance(d, dict):
            raise bad(f"expected an object, got {type(d).__name__}")
        extra = sorted(set(d) - {"quantiles", "knee", "lo", "hi", "conditions"})
        if extra:
            raise bad(f"unknown key in the parameter range: {extra[0]}", extra[0])

        def floats(v, k: str, n: int | None = None) -> tuple[float, ...]:
            if not isinstance(v, (list, tuple)) or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in v):
                raise bad("expected a list of finite numbers", k)
            if n is not None and len(v) != n:
                raise bad(f"expected {n} values, got {len(v)}", k)
            return tuple(float(x) for x in v)

        for k in ("lo", "hi"):
            if k not in d:
                raise bad(f"missing key {k}", k)
        lo, hi = floats(d["lo"], "lo", N_CHANNELS), floats(d["hi"], "hi", N_CHANNELS)
        if any(not -1.0 <= a <= b <= 1.0 for a, b in zip(lo, hi)):
            raise bad("expected -1 <= lo <= hi <= 1 per channel", "lo")
        knee = d.get("knee", 0.02)
        if not isinstance(knee, (int, float)) or not 0.0 <= knee <= 1.0:
            raise bad(f"expected a knee in [0, 1], got {knee!r}", "knee")
        quantiles = floats(d.get("quantiles", (0.001, 0.999)), "quantiles", 2)
        conds = []
        raw = d.get("conditions", [])
        if not isinstance(raw, (list, tuple)):
            raise bad("expected a list", "conditions")
        for j, c in enumerate(raw):
            k = f"conditions[{j}]"
            if not isinstance(c, dict) or sorted(c) != ["channel", "given", "hi", "knots", "lo"]:
                raise bad("expected an object with channel, given, knots, lo, hi", k)
            if c["channel"] not in CHANNELS or c["given"] not in CHANNELS or c["channel"] == c["given"]:
                raise bad(f"expected two different channels of {list(CHANNELS)}", k)
            knots = floats(c["knots"], k + ".knots")
            n = len(knots)
            clo, chi = floats(c["lo"], k + ".lo", n), floats(c["hi"], k + ".hi", n)
            if n < 1 or any(b <= a for a, b in zip(knots[:-1], knots[1:])):
                raise bad("expected at least one knot, increasing", k + ".knots")
            if any(not a <= b for a, b in zip(clo, chi)):
                raise bad("expected lo <= hi at every knot", k + ".lo")
            conds.append(RangeCondition(c["channel"], c["given"], knots, clo, chi))
        return cls(lo, hi, float(knee), (quantiles[0], quantiles[1]), tuple(conds))


DEFAULT_CONDITIONS = (("log_melanin", "eumelanin_fraction"), ("log_hemoglobin", "log_melanin"))


def soft_clamp(x: torch.Tensor, lo, hi, knee: float) -> torch.Tensor:
    """x (tensor) kept to [lo, hi] (tensors broadcasting with x, or floats) with a smooth edge:
    identity on [lo, hi] itself; beyond a bound b a tanh knee b ± k tanh(|x - b| / k), slope 1
    at b, that never passes b ± k, with k = min(knee, distance from b to the model's limit ±1),
    then a hard clamp to [lo - k, hi + k] so that rounding cannot pass it either.

    So values in the range are exactly unchanged (the training maps' own values, which often sit
    exactly at a bound: no hair, no grey, the fit's extreme pigment levels) and no value leaves
    the range by more than ``knee``; a bound at ±1 is a hard clamp, as the decoder's."""
    lo = torch.as_tensor(lo, dtype=x.dtype)
    hi = torch.as_tensor(hi, dtype=x.dtype)
    kn = torch.as_tensor(float(knee), dtype=x.dtype)
    k_top = torch.clamp(torch.minimum(kn, 1.0 - hi), min=0.0)
    k_bottom = torch.clamp(torch.minimum(kn, lo + 1.0), min=0.0)
    y = torch.where(x > hi, hi + k_top * torch.tanh((x - hi) / k_top.clamp(min=1e-12)), x)
    y = torch.where(x < lo, lo - k_bottom * torch.tanh((lo - x) / k_bottom.clamp(min=1e-12)), y)
    return torch.maximum(torch.minimum(y, hi + k_top), lo - k_bottom)


def _interp(x: torch.Tensor, knots, values) -> torch.Tensor:
    """Piecewise linear ``values`` over ``knots`` at x, constant beyond (elementwise, differentiable)."""
    out = torch.full_like(x, float(values[0]))
    for j in range(len(knots) - 1):
        dk = float(knots[j + 1] - knots[j])
        slope = float(values[j + 1] - values[j]) / dk
        if slope:
            out = out + slope * torch.clamp(x - float(knots[j]), 0.0, dk)
    return out


def bound_params(params: torch.Tensor, rng: ParamRange, inside: torch.Tensor | None = None) -> torch.Tensor:
    """Parameter maps (N, 10, h, w), model values -> the same bounded to ``rng``, the training
    maps' range: each channel to [lo, hi], then each condition's channel to its range given its
    ``given`` channel (a per-map one at its per-map value over ``inside``, as the decoder reads it).

    Elementwise per item (per-map values: per item), so an item's bytes do not depend on its
    batch. Values inside the range are unchanged; none leaves it by more than ``knee``
    (:func:`soft_clamp`), nor [-1, 1].
    """
    if params.ndim != 4 or params.shape[1] != N_CHANNELS:
        raise BadInputError(f"expected parameter maps (N, {N_CHANNELS}, h, w), got {tuple(params.shape)}", key="params")
    lo = torch.tensor(rng.lo, dtype=params.dtype)[None, :, None, None]
    hi = torch.tensor(rng.hi, dtype=params.dtype)[None, :, None, None]
    chans = list(soft_clamp(params, lo, hi, rng.knee).unbind(1))
    for c in rng.conditions:
        gi, ci = CHANNELS.index(c.given), CHANNELS.index(c.channel)
        g = chans[gi]
        if PER_MAP.start <= gi < PER_MAP.stop:
            m = torch.ones(g.shape[1:], dtype=g.dtype) if inside is None else inside.to(g.dtype)
            g = ((g * m).sum((1, 2)) / m.sum().clamp(min=1))[:, None, None].expand_as(chans[ci])
        chans[ci] = soft_clamp(chans[ci], _interp(g, c.knots, c.lo), _interp(g, c.knots, c.hi), rng.knee)
    return torch.stack(chans, 1)


def fit_param_range(stack: np.ndarray, inside: np.ndarray | None = None, *, quantiles=(0.001, 0.999),
                    knee: float = 0.02, conditions=DEFAULT_CONDITIONS, knots: int = 21,
                    min_count: int = 200, max_texels: int = 2_000_000) -> ParamRange:
    """The range fitted parameter maps (N, 10, h, w) occupy, over their ``inside`` texels (h, w).

    Per channel the ``quantiles`` over all texels of all maps; per condition (channel, given),
    at ``knots`` evenly over the given channel's range, the quantiles of the channel over the
    texels whose given value is within one knot spacing (knots with under ``min_count`` such
    texels take their neighbours' values, linearly), clipped into the channel's own range.
    Texels are subsampled evenly to at most ``max_texels`` per channel.
    """
    x = np.asarray(stack, np.float32)
    if x.ndim != 4 or x.shape[1] != N_CHANNELS:
        raise BadInputError(f"expected parameter maps (N, {N_CHANNELS}, h, w), got {x.shape}", key="stack")
    sel = np.ones(x.shape[2:], bool) if inside is None else np.asarray(inside, bool)
    flat = x[:, :, sel]  # (N, C, T)
    per_map = flat[:, PER_MAP].mean(2, keepdims=True)
    n, _, t = flat.shape
    pick = np.linspace(0, n * t - 1, min(n * t, max_texels)).astype(np.int64)
    chan = flat.transpose(1, 0, 2).reshape(N_CHANNELS, -1)[:, pick]
    maps = np.repeat(per_map, t, 2).transpose(1, 0, 2).reshape(PER_MAP.stop - PER_MAP.start, -1)[:, pick]
    q0, q1 = float(quantiles[0]), float(quantiles[1])
    lo = np.clip(np.quantile(chan, q0, axis=1), -1, 1)
    hi = np.clip(np.quantile(chan, q1, axis=1), -1, 1)
    conds = []
    for name, given in conditions:
        ci, gi = CHANNELS.index(name), CHANNELS.index(given)
        g = maps[gi - PER_MAP.start] if PER_MAP.start <= gi < PER_MAP.stop else chan[gi]
        ks = np.linspace(lo[gi], hi[gi], knots) if hi[gi] > lo[gi] else np.array([lo[gi]])
        h = (ks[1] - ks[0]) if len(ks) > 1 else 1.0
        qlo, qhi = np.full(len(ks), np.nan), np.full(len(ks), np.nan)
        for j, k in enumerate(ks):
            v = chan[ci][np.abs(g - k) <= h * (1 + 1e-6)]
            if len(v) >= min_count:
                qlo[j], qhi[j] = np.quantile(v, q0), np.quantile(v, q1)
        ok = np.flatnonzero(~np.isnan(qlo))
        if not len(ok):
            continue
        qlo = np.clip(np.interp(ks, ks[ok], qlo[ok]), lo[ci], hi[ci])
        qhi = np.clip(np.interp(ks, ks[ok], qhi[ok]), qlo, hi[ci])
        conds.append(RangeCondition(name, given, _r5(ks), _r5(qlo), _r5(qhi)))
    return ParamRange(_r5(lo), _r5(hi), float(knee), (q0, q1), tuple(conds))


def _r5(v) -> tuple[float, ...]:
    """Rounded as config.json stores them, so a fitted range and its reloaded JSON are equal."""
    return tuple(round(float(x), 5) for x in v)


# --------------------------------------------------------------------------------------------
# Fitting


HAIR_LEVELS = np.linspace(0.0, 0.95, 20)
MELANIN_PRIOR = 4.0  # ΔE per nat of melanin away from the map's typical skin melanin
HAIR_COST = 20.0     # ΔE² for full hair opacity (prefer skin where skin explains the colour)


@functools.lru_cache(maxsize=1)
def _fit_tables():
    """Per eumelanin level: Lab of the table (M*H, 3), ln melanin (M*H,), and the (M, H) indices."""
    table = skin_table().astype(np.float64)
    ne, nm, nh = LUT_SIZE
    lab = linear_rgb_to_lab(table.reshape(ne, nm * nh, 3))
    mm, hh = np.meshgrid(np.arange(nm), np.arange(nh), indexing="ij")
    log_m = np.linspace(*RANGES["log_melanin"], nm)[mm.ravel()]
    log_h = np.linspace(*RANGES["log_hemoglobin"], nh)[hh.ravel()]
    return lab, log_m, log_h


@functools.lru_cache(maxsize=1)
def _hair_candidates() -> np.ndarray:
    """(K, 3) physical (ln eumelanin, ln pheomelanin, grey) of the hair colours the fit tries."""
    eu = np.linspace(*RANGES["hair_log_eumelanin"], 12)
    rows = [(e, e + np.log(r), g) for e in eu for r in (0.08, 0.2) for g in (0.0, 0.5)]
    rows += [(np.log(e), np.log(p), 0.0) for e in (0.15, 0.3, 0.5) for p in (1.5, 2.5, 3.5)]  # red
    out = np.array(rows)
    out[:, 1] = np.clip(out[:, 1], *RANGES["hair_log_pheomelanin"])
    return out


def _nearest_skin(lab_q: np.ndarray, e_level: int, log_m0: float | None):
    """Nearest table colour to each query Lab (Q, 3), with the melanin prior about ``log_m0``
    when given; returns (squared cost, table index), each (Q,)."""
    tree = _tree(e_level, log_m0 is not None)
    q = lab_q
    if log_m0 is not None:  # the tree holds MELANIN_PRIOR * ln m as a 4th coordinate
        q = np.concatenate([lab_q, np.full((len(lab_q), 1), MELANIN_PRIOR * log_m0)], 1)
    d, k = tree.query(q, k=1)
    return d * d, k


@functools.lru_cache(maxsize=16)
def _tree(e_level: int, with_prior: bool):
    from scipy.spatial import cKDTree

    lab, log_m, _ = _fit_tables()
    pts = lab[e_level] if not with_prior else np.concatenate([lab[e_level], MELANIN_PRIOR * log_m[:, None]], 1)
    return cKDTree(pts)


def _unmix(rgb: np.ndarray, hair: np.ndarray, a: float) -> tuple[np.ndarray, np.ndarray]:
    """Skin colour under hair opacity a: (s (Q, 3), valid (Q,))."""
    s = (rgb - a * hair) / (1.0 - a)
    valid = (s >= -0.01).all(1) & (s <= 1.01).all(1)
    return np.clip(s, 1e-5, 1.0), valid


def _best_over_hair(rgb: np.ndarray, hair: np.ndarray, e_level: int, log_m0: float, levels=HAIR_LEVELS):
    """Per texel the hair level, skin table index and cost minimizing the fit objective (only
    the texels whose unmixed skin colour is a colour at all are looked up at each level)."""
    best = np.full(len(rgb), np.inf)
    level = np.zeros(len(rgb), np.int64)
    index = np.zeros(len(rgb), np.int64)
    for j, a in enumerate(levels):
        s, valid = _unmix(rgb, hair, a)
        q = np.arange(len(rgb)) if j == 0 else np.flatnonzero(valid & (best > HAIR_COST * a))
        if not len(q):
            continue
        cost, k = _nearest_skin(linear_rgb_to_lab(s[q]), e_level, log_m0)
        cost = cost + HAIR_COST * a
        take = cost < best[q]
        qt = q[take]
        best[qt], level[qt], index[qt] = cost[take], j, k[take]
    return best, level, index


def _fit_globals(flat: np.ndarray, masks, max_hair_texels: int = 100) -> tuple[int, float, int]:
    """Per map: (eumelanin level, typical skin ln melanin, hair candidate) of texels (H*W, 3)."""
    skin_sel = (masks.masks["forehead"] | masks.masks["cheeks"]).ravel()
    hair_sel = masks.masks["scalp"].ravel()
    skin_px = flat[skin_sel] if skin_sel.any() else flat[masks.inside.ravel()]
    _, log_m_tab, _ = _fit_tables()
    # 1. the pigment blend, and the typical skin melanin (prior).
    costs = [_nearest_skin(linear_rgb_to_lab(skin_px), e, None) for e in range(LUT_SIZE[0])]
    e_level = int(np.argmin([c.sum() for c, _ in costs]))
    log_m0 = float(np.median(log_m_tab[costs[e_level][1]]))
    # 2. the hair colour that best explains the scalp (a subsample of its texels).
    hair_k = 0
    if hair_sel.any():
        px = flat[hair_sel]
        pick = np.linspace(0, len(px) - 1, min(len(px), max_hair_texels)).astype(np.int64)
        totals = [_best_over_hair(px[pick], hc, e_level, log_m0)[0].sum() for hc in _hair_rgbs()]
        hair_k = int(np.argmin(totals))
    return e_level, log_m0, hair_k


@functools.lru_cache(maxsize=1)
def _hair_rgbs() -> np.ndarray:
    c = _hair_candidates()
    return hair_colour(c[:, 0], c[:, 1], c[:, 2])


def fit_params(image: np.ndarray, template: Template, *, max_hair_texels: int = 100, smooth: float = 0.0) -> np.ndarray:
    """Fit an atlas (H, 2H, 3) linear RGB to a parameter map (10, H, 2H) in model values.

    Exact in colour up to the residual's bound: ``decode_numpy(fit_params(x))`` is ``x`` where
    |x - model colour| <= RESIDUAL per channel (clipped beyond). ``smooth`` > 0 (training stacks
    use SMOOTH): a Gaussian of that sigma, in texels of a 64-px tile, on melanin, hemoglobin and
    hair before the residual is taken, then on the residual: smooth maps for a generator to
    learn, exact in colour but for the finest, texel-scale part (which the detail stage draws).
    """
    from .masks import region_masks

    img = np.asarray(image, np.float64)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[1] != 2 * img.shape[0]:
        raise BadInputError(f"expected an atlas (H, 2H, 3), got {img.shape}", key="image")
    h, w, _ = img.shape
    masks = region_masks(template, h)
    flat = img.reshape(-1, 3)
    _, log_m_tab, log_h_tab = _fit_tables()
    e_level, log_m0, hair_k = _fit_globals(flat, masks, max_hair_texels)
    # 3. per texel.
    _, level, index = _best_over_hair(flat, _hair_rgbs()[hair_k], e_level, log_m0)
    phys = np.zeros((N_CHANNELS, h * w))
    phys[0], phys[1] = log_m_tab[index], log_h_tab[index]
    phys[2] = HAIR_LEVELS[level]
    phys[6] = np.linspace(*RANGES["eumelanin_fraction"], LUT_SIZE[0])[e_level]
    phys[7:10] = _hair_candidates()[hair_k][:, None]
    params = normalize(phys.reshape(N_CHANNELS, h, w))
    if smooth > 0:
        # Per texel the fit jumps between neighbouring table entries and hair levels; a generator's
        # discriminator would learn that noise and the generator copy it (speckled hair). Smooth
        # maps are what the GAN should learn; the residual below takes what smoothing removes.
        from scipy import ndimage

        sigma = smooth * h / 64.0
        params[:3] = ndimage.gaussian_filter(params[:3], sigma=(0, sigma, sigma), mode="nearest")
    # 4. the residual, against the decoder's own colour (its interpolation included).
    params[3:6] = 0.0
    model = decode_numpy(params, masks.inside)
    res = np.clip((img - model).transpose(2, 0, 1) / RESIDUAL, -1, 1)
    if smooth > 0:
        # the residual's texel-to-texel noise too, smoothed in colour (linear) units: smoothed in
        # its cube root, as up to fit version 3, peaks lost colour once cubed (the lips 2.5 a* less
        # red when decoded, the colour smoothing keeps a neighbourhood's mean: 1.5 less)
        res = ndimage.gaussian_filter(res, sigma=(0, sigma, sigma), mode="nearest")
    params[3:6] = np.cbrt(res)
    return params


# --------------------------------------------------------------------------------------------
# Gamut


def skin_gamut_distance(rgb: np.ndarray) -> np.ndarray:
    """(Q,) CIELAB ΔE*ab from each linear-RGB colour (Q, 3) to the nearest skin colour of the model
    (any melanin, hemoglobin and pigment blend on the decoder's table)."""
    lab_q = linear_rgb_to_lab(np.clip(np.asarray(rgb, np.float64), 0, 1))
    d2 = np.min([_nearest_skin(lab_q, e, None)[0] for e in range(LUT_SIZE[0])], axis=0)
    return np.sqrt(d2)


def model_gamut_distance(rgb: np.ndarray, e_level: int, hair_rgb: np.ndarray) -> np.ndarray:
    """(Q,) CIELAB ΔE*ab from each colour (Q, 3) to the nearest colour of the skin model with its
    hair layer: skin of any melanin and hemoglobin (pigment blend ``e_level``, or any blend with no
    hair), under hair of colour ``hair_rgb`` at any of the fit's opacities."""
    table = skin_table().reshape(LUT_SIZE[0], -1, 3).astype(np.float64)
    c = np.clip(np.asarray(rgb, np.float64), 0, 1)
    lab_c = linear_rgb_to_lab(c)
    best = skin_gamut_distance(c)
    for a in HAIR_LEVELS[1:]:
        s, valid = _unmix(c, hair_rgb, a)
        q = np.flatnonzero(valid)
        if not len(q):
            continue
        _, k = _nearest_skin(linear_rgb_to_lab(s[q]), e_level, None)
        blend = (1 - a) * table[e_level][k] + a * hair_rgb
        best[q] = np.minimum(best[q], np.linalg.norm(linear_rgb_to_lab(blend) - lab_c[q], axis=1))
    return best


def gamut_report(images: np.ndarray, template: Template, max_texels: int = 4000, max_maps: int = 64) -> dict:
    """Share of skin texels (cheeks and forehead) out of the skin model's gamut, for atlases
    (N, H, 2H, 3) linear RGB (the first ``max_maps``).

    The gamut is the colours of the model a map is made of: skin, or skin under the map's hair
    (its colour fitted per map as :func:`fit_params` does, so a hairline or beard shadow over the
    forehead or cheeks counts as model colour); out of it means farther than GAMUT_DELTA_E.
    """
    from .masks import region_masks

    images = np.asarray(images)[:max_maps]
    masks = region_masks(template, images.shape[1])
    sel = (masks.masks["forehead"] | masks.masks["cheeks"]).ravel()
    idx = np.flatnonzero(sel)
    idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), max_texels)).astype(np.int64)]
    d, d_skin = [], []
    for x in images:
        flat = np.asarray(x, np.float64).reshape(-1, 3)
        e_level, _, hair_k = _fit_globals(flat, masks)
        d.append(model_gamut_distance(flat[idx], e_level, _hair_rgbs()[hair_k]))
        d_skin.append(skin_gamut_distance(flat[idx]))
    d, d_skin = np.concatenate(d), np.concatenate(d_skin)
    return {"out_of_gamut_share": float((d > GAMUT_DELTA_E).mean()), "threshold_delta_e": GAMUT_DELTA_E,
            "median_delta_e": float(np.median(d)), "p95_delta_e": float(np.quantile(d, 0.95)),
            "skin_only_out_of_gamut_share": float((d_skin > GAMUT_DELTA_E).mean()),
            "texels": int(len(d)), "maps": int(len(images))}


# --------------------------------------------------------------------------------------------
# Training stacks of an albedo set

FIT_VERSION = 4  # 2: cubed residual; 3: smoothed (SMOOTH); 4: the residual smoothed in colour units
SMOOTH = 0.8


def stack_file(px: int) -> str:
    return f"skinparams_{int(px)}.npy"


def skin_param_stack(dataset, px: int, template: Template, *, progress: bool = True) -> np.ndarray:
    """(N, 10, px, 2 px) float32 parameter maps of every map of an albedo set, fitted per texel.

    Fitted from the set's 2 px training stack (or its PNGs) shrunk in linear light, and kept
    beside the set as ``skinparams_<px>.npy`` + ``.json`` (fit version, count, template hash);
    a stale or foreign cache is refitted. Plain .npy, read with ``allow_pickle=False``.
    """
    import json

    from tqdm import tqdm

    from .pixels import downsample_atlas, from_srgb8

    folder = dataset.path
    path, meta_path = folder / stack_file(px), folder / (stack_file(px)[:-4] + ".json")
    want = {"format": "facegen-skinparams", "version": FIT_VERSION, "smooth": SMOOTH, "count": len(dataset), "px": int(px),
            "template": template.hash, "channels": list(CHANNELS)}
    if path.exists() and meta_path.exists():
        try:
            if json.loads(meta_path.read_text()) == want:
                out = np.load(path, allow_pickle=False, mmap_mode="r")
                if out.shape == (len(dataset), N_CHANNELS, px, 2 * px):
                    return out
        except (ValueError, OSError):
            pass  # refit below
    src_px = 2 * px if str(2 * px) in dataset.meta.get("stacks", {}) else None
    out = np.empty((len(dataset), N_CHANNELS, px, 2 * px), np.float32)
    stack = dataset.stack(src_px) if src_px else None
    for i in tqdm(range(len(dataset)), desc="fitting skin parameters", unit="map", disable=not progress):
        img = from_srgb8(np.asarray(stack[i])) if stack is not None else dataset.image(i, linear=True)
        out[i] = fit_params(downsample_atlas(img, px), template, smooth=SMOOTH)
    from ..io.atomic import atomic_write_bytes

    tmp = folder / ("." + stack_file(px) + ".tmp.npy")
    np.save(tmp, out, allow_pickle=False)
    tmp.replace(path)
    atomic_write_bytes(meta_path, (json.dumps(want, indent=1) + "\n").encode())
    return out
