"""What one procedural albedo map is made of: the sampling options and the per-item parameters.

:func:`sample_albedo_params` draws everything about one person from
``numpy.random.default_rng([seed, index])``; :func:`facegen.texture.procedural.render_albedo`
turns those parameters into an image. The distributions are documented in docs/textures.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core.errors import BadInputError
from .skin import hair_rgb, linear_rgb_to_lab, skin_rgb

# Melanin (epidermal melanosome volume fraction) at the light and dark ends of the tone scale.
MELANIN_LIGHT = 0.005
MELANIN_DARK = 0.45
_REF_HEMOGLOBIN = 0.03


@dataclass(frozen=True)
class AlbedoOptions:
    """How maps are sampled (the distributions are documented in docs/textures.md).

    tone_range:            sub-range of the tone scale [0 = lightest, 1 = darkest] to sample from
    beard_probability:     chance that an item has a beard shadow
    bald_probability:      chance of a bald scalp; the rest is split stubble : cropped = 1 : 2
    grey_probability:      chance of greying hair
    red_hair_probability:  chance of red hair for tones below 0.35
    freckle_probability:   chance of freckles at tone 0, falling as (1 - tone)^2
    mole_rate:             mean number of moles (Poisson), at most ``max_moles``
    detail:                False leaves out pores, freckles and moles (smooth maps)
    gutter_px:             texels of colour past island edges (None: tile_px / 128, at least 2)
    """

    tone_range: tuple[float, float] = (0.0, 1.0)
    beard_probability: float = 0.35
    bald_probability: float = 0.12
    grey_probability: float = 0.12
    red_hair_probability: float = 0.08
    freckle_probability: float = 0.6
    mole_rate: float = 2.5
    max_moles: int = 8
    detail: bool = True
    gutter_px: int | None = None

    def __post_init__(self):
        lo, hi = self.tone_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise BadInputError(f"expected 0 <= low <= high <= 1, got {self.tone_range}", key="tone_range")
        for name in ("beard_probability", "bald_probability", "grey_probability", "red_hair_probability",
                     "freckle_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise BadInputError(f"expected a probability in [0, 1], got {getattr(self, name)}", key=name)
        if self.mole_rate < 0 or self.max_moles < 0:
            raise BadInputError("expected a non-negative rate and count", key="mole_rate")
        if self.gutter_px is not None and self.gutter_px < 0:
            raise BadInputError(f"expected a non-negative gutter, got {self.gutter_px}", key="gutter_px")

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class AlbedoParams:
    """Everything sampled for one map. Volume fractions in [0, 1], lengths in mm.

    tone:               position on the tone scale, 0 lightest, 1 darkest
    melanin:            epidermal melanosome volume fraction (base value before regional factors)
    eumelanin_fraction: eumelanin share of the melanin (the rest pheomelanin)
    hemoglobin:         dermal blood volume fraction; oxygenation its oxygen saturation
    blotch_melanin, blotch_hemoglobin: log-amplitude of low-frequency mottling
    flush:              extra hemoglobin at the cheek centres (relative)
    nose_redness:       extra hemoglobin on the nose (relative)
    lip_redness:        extra hemoglobin in the lips (relative); lip_melanin the lips' melanin factor
    periorbital:        extra melanin around the eyes (relative)
    hair_eumelanin, hair_pheomelanin: hair pigment (d'Eon et al. units); hair_grey in [0, 1]
    hair_style:         'bald', 'stubble' or 'cropped'; scalp_coverage the hair's opacity on the scalp
    hairline_mm:        forehead height from the brow line to the front hairline
    recession:          temple recession in [0, 1]
    brow_density, brow_width_mm (half width), brow_offset_mm (centre below the brow landmarks)
    beard:              whether there is a beard shadow; beard_density its opacity
    freckles:           freckle density in [0, 1] (0: none); moles their count
    pores:              pore contrast (relative darkening)
    noise_seed:         seed of the spatial noise (rotations, offsets, mole positions)
    """

    seed: int
    index: int
    tone: float
    melanin: float
    eumelanin_fraction: float
    hemoglobin: float
    oxygenation: float
    blotch_melanin: float
    blotch_hemoglobin: float
    flush: float
    nose_redness: float
    lip_redness: float
    lip_melanin: float
    periorbital: float
    hair_eumelanin: float
    hair_pheomelanin: float
    hair_grey: float
    hair_style: str
    scalp_coverage: float
    hairline_mm: float
    recession: float
    brow_density: float
    brow_width_mm: float
    brow_offset_mm: float
    beard: bool
    beard_density: float
    freckles: float
    moles: int
    pores: float
    noise_seed: int

    def hair_color(self) -> np.ndarray:
        """(3,) linear RGB of the scalp hair (grey mixed in)."""
        return _grey_mix(hair_rgb(self.hair_eumelanin, self.hair_pheomelanin), self.hair_grey)

    def brow_color(self) -> np.ndarray:
        """(3,) linear RGB of the brows: a little darker and less grey than the hair."""
        return _grey_mix(hair_rgb(1.4 * self.hair_eumelanin + 0.2, self.hair_pheomelanin), 0.5 * self.hair_grey)

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, float):
                out[k] = round(v, 6)
        out["noise_seed"] = str(self.noise_seed)  # 64-bit: keep exact in every JSON reader
        out["hair_rgb"] = [round(float(c), 4) for c in self.hair_color()]
        out["skin_rgb"] = [round(float(c), 4) for c in skin_rgb(self.melanin, self.hemoglobin,
                                                                 self.eumelanin_fraction, self.oxygenation)]
        return out


_GREY_HAIR = np.array([0.78, 0.76, 0.72])


def _grey_mix(rgb: np.ndarray, grey: float) -> np.ndarray:
    return (1 - grey) * rgb + grey * _GREY_HAIR


def melanin_for_tone(tone) -> np.ndarray:
    """Melanin fraction whose reference skin colour sits at ``tone`` on a uniform L* scale.

    tone 0 gives MELANIN_LIGHT (L* about 79), tone 1 MELANIN_DARK (L* about 27), with
    hemoglobin 0.03 and the default pigment blend; in between L* falls linearly with tone.
    """
    grid = np.exp(np.linspace(np.log(MELANIN_LIGHT), np.log(MELANIN_DARK), 256))
    lstar = linear_rgb_to_lab(skin_rgb(grid, _REF_HEMOGLOBIN))[:, 0]  # decreasing
    target = lstar[0] + np.asarray(tone, dtype=np.float64) * (lstar[-1] - lstar[0])
    return np.interp(-target, -lstar, grid)


def sample_albedo_params(seed: int, index: int, options: AlbedoOptions = AlbedoOptions()) -> AlbedoParams:
    """The parameters of item ``index`` of set ``seed``: a function of (seed, index, options) only.

    Every value is drawn, in a fixed order, whether or not it is used, so that changing one
    probability does not shift the others.
    """
    rng = np.random.default_rng([int(seed), int(index)])
    o = options
    u = rng.random(12)  # discrete choices
    tone = float(o.tone_range[0] + rng.random() * (o.tone_range[1] - o.tone_range[0]))
    melanin = float(melanin_for_tone(tone))
    eumelanin_fraction = float(rng.uniform(0.55, 0.95))
    hemoglobin = float(np.exp(rng.uniform(np.log(0.025), np.log(0.08))))
    oxygenation = float(rng.uniform(0.6, 0.85))
    blotch_melanin = float(rng.uniform(0.04, 0.12))
    blotch_hemoglobin = float(rng.uniform(0.1, 0.25))
    flush = float(rng.uniform(0.2, 0.9))
    nose_redness = float(rng.uniform(0.15, 0.6))
    lip_redness = float(rng.uniform(2.5, 6.0))
    lip_melanin = float(rng.uniform(1.2, 2.4))
    periorbital = float(rng.uniform(0.0, 0.35))
    # Hair: darker skin tones mostly have dark hair; lighter tones span blond to black.
    lowest = np.exp(np.interp(tone, [0.0, 0.5, 1.0], np.log([0.4, 1.5, 5.0])))
    hair_eu = float(np.exp(rng.uniform(np.log(lowest), np.log(12.0))))
    hair_ph = float(hair_eu * rng.uniform(0.05, 0.3))
    red_eu, red_ph = float(rng.uniform(0.1, 0.5)), float(rng.uniform(1.5, 3.5))
    if tone < 0.35 and u[0] < o.red_hair_probability:
        hair_eu, hair_ph = red_eu, red_ph
    grey_amount = float(rng.uniform(0.3, 1.0))
    grey = grey_amount if u[1] < o.grey_probability else 0.0
    stubble, cropped = float(rng.uniform(0.25, 0.55)), float(rng.uniform(0.7, 0.95))
    if u[2] < o.bald_probability:
        style, coverage = "bald", 0.0
    elif u[2] < o.bald_probability + (1 - o.bald_probability) / 3:
        style, coverage = "stubble", stubble
    else:
        style, coverage = "cropped", cropped
    hairline = float(rng.uniform(38.0, 52.0))
    recession = float(rng.random() ** 3)
    brow_density = float(rng.uniform(0.55, 0.95))
    brow_width = float(rng.uniform(3.5, 5.5))
    brow_offset = float(rng.uniform(0.0, 4.0))
    beard = bool(u[3] < o.beard_probability)
    beard_density = float(rng.uniform(0.2, 0.65))
    freckle_amount = float(rng.uniform(0.2, 1.0))
    freckles = freckle_amount if (o.detail and u[4] < o.freckle_probability * (1 - tone) ** 2) else 0.0
    mole_count = int(min(rng.poisson(o.mole_rate), o.max_moles))
    moles = mole_count if o.detail else 0
    pore_contrast = float(rng.uniform(0.05, 0.15))
    pores = pore_contrast if o.detail else 0.0
    noise_seed = int(rng.integers(0, 2**63 - 1))
    return AlbedoParams(
        seed=int(seed), index=int(index), tone=tone, melanin=melanin, eumelanin_fraction=eumelanin_fraction,
        hemoglobin=hemoglobin, oxygenation=oxygenation, blotch_melanin=blotch_melanin,
        blotch_hemoglobin=blotch_hemoglobin, flush=flush, nose_redness=nose_redness, lip_redness=lip_redness,
        lip_melanin=lip_melanin, periorbital=periorbital, hair_eumelanin=hair_eu, hair_pheomelanin=hair_ph,
        hair_grey=grey, hair_style=style, scalp_coverage=coverage, hairline_mm=hairline, recession=recession,
        brow_density=brow_density, brow_width_mm=brow_width, brow_offset_mm=brow_offset, beard=beard,
        beard_density=beard_density, freckles=freckles, moles=moles, pores=pores, noise_seed=noise_seed,
    )
