"""The hairstyles: where hair grows on the scalp, how long its cards are, which way they flow.

Every style is a table row (``STYLES``); the draw of a style for item (seed, i) follows
``FREQUENCIES`` (docs/assets-format.md, Hair). Millimetres and template axes: +y up, +z forward,
+x toward the subject's left. Heights are the ICT template's (the hair region is decided on the
template, so every head of a style shares its card topology).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.errors import BadInputError


@dataclass(frozen=True)
class Style:
    """One hairstyle.

    name:       the recipe's name
    cards:      hair cards at density 1
    length_mm:  card length (root to tip) and ``segments`` quads along it
    width_mm:   card width at the root (the tip is half as wide)
    lift_mm:    how far the card's root row sits off the scalp; later rows rise by ``layer_mm``
    gravity:    weight of "down" against the flow away from the crown (0: lies along the flow)
    hairline:   hairline height y (mm) at azimuth 0 (front), 40, 80, 100 and 180 degrees
                (azimuth about the head's vertical axis, 0 = the face's direction)
    tie:        for tied styles, the point (mm) the cards flow to, and ``tail`` cards hanging from it
    origin:     the cards flow away from this point (mm): the crown for hair that falls from the
                whorl, a point above the face for hair combed back
    """

    name: str
    cards: int
    length_mm: float
    segments: int
    width_mm: float
    lift_mm: float
    layer_mm: float
    gravity: float
    hairline: tuple[float, float, float, float, float]
    tie: tuple[float, float, float] | None = None
    tail: int = 0
    tail_length_mm: float = 0.0
    origin: tuple[float, float, float] = (0.0, 150.0, -45.0)  # the crown


HAIRLINE = (112.0, 96.0, 48.0, 22.0, -42.0)  # a full hairline: forehead, temples, above and behind the ears, nape
RECEDED = (134.0, 128.0, 52.0, 22.0, -42.0)  # the front and temples receded by ~20-30 mm

STYLES: dict[str, Style] = {s.name: s for s in (
    Style("buzz_cut", 2400, 10.0, 2, 10.0, 0.6, 0.25, 0.0, HAIRLINE),
    Style("short", 1100, 40.0, 4, 10.0, 0.9, 0.8, 0.3, HAIRLINE),
    Style("medium", 1000, 105.0, 7, 12.0, 1.0, 1.0, 1.0, HAIRLINE, origin=(0.0, 170.0, 170.0)),
    Style("long_tied", 1000, 95.0, 6, 12.0, 0.9, 0.6, 0.0, HAIRLINE, tie=(0.0, 62.0, -100.0), tail=70,
          tail_length_mm=170.0),
    Style("receding", 800, 35.0, 4, 10.0, 0.9, 0.8, 0.3, RECEDED),
)}
NONE = "none"
STYLE_NAMES = (*STYLES, NONE)
# How often a head drawn from (seed, i) gets each style (they sum to 1).
FREQUENCIES: dict[str, float] = {"buzz_cut": 0.15, "short": 0.30, "medium": 0.15, "long_tied": 0.10,
                                 "receding": 0.15, NONE: 0.15}
HAIR_STREAM = 0x4841  # the item's hair draw: rng([seed, stream index, HAIR_STREAM])
MIN_DENSITY, MAX_DENSITY = 0.25, 2.0
RANDOM = "random"


@dataclass(frozen=True)
class HairSetting:
    """A recipe's hair: ``style`` a name of STYLE_NAMES or 'random' (drawn per item by
    FREQUENCIES), ``density`` the card count's factor, ``grey`` None (the albedo parameters'
    greying) or a share in [0, 1]."""

    style: str = RANDOM
    density: float = 1.0
    grey: float | None = None

    def style_for(self, seed: int, stream: int) -> str:
        return draw_style(seed, stream) if self.style == RANDOM else self.style


def style(name: str) -> Style:
    if name not in STYLES:
        raise BadInputError(f"unknown hairstyle '{name}', expected one of {list(STYLE_NAMES)}", key="hair.style")
    return STYLES[name]


def draw_style(seed: int, stream: int) -> str:
    """The style of the item whose draws come from (seed, stream), by FREQUENCIES."""
    u = np.random.default_rng([int(seed), int(stream), HAIR_STREAM]).random()
    edges = np.cumsum(list(FREQUENCIES.values()))
    k = int(np.searchsorted(edges, u, side="right"))
    return list(FREQUENCIES)[min(k, len(edges) - 1)]


def hairline_height(style: Style, azimuth_deg: np.ndarray) -> np.ndarray:
    """The style's hairline y (mm) at each |azimuth| (degrees, 0 = front, 180 = back)."""
    return np.interp(np.abs(azimuth_deg), [0.0, 40.0, 80.0, 100.0, 180.0], style.hairline)
