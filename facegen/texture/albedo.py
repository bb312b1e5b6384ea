"""Procedural albedo maps in the template's UV atlas, albedo sets on disk, and studio imports.

A map is a function of (template, seed, index, tile_px): :func:`sample_albedo_params` draws
everything about one person from ``numpy.random.default_rng([seed, index])`` and
:func:`render_albedo` turns those parameters into an image. Every spatial field (regional
masks, mottling, freckles, moles, pores, hair) is evaluated at the 3D surface point each texel
shows (:mod:`facegen.texture.atlas`), never in UV space, so colour is continuous across UV
seams wherever the surface is. Colour comes from a chromophore model
(:mod:`facegen.texture.skin`): per texel a melanin and a hemoglobin volume fraction, then hair
layers mixed over the skin in linear RGB.

See docs/textures.md for the layout, the parameter distributions and the set format.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..core.errors import BadInputError, MissingInputError
from ..io.atomic import atomic_dir
from ..io.images import read_image, write_image
from . import atlas as atlas_mod
from .skin import (
    LIP_EPIDERMIS_MM,
    LIP_OXYGENATION,
    SkinLUT,
    hair_rgb,
    linear_rgb_to_lab,
    linear_to_srgb,
    skin_rgb,
    srgb_to_linear,
)

SET_FORMAT = "facegen-albedo"
SET_VERSION = 1
MANIFEST = "albedo.json"
IMPORT_SUFFIXES = (".png", ".exr", ".tif", ".tiff")
LAYOUT = ("two UDIM tiles side by side, 1001 (u in [0, 1]) left and 1002 (u in [1, 2]) right; "
          "height tile_px, width 2 tile_px; row 0 is v = 1 (OBJ UVs start at the bottom left)")

# Melanin (epidermal melanosome volume fraction) at the light and dark ends of the tone scale.
MELANIN_LIGHT = 0.005
MELANIN_DARK = 0.45
_REF_HEMOGLOBIN = 0.03

# Landmarks and parts the regional layers are placed with.
_BROWS = (("brow_right_inner", "brow_right_inner_mid", "brow_right_middle", "brow_right_outer_mid", "brow_right_outer"),
          ("brow_left_inner", "brow_left_inner_mid", "brow_left_middle", "brow_left_outer_mid", "brow_left_outer"))
_EYES = (("eye_right_outer_corner", "eye_right_upper_outer", "eye_right_upper_inner", "eye_right_inner_corner",
          "eye_right_lower_inner", "eye_right_lower_outer"),
         ("eye_left_inner_corner", "eye_left_upper_inner", "eye_left_upper_outer", "eye_left_outer_corner",
          "eye_left_lower_outer", "eye_left_lower_inner"))
_LIPS = ("mouth_corner_right", "lip_upper_right_outer", "lip_upper_right_inner", "lip_upper_middle",
         "lip_upper_left_inner", "lip_upper_left_outer", "mouth_corner_left", "lip_lower_left_outer",
         "lip_lower_left_inner", "lip_lower_middle", "lip_lower_right_inner", "lip_lower_right_outer")
_INNER_LIPS = ("inner_mouth_corner_right", "inner_lip_upper_right", "inner_lip_upper_middle", "inner_lip_upper_left",
               "inner_mouth_corner_left", "inner_lip_lower_left", "inner_lip_lower_middle", "inner_lip_lower_right")
_OTHER_MARKS = ("nose_base", "nostril_right_outer", "nostril_left_outer", "chin", "jaw_right_1", "jaw_left_1",
                "jaw_right_3", "jaw_left_3")
_PARTS = ("nose", "ears", "forehead", "scalp_neck")


# --------------------------------------------------------------------------------------------
# Options and per-item parameters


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


# --------------------------------------------------------------------------------------------
# Per-vertex geometry of the template (cached by hash)


@dataclass(frozen=True, eq=False)
class _Geometry:
    """Per-vertex distances and soft part indicators (V, C) float32, and head constants (mm).

    Channel order: see CHANNELS. Triangles: area (T,) mm², centroid (T, 3), reach (T,) the
    largest centroid-corner distance, and a KD-tree over the centroids (for placing spots).
    """

    CHANNELS = ("brow_dy", "brow_dh", "brow_t", "lip_sd", "lip_inner_d", "eye_d", "eye_dy", "cheek_d",
                "nose", "ears", "face", "forehead")
    vertex: np.ndarray
    tri_area: np.ndarray
    tri_centroid: np.ndarray
    tri_reach: np.ndarray
    tri_tree: object
    head_center_z: float
    ear_top_y: float
    ear_bottom_y: float
    brow_y: float
    nose_base_y: float
    mouth_corner_y: float
    mouth_corner_x: float
    chin_y: float
    sideburn_y: float


def _catmull_rom(points: np.ndarray, closed: bool, per_segment: int = 8) -> np.ndarray:
    """Uniform Catmull-Rom curve through control points (K, D) -> (M, D)."""
    p = np.asarray(points, dtype=np.float64)
    if closed:
        ext = np.concatenate([p[-1:], p, p[:2]])
        n_seg = len(p)
    else:
        ext = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
        n_seg = len(p) - 1
    s = np.linspace(0, 1, per_segment, endpoint=False)[:, None]
    out = []
    for i in range(n_seg):
        p0, p1, p2, p3 = ext[i], ext[i + 1], ext[i + 2], ext[i + 3]
        out.append(0.5 * (2 * p1 + (p2 - p0) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s ** 2
                          + (3 * p1 - p0 - 3 * p2 + p3) * s ** 3))
    if not closed:
        out.append(p[-1:])
    return np.concatenate(out)


def _closest_on_polyline(points: np.ndarray, line: np.ndarray):
    """For points (V, D) and a polyline (K, D): distance (V,), arc parameter in [0, 1] (V,),
    offset point - closest (V, D)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len2 = np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(np.einsum("vsd,sd->vs", points[:, None] - a[None], ab) / seg_len2, 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    d2 = ((points[:, None] - closest) ** 2).sum(-1)
    best = d2.argmin(1)
    rows = np.arange(len(points))
    seg_len = np.sqrt(seg_len2)
    cum = np.concatenate([[0], np.cumsum(seg_len)])
    arc = (cum[best] + t[rows, best] * seg_len[best]) / cum[-1]
    offset = points - closest[rows, best]
    return np.sqrt(d2[rows, best]), arc, offset


def _inside_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd test of 2D points (V, 2) against a closed polygon (K, 2)."""
    x, y = points[:, :1], points[:, 1:]
    xi, yi = poly[None, :, 0], poly[None, :, 1]
    xj, yj = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    crosses = (yi > y) != (yj > y)
    at = (xj - xi) * (y - yi) / np.where(yj != yi, yj - yi, 1e-12) + xi
    return ((crosses & (x < at)).sum(1) % 2) == 1


def _smooth_indicator(mask: np.ndarray, adjacency: sp.csr_matrix, iterations: int) -> np.ndarray:
    """Diffuse a 0/1 vertex indicator over the mesh (half-step uniform Laplacian smoothing)."""
    deg = np.maximum(np.asarray(adjacency.sum(1)).ravel(), 1)
    x = mask.astype(np.float64)
    for _ in range(iterations):
        x = 0.5 * x + 0.5 * (adjacency @ x) / deg
    return x


_GEOMETRY: dict[str, _Geometry] = {}
_FAR = 1e3  # mm: "not near this feature"


def _geometry(template) -> _Geometry:
    found = _GEOMETRY.get(template.hash)
    if found is not None:
        return found
    names = [n for group in (*_BROWS, *_EYES) for n in group] + list(_LIPS) + list(_INNER_LIPS) + list(_OTHER_MARKS)
    missing = [n for n in names if n not in template.landmarks]
    if missing:
        raise BadInputError(
            f"procedural albedo places its regions with the 68 Multi-PIE landmarks; the template lacks "
            f"{', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}")
    missing_parts = [p for p in _PARTS if p not in template.parts.names]
    if missing_parts:
        raise BadInputError(f"procedural albedo needs the parts {', '.join(_PARTS)}; the template lacks "
                            f"{', '.join(missing_parts)}")
    v = np.asarray(template.verts, dtype=np.float64)
    lm = {n: v[template.landmarks[n]] for n in names}
    n_verts = len(v)
    front = v[:, 2]

    # Brows: a smooth curve through the five landmarks of each side, inner to outer.
    brow = np.full((n_verts, 3), [_FAR, _FAR, 0.0])
    best = np.full(n_verts, np.inf)
    for side in _BROWS:
        curve = _catmull_rom(np.array([lm[n] for n in side]), closed=False)
        d, arc, off = _closest_on_polyline(v, curve)
        take = (d < best) & (front > 40.0)
        best = np.where(take, d, best)
        dh = np.sqrt(np.maximum(d * d - off[:, 1] ** 2, 0.0))
        brow[take] = np.stack([off[:, 1], dh, arc], 1)[take]

    # Lips: signed distance to the outer lip contour in the frontal (x, y) projection.
    lips = _catmull_rom(np.array([lm[n] for n in _LIPS])[:, :2], closed=True)
    d, _, _ = _closest_on_polyline(v[:, :2], np.concatenate([lips, lips[:1]]))
    sd = np.where(_inside_polygon(v[:, :2], lips), -d, d)
    lip_front = min(lm[n][2] for n in _LIPS) - 12.0
    lip_sd = np.where(front > lip_front, sd, _FAR)
    inner = _catmull_rom(np.array([lm[n] for n in _INNER_LIPS]), closed=True)
    d, _, _ = _closest_on_polyline(v, np.concatenate([inner, inner[:1]]))
    lip_inner_d = np.where(front > lip_front, d, _FAR)

    # Eyes: distance to the lid contour (the skin's open edge) and height above it.
    eye_d = np.full(n_verts, _FAR)
    eye_dy = np.zeros(n_verts)
    for side in _EYES:
        contour = _catmull_rom(np.array([lm[n] for n in side]), closed=True)
        d, _, off = _closest_on_polyline(v, np.concatenate([contour, contour[:1]]))
        take = (d < eye_d) & (front > 50.0)
        eye_d = np.where(take, d, eye_d)
        eye_dy = np.where(take, off[:, 1], eye_dy)

    # Cheek centres: on the cheekbone below the outer eye, nearest surface vertex.
    cheek_d = np.full(n_verts, _FAR)
    for s in ("right", "left"):
        guess = np.mean([lm[f"eye_{s}_lower_outer"], lm[f"eye_{s}_outer_corner"], lm[f"jaw_{s}_3"],
                         lm[f"nostril_{s}_outer"]], axis=0)
        centre = v[np.argmin(((v - guess) ** 2).sum(1))]
        cheek_d = np.minimum(cheek_d, np.linalg.norm(v - centre, axis=1))

    adj = template.adjacency
    pid = template.part_ids
    part = {n: pid == template.parts.names.index(n) for n in _PARTS}
    nose = _smooth_indicator(part["nose"], adj, 6)
    ears = _smooth_indicator(part["ears"], adj, 2)
    face = _smooth_indicator(~part["scalp_neck"] & ~part["ears"], adj, 8)
    forehead = _smooth_indicator(part["forehead"], adj, 6)
    ear_v = v[part["ears"]]
    corners = v[template.tris]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    centroid = corners.mean(1)
    geometry = _Geometry(
        vertex=np.stack([brow[:, 0], brow[:, 1], brow[:, 2], lip_sd, lip_inner_d, eye_d, eye_dy, cheek_d,
                         nose, ears, face, forehead], 1).astype(np.float32),
        tri_area=area,
        tri_centroid=centroid,
        tri_reach=np.linalg.norm(corners - centroid[:, None], axis=2).max(1),
        tri_tree=cKDTree(centroid),
        head_center_z=float(ear_v[:, 2].mean()),
        ear_top_y=float(ear_v[:, 1].max()),
        ear_bottom_y=float(ear_v[:, 1].min()),
        brow_y=float(np.mean([lm[n][1] for side in _BROWS for n in side])),
        nose_base_y=float(lm["nose_base"][1]),
        mouth_corner_y=float(0.5 * (lm["mouth_corner_right"][1] + lm["mouth_corner_left"][1])),
        mouth_corner_x=float(0.5 * (lm["mouth_corner_left"][0] - lm["mouth_corner_right"][0])),
        chin_y=float(lm["chin"][1]),
        sideburn_y=float(0.5 * (lm["jaw_right_1"][1] + lm["jaw_left_1"][1])),
    )
    _GEOMETRY[template.hash] = geometry
    return geometry


# --------------------------------------------------------------------------------------------
# Per-texel surface data (cached per template hash and atlas size)


@dataclass(frozen=True, eq=False)
class _Surface:
    """A texel map plus what every map at that size reuses.

    points:    (3, N) float32 the texels' surface points, mm, one coordinate per row (for noise)
    channels:  (N, C) float32 the geometry channels interpolated at each texel
    theta:     (N,) float32 azimuth about the head's vertical axis, degrees in [0, 180]
               (0 = straight ahead, 90 = the ears, 180 = the back of the head)
    coarse:    the coarse _Surface low-frequency fields are computed on, or None (use this one)
    link:      (N, 4) int64 coarse flat indices and (N, 4) float32 weights (bilinear), or None
    tri_order, tri_start: texels sorted by triangle and CSR offsets (T + 1,)
    tri_texel_mm: (T,) texel footprint per triangle, mm
    """

    tm: atlas_mod.TexelMap
    points: np.ndarray
    channels: np.ndarray
    theta: np.ndarray
    coarse: _Surface | None
    link: tuple[np.ndarray, np.ndarray] | None
    tri_order: np.ndarray
    tri_start: np.ndarray
    tri_texel_mm: np.ndarray

    def channel(self, name: str) -> np.ndarray:
        return self.channels[:, _Geometry.CHANNELS.index(name)]

    def texels_of(self, triangles: np.ndarray) -> np.ndarray:
        """Indices (into the N mapped texels) of the texels showing any of ``triangles``."""
        if len(triangles) == 0:
            return np.zeros(0, dtype=np.int64)
        starts, stops = self.tri_start[triangles], self.tri_start[triangles + 1]
        return np.concatenate([self.tri_order[a:b] for a, b in zip(starts, stops)])

    def upsample(self, coarse_values: np.ndarray) -> np.ndarray:
        """Coarse per-texel values (Nc, C) -> (N, C) at this surface's texels (bilinear in the atlas)."""
        if self.link is None:
            return coarse_values
        h, w = self.coarse.tm.shape
        img = np.zeros((h * w, coarse_values.shape[1]), dtype=np.float32)
        img[self.coarse.tm.index] = coarse_values
        idx, wts = self.link
        out = np.take(img, idx[:, 0], axis=0)
        out *= wts[:, :1]
        for k in range(1, 4):
            out += np.take(img, idx[:, k], axis=0) * wts[:, k : k + 1]
        return out


_SURFACES: OrderedDict[tuple, _Surface] = OrderedDict()
_SURFACE_CACHE = 3
COARSE_TILE_PX = 256


def _surface(template, tile_px: int, gutter_px: int | None) -> _Surface:
    gutter = atlas_mod.default_gutter(tile_px) if gutter_px is None else int(gutter_px)
    key = (template.hash, int(tile_px), gutter)
    found = _SURFACES.get(key)
    if found is not None:
        _SURFACES.move_to_end(key)
        return found
    geometry = _geometry(template)
    tm = atlas_mod.texel_map(template, tile_px, gutter)
    coarse, link = None, None
    if tile_px > COARSE_TILE_PX:
        factor = tile_px / COARSE_TILE_PX
        coarse = _surface(template, COARSE_TILE_PX, int(np.ceil(gutter / factor)) + 2)
        link = _bilinear_link(tm, COARSE_TILE_PX)
    channels = tm.interpolate(template.tris, geometry.vertex)
    pos = tm.positions
    theta = np.degrees(np.arctan2(np.abs(pos[:, 0]), pos[:, 2] - geometry.head_center_z)).astype(np.float32)
    order = np.argsort(tm.tri, kind="stable")
    start = np.searchsorted(tm.tri[order], np.arange(len(template.tris) + 1))
    built = _Surface(tm=tm, points=np.ascontiguousarray(pos.T), channels=channels.astype(np.float32), theta=theta, coarse=coarse, link=link,
                     tri_order=order, tri_start=start, tri_texel_mm=atlas_mod.triangle_texel_mm(template, tile_px))
    _SURFACES[key] = built
    while len(_SURFACES) > _SURFACE_CACHE:
        _SURFACES.popitem(last=False)
    return built


def _bilinear_link(tm: atlas_mod.TexelMap, coarse_tile: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear weights from a coarse atlas (coarse_tile high) to the texel centres of ``tm``."""
    h, w = tm.shape
    rows, cols = np.divmod(tm.index, w)
    f = coarse_tile / tm.tile_px
    x = (cols + 0.5) * f - 0.5
    y = (rows + 0.5) * f - 0.5
    wc, hc = 2 * coarse_tile, coarse_tile
    x0 = np.clip(np.floor(x).astype(np.int64), 0, wc - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, hc - 2)
    fx = np.clip(x - x0, 0, 1).astype(np.float32)
    fy = np.clip(y - y0, 0, 1).astype(np.float32)
    idx = np.stack([y0 * wc + x0, y0 * wc + x0 + 1, (y0 + 1) * wc + x0, (y0 + 1) * wc + x0 + 1], 1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return idx, wts


# --------------------------------------------------------------------------------------------
# Noise on the surface


_LATTICE = 64  # lattice cells per period along each axis


def _lattice() -> np.ndarray:
    """A fixed periodic 64^3 table of uniform values in [-1, 1], padded to 65^3 so a cell's far
    corners need no wrap-around; flat float32. Items differ by their fields' rotation and offset."""
    global _LATTICE_TABLE
    if _LATTICE_TABLE is None:
        base = np.random.default_rng(0x5EED).uniform(-1, 1, (_LATTICE,) * 3).astype(np.float32)
        _LATTICE_TABLE = np.pad(base, ((0, 1),) * 3, mode="wrap").ravel()
    return _LATTICE_TABLE


_LATTICE_TABLE: np.ndarray | None = None


class SurfaceNoise:
    """Smooth 3D value noise with one random rotation and offset per named field.

    ``noise(name, positions, spacing_mm)`` returns (N,) float32, roughly in [-1, 1] (standard
    deviation about 0.37), with lattice spacing ``spacing_mm``. It is a function of 3D position
    only, hence identical on both sides of a UV seam. Fields are keyed by name so that adding a
    field never changes another.
    """

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def _frame(self, name: str):
        if name not in self._frames:
            key = int.from_bytes(name.encode()[:16].ljust(16, b"\0"), "little")
            rng = np.random.default_rng([self.seed, key])
            q, r = np.linalg.qr(rng.standard_normal((3, 3)))
            q = q * np.sign(np.diag(r))
            self._frames[name] = (q.astype(np.float32), rng.uniform(0, _LATTICE, 3).astype(np.float32))
        return self._frames[name]

    def __call__(self, name: str, points: np.ndarray, spacing_mm: float) -> np.ndarray:
        """Noise at points (3, N) float32 mm (coordinates in rows) -> (N,) float32."""
        rot, offset = self._frame(name)
        p = (rot.T / np.float32(spacing_mm)) @ points
        p += offset[:, None]
        return _value_noise(p, _lattice())

    def stretched(self, name: str, points: np.ndarray, spacing_xyz_mm) -> np.ndarray:
        """Noise with a lattice spacing per template axis (no rotation), points (3, N) -> (N,)."""
        _, offset = self._frame(name)
        p = points / np.asarray(spacing_xyz_mm, dtype=np.float32)[:, None]
        p += offset[:, None]
        return _value_noise(p, _lattice())

    def fbm(self, name: str, points: np.ndarray, spacing_mm: float, octaves: int) -> np.ndarray:
        """Sum of octaves at spacing, spacing / 2, ...; amplitudes halve; points (3, N) -> (N,) float32."""
        total = np.zeros(points.shape[1], dtype=np.float32)
        amp, norm = 1.0, 0.0
        for k in range(octaves):
            total += np.float32(amp) * self(f"{name}{k}", points, spacing_mm / 2 ** k)
            norm += amp * amp
            amp *= 0.5
        return total / np.float32(np.sqrt(norm))


def _value_noise(p: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Trilinear value noise with smoothstep fade on the periodic lattice. p: (3, N) float32 in
    lattice units -> (N,) float32."""
    cell = np.floor(p)
    f = p - cell
    f *= f * (3.0 - 2.0 * f)
    i = cell.astype(np.int32)
    i &= _LATTICE - 1
    sy = _LATTICE + 1
    sx = sy * sy
    a = i[0] * sx
    a += i[1] * sy
    a += i[2]
    fx, fy, fz = f[0], f[1], f[2]
    v00 = table.take(a)
    v00 += (table.take(a + sx) - v00) * fx
    v10 = table.take(a + sy)
    v10 += (table.take(a + (sx + sy)) - v10) * fx
    v01 = table.take(a + 1)
    v01 += (table.take(a + (sx + 1)) - v01) * fx
    v11 = table.take(a + (sy + 1))
    v11 += (table.take(a + (sx + sy + 1)) - v11) * fx
    v00 += (v10 - v00) * fy
    v01 += (v11 - v01) * fy
    v00 += (v01 - v00) * fz
    return v00


def _smoothstep(lo, hi, x):
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _detail_weight(spacing_mm: float, texel_mm: np.ndarray) -> np.ndarray:
    """Anti-aliasing weight of a noise octave: 0 below 1 texel per lattice cell, 1 from 2 up."""
    return np.clip(np.float32(spacing_mm) / texel_mm - 1.0, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# Rendering


def make_albedo(template, seed: int, index: int, tile_px: int = 1024,
                options: AlbedoOptions = AlbedoOptions()) -> np.ndarray:
    """Item ``index`` of albedo set ``seed``: (tile_px, 2 * tile_px, 3) float32 linear RGB in [0, 1].

    Depends only on (template, seed, index, tile_px, options); the parameters themselves do not
    depend on ``tile_px``, so one item at two sizes shows the same person. See
    :func:`to_srgb8` for an 8-bit sRGB image.
    """
    return render_albedo(template, sample_albedo_params(seed, index, options), tile_px, options.gutter_px)


def render_albedo(template, params: AlbedoParams, tile_px: int = 1024, gutter_px: int | None = None) -> np.ndarray:
    """Render sampled ``params`` into a (tile_px, 2 * tile_px, 3) float32 linear-RGB atlas."""
    if int(tile_px) < 16:
        raise BadInputError(f"tile_px must be at least 16, got {tile_px}", key="tile_px")
    surf = _surface(template, int(tile_px), gutter_px)
    geometry = _geometry(template)
    noise = SurfaceNoise(params.noise_seed)
    rgb = _skin_and_hair(surf, geometry, params, noise, template)
    np.clip(rgb, 0.0, 1.0, out=rgb)
    inside = surf.tm.inside
    fill = rgb[inside].mean(0) if inside.any() else np.full(3, 0.5, np.float32)
    return surf.tm.scatter(rgb, fill)


def _coarse_fields(surf: _Surface, noise: SurfaceNoise) -> dict[str, np.ndarray]:
    """Low-frequency fields (wavelengths of 3 mm and up), computed on the coarse atlas."""
    base = surf.coarse if surf.coarse is not None else surf
    pos = base.points
    fields = np.stack([
        noise.fbm("blotch_m", pos, 28.0, 3),
        noise.fbm("blotch_h", pos, 22.0, 3),
        noise.fbm("mottle", pos, 5.0, 2),
        noise.fbm("hairline", pos, 9.0, 2),
        noise.fbm("patches", pos, 7.0, 2),
    ], 1)
    fields = surf.upsample(fields)
    return dict(zip(("blotch_m", "blotch_h", "mottle", "hairline", "patches"), fields.T))


def _hair_line(surf: _Surface, g: _Geometry, p: AlbedoParams) -> np.ndarray:
    """(N,) float32 height of the scalp hairline, mm, at each texel's azimuth.

    Piecewise linear in the azimuth (degrees): the front hairline ``hairline_mm`` above the
    brows (raised by recession), a temple corner at 45°, down to the sideburn in front of the
    ear (66-76°), over the ear (84-102°), behind it, to the nape at 180°.
    """
    front = g.brow_y + p.hairline_mm + 15.0 * p.recession
    temple = g.brow_y + p.hairline_mm - 14.0 + 30.0 * p.recession
    knots = np.array([0, 30, 45, 58, 66, 69, 76, 84, 102, 120, 180], dtype=np.float32)
    heights = np.array([front, front - 3.0, temple, front - 40.0 + 20.0 * p.recession, g.sideburn_y + 10.0,
                        g.sideburn_y - 22.0, g.sideburn_y - 22.0, g.ear_top_y + 6.0, g.ear_top_y + 6.0,
                        g.ear_bottom_y + 4.0, g.ear_bottom_y - 30.0], dtype=np.float32)
    return np.interp(surf.theta, knots, heights).astype(np.float32)


def _beard_mask(surf: _Surface, g: _Geometry, jitter: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Beard-shadow opacity before density at texels ``sel``, (len(sel),) float32 in [0, 1].

    Below a cheek line running from under the nose past the mouth corners up to the sideburns,
    above a line under the jaw, in front of the ears; not on the lips, the nose or the ears.
    """
    pos = surf.points[:, sel]
    y, theta = pos[1], surf.theta[sel]
    ax = np.abs(pos[0])
    mx, my = g.mouth_corner_x, g.mouth_corner_y
    top = np.interp(ax, [0.0, 0.8 * mx, 1.25 * mx, 1.9 * mx, 2.6 * mx, 3.0 * mx],
                    [g.nose_base_y - 4.0, my + 13.0, my + 2.0, my + 16.0, g.sideburn_y - 28.0, g.sideburn_y - 22.0])
    bottom = np.interp(theta, [0.0, 50.0, 78.0], [g.chin_y - 20.0, g.chin_y - 10.0, g.ear_bottom_y - 18.0])
    j = jitter[sel]
    beard = (_smoothstep(-5.0, 5.0, top - y + 3.0 * j) * _smoothstep(-6.0, 6.0, y - bottom + 5.0 * j)
             * (1.0 - _smoothstep(72.0, 80.0, theta)))
    lip = 1.0 - _smoothstep(-1.5, 1.0, surf.channel("lip_sd")[sel])
    beard *= ((1.0 - lip) * (1.0 - _smoothstep(0.2, 0.6, surf.channel("nose")[sel]))
              * (1.0 - _smoothstep(0.1, 0.5, surf.channel("ears")[sel])))
    return beard.astype(np.float32)


def _mix(rgb: np.ndarray, sel: np.ndarray, alpha: np.ndarray, colour) -> None:
    """rgb[sel] <- lerp(rgb[sel], colour, alpha) in place; alpha (len(sel),) is clipped to [0, 1]."""
    if len(sel) == 0:
        return
    a = np.clip(alpha, 0.0, 1.0).astype(np.float32)[:, None]
    rgb[sel] += (np.asarray(colour, dtype=np.float32)[None] - rgb[sel]) * a


def _skin_and_hair(surf: _Surface, g: _Geometry, p: AlbedoParams, noise: SurfaceNoise, template) -> np.ndarray:
    """(N, 3) float32 linear RGB at every mapped texel.

    Regional layers are evaluated only on the texels near their feature (``*_sel`` index
    arrays); the masks are exactly zero outside those cut-offs.
    """
    tm = surf.tm
    n = len(tm.index)
    pos, texel_mm = surf.points, tm.texel_mm
    low = _coarse_fields(surf, noise)
    ch = surf.channel
    f32 = np.float32

    # Chromophores per texel (natural logs of the volume fractions).
    log_m = f32(np.log(p.melanin)) + f32(p.blotch_melanin) * low["blotch_m"]
    log_m += f32(0.05) * low["mottle"]
    log_m += f32(0.08) * ch("face")
    log_h = f32(np.log(p.hemoglobin)) + f32(p.blotch_hemoglobin) * low["blotch_h"]

    eye_sel = np.flatnonzero(ch("eye_d") < 27.0)
    eye_d, eye_dy = ch("eye_d")[eye_sel], ch("eye_dy")[eye_sel]
    log_m[eye_sel] += np.log1p(p.periorbital * np.exp(-((eye_d / 9.0) ** 2)))
    log_h[eye_sel] += np.log1p(0.5 * np.exp(-((eye_d / 5.0) ** 2)) * _smoothstep(-1.0, 1.0, eye_dy))
    cheek_sel = np.flatnonzero(ch("cheek_d") < 75.0)
    cheek_d = ch("cheek_d")[cheek_sel]
    log_h[cheek_sel] += np.log1p(p.flush * np.exp(-0.5 * (cheek_d / 22.0) ** 2))
    nose_sel = np.flatnonzero(ch("nose") > 0.1)
    nose = _smoothstep(0.1, 0.7, ch("nose")[nose_sel])
    log_h[nose_sel] += np.log1p(p.nose_redness * nose)
    ear_sel = np.flatnonzero(ch("ears") > 0.1)
    log_h[ear_sel] += np.log1p(0.6 * _smoothstep(0.1, 0.6, ch("ears")[ear_sel]))
    lip = np.zeros(n, dtype=np.float32)
    lip_sel = np.flatnonzero(ch("lip_sd") < 0.8)
    lip[lip_sel] = 1.0 - _smoothstep(-0.8, 0.8, ch("lip_sd")[lip_sel])

    if p.freckles > 0 or p.moles:
        log_m += _freckles_and_moles(surf, g, template, p)
    rgb = SkinLUT(p.eumelanin_fraction, p.oxygenation).lookup_log(log_m, log_h)
    # Lips: their own layer (thin epidermis, oxygenated blood), blended in by the lip mask.
    if len(lip_sel):
        lips = SkinLUT(p.eumelanin_fraction, LIP_OXYGENATION, LIP_EPIDERMIS_MM).lookup_log(
            log_m[lip_sel] + f32(np.log(p.lip_melanin)), log_h[lip_sel] + f32(np.log1p(p.lip_redness)))
        # Darker and moister toward the mouth opening; fine vertical furrows.
        shade = 0.2 * np.exp(-((ch("lip_inner_d")[lip_sel] / 3.0) ** 2))
        furrow_w = _detail_weight(0.5, texel_mm[lip_sel])
        shade += 0.1 * furrow_w * _smoothstep(0.0, 0.6, noise.stretched("lip_lines", pos[:, lip_sel], (0.5, 5.0, 5.0)))
        lips *= (1.0 - shade)[:, None]
        _mix(rgb, lip_sel, lip[lip_sel], 0.0)
        rgb[lip_sel] += lips * lip[lip_sel, None]

    # Pores: sparse pits, stronger on the nose and cheeks, none on the lips.
    if p.pores > 0:
        weight = _detail_weight(0.55, texel_mm)
        sel = np.flatnonzero(weight > 0)
        if len(sel):
            amount = np.full(n, p.pores, dtype=np.float32)
            amount[nose_sel] *= 1.0 + 0.8 * nose
            amount[cheek_sel] *= 1.0 + 0.5 * np.exp(-0.5 * (cheek_d / 18.0) ** 2)
            amount[lip_sel] *= 1.0 - lip[lip_sel]
            amount *= weight
            pts = pos if len(sel) == n else pos[:, sel]
            pits = _smoothstep(0.15, 0.6, noise("pores", pts, 0.55))
            fine_w = _detail_weight(0.3, texel_mm[sel])
            fine = np.flatnonzero(fine_w > 0.25)  # the finer octave only where it is resolved
            if len(fine):
                pits[fine] += 0.3 * fine_w[fine] * noise("pores_fine", pts[:, fine], 0.3)
            pits *= amount[sel]
            np.subtract(1.0, pits, out=pits)
            rgb[sel] *= pits[:, None]

    # Hair layers over the skin (linear RGB, by opacity), each on the texels it touches.
    strands = np.zeros(n, dtype=np.float32)
    hair_col = p.hair_color().astype(np.float32)
    brow_sel = np.flatnonzero((ch("brow_dh") < 12.0) & (np.abs(ch("brow_dy")) < 15.0))
    brow_w = p.brow_width_mm * (1.0 - 0.55 * np.clip(ch("brow_t")[brow_sel], 0, 1))
    brow_r = np.sqrt((ch("brow_dy")[brow_sel] + p.brow_offset_mm) ** 2 + ch("brow_dh")[brow_sel] ** 2)
    brow_t = ch("brow_t")[brow_sel]
    brow = 1.0 - _smoothstep(brow_w - 1.8, brow_w + 1.2, brow_r + 0.8 * low["patches"][brow_sel])
    brow *= 0.55 + 0.45 * _smoothstep(0.0, 0.2, brow_t)  # sparser at the inner end
    brow_hairs = _detail_weight(0.35, texel_mm[brow_sel]) * noise.stretched("brow_hairs", pos[:, brow_sel],
                                                                              (1.6, 0.35, 0.35))
    hair_sel = np.zeros(0, dtype=np.int64)
    if p.scalp_coverage > 0:
        rise = pos[1] - _hair_line(surf, g, p) + 4.0 * low["hairline"]
        hair_sel = np.flatnonzero((rise > -2.5) & (ch("ears") < 0.5))
        hair = (_smoothstep(-2.5, 2.5, rise[hair_sel]) * (1.0 - _smoothstep(0.1, 0.5, ch("ears")[hair_sel])))
    beard_sel = np.zeros(0, dtype=np.int64)
    if p.beard:
        beard_sel = np.flatnonzero((surf.theta < 80.0) & (pos[1] < g.sideburn_y + 5.0) & (pos[1] > g.chin_y - 40.0))
        beard = _beard_mask(surf, g, low["patches"], beard_sel)
    touched = np.zeros(n, dtype=bool)
    for sel in (brow_sel, hair_sel, beard_sel):
        touched[sel] = True
    hairy = np.flatnonzero(touched)
    if len(hairy):
        strands[hairy] = noise("strands", pos[:, hairy], 0.45) * _detail_weight(0.45, texel_mm[hairy])
    _mix(rgb, brow_sel, p.brow_density * brow * np.clip(0.8 + 0.3 * strands[brow_sel] + 0.5 * brow_hairs, 0, 1),
         p.brow_color())
    lash = eye_sel[eye_dy > 0]
    _mix(rgb, lash, 0.45 * _smoothstep(1.6, 0.4, ch("eye_d")[lash]), p.brow_color())
    if len(hair_sel):
        texture = np.clip(0.85 + 0.5 * strands[hair_sel] + 0.1 * low["patches"][hair_sel], 0, 1)
        _mix(rgb, hair_sel, p.scalp_coverage * hair * texture, hair_col)
    if len(beard_sel):
        shadow = 0.75 * hair_col + 0.25 * np.float32([0.05, 0.06, 0.09])
        texture = np.clip(0.7 + 0.8 * strands[beard_sel] + 0.2 * low["patches"][beard_sel], 0, 1)
        _mix(rgb, beard_sel, p.beard_density * beard * texture, shadow)
    return rgb


def _sample_on_surface(rng: np.random.Generator, template, g: _Geometry, weights: np.ndarray, count: int):
    """``count`` random surface points, density proportional to triangle area x ``weights`` (T,).

    Returns (triangles (count,), points (count, 3) mm)."""
    w = g.tri_area * weights
    if count == 0 or w.sum() <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    tri = rng.choice(len(w), size=count, p=w / w.sum())
    bary = rng.dirichlet([1.0, 1.0, 1.0], size=count)
    corners = np.asarray(template.verts)[template.tris[tri]]
    return tri, np.einsum("nk,nkc->nc", bary, corners)


def _spots(surf: _Surface, g: _Geometry, tri: np.ndarray, centres: np.ndarray, radii: np.ndarray,
           strengths: np.ndarray) -> np.ndarray:
    """Sum over round spots of strength * smoothstep(r, r / 2, distance), per texel (N,) float32.

    A spot smaller than its texels is widened to 0.7 texel with its strength scaled by the area
    ratio, so small spots fade instead of aliasing.
    """
    out = np.zeros(len(surf.tm.index), dtype=np.float32)
    if len(centres) == 0:
        return out
    texel_mm = surf.tri_texel_mm[tri]
    r = np.maximum(radii, 0.7 * texel_mm)
    strengths = strengths * (radii / r) ** 2
    near = g.tri_tree.query_ball_point(centres, r + g.tri_reach.max())
    spot = np.repeat(np.arange(len(centres)), [len(x) for x in near])
    cand = np.fromiter((t for x in near for t in x), dtype=np.int64, count=len(spot))
    ok = np.linalg.norm(g.tri_centroid[cand] - centres[spot], axis=1) < r[spot] + g.tri_reach[cand]
    spot, cand = spot[ok], cand[ok]
    starts, stops = surf.tri_start[cand], surf.tri_start[cand + 1]
    counts = stops - starts
    total = int(counts.sum())
    if total == 0:
        return out
    # Expand each (spot, triangle) pair into the triangle's texels.
    pair = np.repeat(np.arange(len(cand)), counts)
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    texel = surf.tri_order[starts[pair] + within]
    s = spot[pair]
    d = np.linalg.norm(surf.tm.positions[texel] - centres[s].astype(np.float32), axis=1)
    value = strengths[s] * _smoothstep(r[s], 0.5 * r[s], d)
    out += np.bincount(texel, weights=value, minlength=len(out)).astype(np.float32)
    return out


def _freckles_and_moles(surf: _Surface, g: _Geometry, template, p: AlbedoParams) -> np.ndarray:
    """Log-melanin increments (N,) float32 of freckles (sun-exposed face) and moles (face, neck).

    Freckles: Poisson(900 x density) spots of radius 0.3-2 mm (log-normal around 0.6 mm), on
    the nose, cheeks and forehead. Moles: ``p.moles`` spots of radius 0.6-2 mm anywhere but
    the ears and lips, much darker.
    """
    rng = np.random.default_rng([p.noise_seed, 7])
    vch = g.vertex
    idx = {name: k for k, name in enumerate(_Geometry.CHANNELS)}
    tris = template.tris
    out = np.zeros(len(surf.tm.index), dtype=np.float32)
    if p.freckles > 0:
        region_v = np.clip(vch[:, idx["nose"]] + np.exp(-0.5 * (vch[:, idx["cheek_d"]] / 30.0) ** 2)
                           + 0.6 * vch[:, idx["forehead"]], 0, 1) * vch[:, idx["face"]]
        region_v *= vch[:, idx["lip_sd"]] > 1.0
        count = int(rng.poisson(900.0 * p.freckles))
        tri, centres = _sample_on_surface(rng, template, g, region_v[tris].mean(1), count)
        radii = np.clip(rng.lognormal(np.log(0.6), 0.4, len(tri)), 0.3, 2.0)
        strengths = rng.uniform(0.2, 0.8, len(tri)) * region_v[tris[tri]].mean(1)
        out += _spots(surf, g, tri, centres, radii, strengths)
    if p.moles:
        allowed = (vch[:, idx["ears"]] < 0.1) & (vch[:, idx["lip_sd"]] > 2.0)
        tri, centres = _sample_on_surface(rng, template, g, allowed[tris].all(1).astype(np.float64), p.moles)
        out += _spots(surf, g, tri, centres, rng.uniform(0.6, 2.0, len(tri)), rng.uniform(1.2, 2.3, len(tri)))
    return out


# --------------------------------------------------------------------------------------------
# Encoding


def to_srgb8(image: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] (H, W, C) -> sRGB-encoded uint8 (H, W, C)."""
    return np.round(linear_to_srgb(np.asarray(image, dtype=np.float64)) * 255.0).astype(np.uint8)


def from_srgb8(image: np.ndarray) -> np.ndarray:
    """sRGB-encoded uint8 (H, W, C) -> linear RGB float32 in [0, 1]."""
    return srgb_to_linear(np.asarray(image, dtype=np.float64) / 255.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Pictures


def _shrink(image: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter an (H, W, C) linear image by an integer factor."""
    if factor <= 1:
        return image
    h, w, c = image.shape
    return image[: h - h % factor, : w - w % factor].reshape(h // factor, factor, w // factor, factor, c).mean((1, 3))


def albedo_picture(template, seed: int = 0, indices=(0, 1, 2, 3), size: int = 224, tile_px: int | None = None,
                   options: AlbedoOptions = AlbedoOptions()) -> np.ndarray:
    """A sheet of example maps, one row per item: the atlas, then the head front and three-quarter.

    The heads are rendered with vertex colours on a twice-subdivided copy of the template
    (:func:`facegen.texture.atlas.preview_mesh`), the atlas sampled at each corner's UVs.
    ``tile_px`` (default 2 * size) must be a multiple of ``size``; the atlas is box-filtered down.
    Returns (rows * size + gaps, 4 * size + gaps, 3) uint8 sRGB.
    """
    from ..render import Camera, draw_text, grid, render, side_by_side

    tile_px = 2 * size if tile_px is None else int(tile_px)
    if tile_px % size:
        raise BadInputError(f"tile_px {tile_px} is not a multiple of size {size}", key="tile_px")
    verts, tris, corner_uvs = atlas_mod.preview_mesh(template, 2)
    rows = []
    for i in indices:
        p = sample_albedo_params(seed, i, options)
        image = render_albedo(template, p, tile_px, options.gutter_px)
        flat = to_srgb8(_shrink(image, tile_px // size))
        colours = linear_to_srgb(atlas_mod.preview_colors(len(verts), tris, corner_uvs, image))
        heads = [render(verts, tris, colours, Camera(view=v, width=size, height=size)) for v in ("front", "three_quarter")]
        label = f"{seed}/{i}  tone {p.tone:.2f}  {p.hair_style}{'  beard' if p.beard else ''}"
        rows.append(side_by_side([draw_text(np.ascontiguousarray(flat), label, 6, 16, 14, (1, 1, 1))] + heads, gap=4))
    return grid(rows, 1)


# --------------------------------------------------------------------------------------------
# Albedo sets on disk


@dataclass(frozen=True)
class AlbedoSet:
    """A folder of albedo atlases: ``albedo.json`` plus one 8-bit sRGB PNG per item.

    meta:  the manifest (format, version, source, count, tile_px, template, items, ...)
    """

    path: Path
    meta: dict

    def __len__(self) -> int:
        return int(self.meta["count"])

    @property
    def files(self) -> list[Path]:
        return [self.path / item["file"] for item in self.meta["items"]]

    @property
    def tile_px(self) -> int:
        return int(self.meta["tile_px"])

    def image(self, i: int, linear: bool = True) -> np.ndarray:
        """Item ``i``: (H, W, 3) float32 linear RGB, or the stored uint8 sRGB when not ``linear``."""
        path = self.files[i]
        img = read_image(path)
        want = (self.tile_px, 2 * self.tile_px)
        if img.ndim != 3 or img.shape[:2] != want or img.shape[2] < 3 or img.dtype != np.uint8:
            raise BadInputError(f"is {img.shape[1]}x{img.shape[0]} {img.dtype}, the set's {MANIFEST} says "
                                f"{want[1]}x{want[0]} 8-bit RGB", path=path)
        img = img[..., :3]
        return from_srgb8(img) if linear else img

    def stack(self, tile_px: int) -> np.ndarray:
        """All items at ``tile_px`` (training resolution): (N, tile_px, 2 tile_px, 3) uint8 sRGB.

        Read from the set's stored stack ``train_<tile_px>.npy`` when it has one (memory-mapped,
        read-only), otherwise made from the full-size PNGs by :func:`downsample_atlas` (slow for
        big sets: store one with ``--train-size``).
        """
        tile_px = int(tile_px)
        name = self.meta.get("stacks", {}).get(str(tile_px))
        want = (len(self), tile_px, 2 * tile_px, 3)
        if name:
            path = self.path / name
            if not path.exists():
                raise MissingInputError(f"training stack listed in {MANIFEST} is missing", path=path)
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, EOFError) as e:
                raise BadInputError(f"not a readable .npy stack ({e})", path=path) from None
            if arr.shape != want or arr.dtype != np.uint8:
                raise BadInputError(f"holds {arr.dtype} {tuple(arr.shape)}, expected uint8 {want}", path=path)
            return arr
        if tile_px > self.tile_px:
            raise BadInputError(f"the set is {self.tile_px} px per tile; cannot make a {tile_px} px stack",
                                path=self.path, key="tile_px")
        out = np.empty(want, np.uint8)
        for i in range(len(self)):
            out[i] = to_srgb8(downsample_atlas(self.image(i), tile_px))
        return out


def stack_name(tile_px: int) -> str:
    return f"train_{int(tile_px)}.npy"


def downsample_atlas(image: np.ndarray, tile_px: int) -> np.ndarray:
    """Shrink a linear-RGB atlas (H, 2H, C) to (tile_px, 2 tile_px, C) float32, filtering in linear light.

    An integer factor is a box filter (each output texel the mean of its footprint, so gutters
    and islands mix only at their edges); any other factor is antialiased bilinear.
    """
    import torch
    import torch.nn.functional as F

    image = np.asarray(image, dtype=np.float32)
    h = image.shape[0]
    if tile_px == h:
        return image
    if h % tile_px == 0:
        f = h // tile_px
        return image.reshape(tile_px, f, 2 * tile_px, f, -1).mean((1, 3))
    t = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]
    t = F.interpolate(t, size=(tile_px, 2 * tile_px), mode="bilinear", antialias=True, align_corners=False)
    return t[0].numpy().transpose(1, 2, 0).clip(0, 1)


def _check_stack_px(train_px: int | None, tile_px: int | None, key: str = "train_px") -> None:
    if train_px is None:
        return
    if int(train_px) < 4:
        raise BadInputError(f"a training size must be at least 4, got {train_px}", key=key)
    if tile_px is not None and int(train_px) > int(tile_px):
        raise BadInputError(f"training size {train_px} is larger than the maps' {tile_px} px tiles", key=key)


def item_name(seed: int, index: int) -> str:
    return f"albedo_{int(seed)}_{int(index)}.png"


def _manifest(source: str, template, count: int, tile_px: int, items: list[dict], **extra) -> dict:
    return {
        "format": SET_FORMAT,
        "version": SET_VERSION,
        "source": source,
        "count": count,
        "tile_px": tile_px,
        "width": 2 * tile_px,
        "height": tile_px,
        "layout": LAYOUT,
        "encoding": "8-bit sRGB PNG, RGB",
        "template": {"name": template.name, "hash": template.hash},
        **extra,
        "items": items,
    }


def _write_manifest(folder: Path, meta: dict) -> None:
    (folder / MANIFEST).write_text(json.dumps(meta, indent=1) + "\n")


def write_albedo_set(template, count: int, seed: int, out: str | os.PathLike, tile_px: int = 1024, *,
                     options: AlbedoOptions = AlbedoOptions(), overwrite: bool = False,
                     progress: bool = True, train_px: int | None = None) -> AlbedoSet:
    """Write items 0..count-1 of set ``seed`` to ``out``: ``albedo_<seed>_<index>.png`` + ``albedo.json``.

    ``train_px`` (None: none) also stores every item shrunk to that tile size
    (:func:`downsample_atlas`) as one ``train_<train_px>.npy`` stack, (N, train_px, 2 train_px, 3)
    uint8 sRGB, which the GAN trainer reads without decoding the full-size PNGs.
    The folder is staged beside ``out`` and renamed into place when complete (an existing
    folder is refused unless ``overwrite``). The manifest records every item's parameters.
    """
    from tqdm import tqdm

    if count < 1:
        raise BadInputError(f"expected a count of at least 1, got {count}", key="count")
    if int(tile_px) < 16:
        raise BadInputError(f"tile_px must be at least 16, got {tile_px}", key="tile_px")
    _check_stack_px(train_px, tile_px)
    items = []
    stack = None if train_px is None else np.empty((count, int(train_px), 2 * int(train_px), 3), np.uint8)
    with atomic_dir(out, overwrite=overwrite) as stage:
        for i in tqdm(range(count), desc="albedo maps", unit="map", disable=not progress):
            params = sample_albedo_params(seed, i, options)
            image = render_albedo(template, params, tile_px, options.gutter_px)
            name = item_name(seed, i)
            write_image(stage / name, to_srgb8(image))
            if stack is not None:
                stack[i] = to_srgb8(downsample_atlas(image, int(train_px)))
            items.append({"index": i, "file": name, "params": params.to_json()})
        extra = {}
        if stack is not None:
            np.save(stage / stack_name(train_px), stack, allow_pickle=False)
            extra["stacks"] = {str(int(train_px)): stack_name(train_px)}
        _write_manifest(stage, _manifest("procedural", template, count, int(tile_px), items, seed=int(seed),
                                         options=options.to_json(), **extra))
    return load_albedo_set(out)


def load_albedo_set(path: str | os.PathLike) -> AlbedoSet:
    """Open an albedo set written by :func:`write_albedo_set` or :func:`import_albedo`."""
    path = Path(path)
    manifest = path / MANIFEST
    if not manifest.exists():
        raise MissingInputError(f"not an albedo set (no {MANIFEST})", path=path)
    try:
        meta = json.loads(manifest.read_text())
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e})", path=manifest) from None
    if meta.get("format") != SET_FORMAT:
        raise BadInputError(f"expected format '{SET_FORMAT}'", path=manifest, key="format")
    if meta.get("version") != SET_VERSION:
        raise BadInputError(f"unsupported version {meta.get('version')}", path=manifest, key="version")
    return AlbedoSet(path=path, meta=meta)


def _pixel_kind(path: Path) -> str:
    """'float' or 'int': the stored sample type of an image file (header only)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BadInputError(f"not a readable image ({oiio.geterror()})", path=path)
    try:
        base = inp.spec().format.basetype
    finally:
        inp.close()
    return "float" if base in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE) else "int"


def _check_map(path: Path, image: np.ndarray, want: tuple[int, int] | None) -> None:
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        ch = 1 if image.ndim == 2 else image.shape[2]
        raise BadInputError(f"has {ch} channel(s); an albedo map needs RGB or RGBA", path=path)
    h, w = image.shape[:2]
    if w != 2 * h:
        raise BadInputError(f"is {w}x{h}; an albedo atlas is two square tiles side by side (width = 2 x height)",
                            path=path)
    if want is not None and (h, w) != want:
        raise BadInputError(f"is {w}x{h}, expected {want[1]}x{want[0]} like the others", path=path)


def import_albedo(folder: str | os.PathLike, out: str | os.PathLike, template, tile_px: int | None = None, *,
                  overwrite: bool = False, progress: bool = True, train_px: int | None = None) -> AlbedoSet:
    """Import a studio's albedo atlases from ``folder`` into an albedo set at ``out``.

    Every non-hidden file in ``folder`` must be a .png, .exr, .tif or .tiff atlas in this
    module's layout: RGB or RGBA (alpha is dropped), width = 2 x height, all the same size (and
    ``tile_px`` high when given). Integer images are taken as sRGB-encoded and stored as they
    are (16-bit rounded to 8); float images (EXR, float TIFF) are taken as linear and encoded to
    sRGB, values clipped to [0, 1]. Tiles must be at least ``train_px`` high; a
    ``train_<train_px>.npy`` stack is stored as by :func:`write_albedo_set`. The first file
    that breaks a rule is named in a BadInputError, and nothing is written.
    """
    from tqdm import tqdm

    folder = Path(folder)
    if not folder.is_dir():
        raise MissingInputError("albedo folder not found", path=folder)
    files = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    for p in files:
        if not p.is_file() or p.suffix.lower() not in IMPORT_SUFFIXES:
            raise BadInputError(f"not an albedo map (expected {', '.join(IMPORT_SUFFIXES)})", path=p)
    if not files:
        raise BadInputError(f"no albedo maps ({', '.join(IMPORT_SUFFIXES)}) in this folder", path=folder)
    _check_stack_px(train_px, tile_px)
    want = (int(tile_px), 2 * int(tile_px)) if tile_px is not None else None
    items = []
    stack = []
    with atomic_dir(out, overwrite=overwrite) as stage:
        for i, path in enumerate(tqdm(files, desc="importing albedo maps", unit="map", disable=not progress)):
            kind = _pixel_kind(path)
            image = read_image(path)
            _check_map(path, image, want)
            if train_px is not None and image.shape[0] < int(train_px):
                raise BadInputError(f"is {image.shape[1]}x{image.shape[0]}; tiles must be at least {train_px} px "
                                    f"high (the training size)", path=path)
            want = image.shape[:2]
            rgb = image[..., :3]
            clipped = 0.0
            if rgb.dtype == np.uint8:
                encoded = rgb
            else:
                rgb = rgb.astype(np.float32)
                if not np.isfinite(rgb).all():
                    raise BadInputError("has NaN or infinite values", path=path)
                if kind == "float":
                    clipped = float(((rgb < 0) | (rgb > 1)).any(-1).mean())
                    encoded = to_srgb8(np.clip(rgb, 0, 1))
                else:
                    encoded = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
            name = f"albedo_import_{i}.png"
            write_image(stage / name, np.ascontiguousarray(encoded))
            if train_px is not None:
                stack.append(to_srgb8(downsample_atlas(from_srgb8(encoded), int(train_px))))
            items.append({"index": i, "file": name, "source_file": path.name,
                          "source_encoding": "linear (float)" if kind == "float" else "sRGB (integer)",
                          "source_channels": int(image.shape[2]), "clipped_fraction": round(clipped, 6)})
        extra = {}
        if train_px is not None:
            np.save(stage / stack_name(train_px), np.stack(stack), allow_pickle=False)
            extra["stacks"] = {str(int(train_px)): stack_name(train_px)}
        _write_manifest(stage, _manifest("import", template, len(files), int(want[0]), items,
                                         folder=str(folder.resolve()), **extra))
    return load_albedo_set(out)


__all__ = [
    "AlbedoOptions", "AlbedoParams", "AlbedoSet", "SurfaceNoise", "make_albedo", "render_albedo",
    "sample_albedo_params", "melanin_for_tone", "to_srgb8", "from_srgb8", "write_albedo_set",
    "load_albedo_set", "import_albedo", "item_name", "albedo_picture", "downsample_atlas", "stack_name",
]
