"""Procedural albedo maps in the template's UV atlas: the painters of skin, lips, pores and hair.

A map is a function of (template, seed, index, tile_px): :func:`make_albedo` samples the
parameters (:mod:`facegen.texture.params`) and :func:`render_albedo` paints them. Every
spatial field (regional masks, mottling, freckles, moles, pores, hair) is evaluated at the 3D
surface point each texel shows (:mod:`facegen.texture.surface`), never in UV space, so colour
is continuous across UV seams wherever the surface is. Colour comes from a chromophore model
(:mod:`facegen.texture.skin`): per texel a melanin and a hemoglobin volume fraction, then hair
layers mixed over the skin in linear RGB.

What depends on the template and the atlas size only (which texels each regional layer
touches, its template-only factors, the texels' points for the detail noise) is made once per
(template, tile_px, gutter_px) by :func:`_painter_plan` and kept by ``functools.lru_cache``; an
item computes only what its parameters change, colour in one float32 plane per channel. Every
value is computed with the same float operations, in the same order, as the straightforward
per-layer evaluation, so the maps are the bytes the albedo sets were painted with
(tests/test_procedural_speed_equivalence.py pins them). A field is evaluated at the texels a
layer needs, a layer's mask only where it can be non-zero; a texel's value never depends on
which other texels are evaluated with it (the noise's rotation is a BLAS product per point).
Full-size fields are combined in place, in the item's own arrays: a fresh (N,) array per
operation costs about as much as the operation.

See docs/textures.md for the layout and the parameter distributions.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import BadInputError
from . import atlas as atlas_mod
from .noise import SurfaceNoise, detail_weight, smoothstep
from .params import AlbedoOptions, AlbedoParams, sample_albedo_params
from .regions import RegionGeometry, region_geometry
from .skin import LIP_EPIDERMIS_MM, LIP_OXYGENATION, SkinLUT
from .spots import freckle_and_mole_texels
from .surface import TexelSurface, texel_surface

if TYPE_CHECKING:
    from ..template import Template


STAGES = ("surface", "regions", "coarse_noise", "chromophores", "spots", "skin_lut", "lips", "pores", "brows",
          "scalp", "beard", "strands", "hair_mix", "gutter")
"""The stages :func:`render_albedo` reports in ``timings``, in the order it runs them."""


def make_albedo(template: Template, seed: int, index: int, tile_px: int = 1024,
                options: AlbedoOptions = AlbedoOptions(), timings: dict[str, float] | None = None) -> np.ndarray:
    """Item ``index`` of albedo set ``seed``: (tile_px, 2 * tile_px, 3) float32 linear RGB in [0, 1].

    Depends only on (template, seed, index, tile_px, options); the parameters themselves do not
    depend on ``tile_px``, so one item at two sizes shows the same person. See
    :func:`facegen.texture.pixels.to_srgb8` for an 8-bit sRGB image. ``timings``: see
    :func:`render_albedo`.
    """
    return render_albedo(template, sample_albedo_params(seed, index, options), tile_px, options.gutter_px,
                         timings=timings)


def render_albedo(template: Template, params: AlbedoParams, tile_px: int = 1024, gutter_px: int | None = None,
                  timings: dict[str, float] | None = None) -> np.ndarray:
    """Render sampled ``params`` into a (tile_px, 2 * tile_px, 3) float32 linear-RGB atlas.

    ``timings``, if given, gets the seconds spent in each of :data:`STAGES` added to it.
    """
    if int(tile_px) < 16:
        raise BadInputError(f"tile_px must be at least 16, got {tile_px}", key="tile_px")
    clock = _Clock(timings)
    gutter = atlas_mod.default_gutter(int(tile_px)) if gutter_px is None else int(gutter_px)
    plan = _painter_plan(template, int(tile_px), gutter)
    clock("surface")
    geometry = region_geometry(template)
    clock("regions")
    noise = SurfaceNoise(params.noise_seed)
    rgb = _skin_and_hair(plan, geometry, params, noise, template, clock)
    out = _atlas_image(plan, rgb)
    clock("gutter")
    return out


class _Clock:
    """Adds the seconds since the last call to ``timings[stage]`` (nothing when timings is None)."""

    def __init__(self, timings: dict[str, float] | None):
        self.timings = timings
        self.last = time.perf_counter()

    def __call__(self, stage: str) -> None:
        if self.timings is None:
            return
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + (now - self.last)
        self.last = now


_EMPTY = np.zeros(0, dtype=np.intp)
# |patches| (the jitter of the beard's edges) is at most 1.5 / sqrt(1.25) = 1.34: an fbm of two
# octaves of value noise in [-1, 1], interpolated (convex weights). Texels where the beard mask is
# exactly 0 for any jitter in [-_JITTER_BOUND, _JITTER_BOUND] are left out of the beard layer
# (mixing with opacity 0 leaves a texel as it is).
_JITTER_BOUND = 1.5


@dataclass(frozen=True, eq=False)
class _Plan:
    """Everything about painting at one atlas size that depends on the template only.

    Index arrays (``*_sel``) are sorted texel indices; the arrays beside them are the template-only
    factors of the layer at those texels, each computed with the expression (and float types) the
    layer uses, so a layer multiplies in the same values it would compute.
    """

    surf: TexelSurface
    face: np.ndarray  # (N,) 0.08 x face: log-melanin
    eye_sel: np.ndarray
    eye_m: np.ndarray  # exp(-(eye_d / 9)^2): periorbital melanin profile
    eye_h: np.ndarray  # log-hemoglobin increment under the lower lid
    cheek_sel: np.ndarray
    cheek_h: np.ndarray  # exp(-(cheek_d / 22)^2 / 2): flush profile
    nose_sel: np.ndarray
    nose: np.ndarray
    ear_sel: np.ndarray
    ear_h: np.ndarray
    lip_sel: np.ndarray
    lip: np.ndarray  # the lip mask at lip_sel
    lip_shade: np.ndarray
    lip_furrow: np.ndarray
    lip_points: np.ndarray
    pores: bool  # whether the pore octave is resolved anywhere
    pore_weight: np.ndarray  # (N,)
    pore_region: np.ndarray  # nose_sel | cheek_sel | lip_sel
    pore_factors: tuple[np.ndarray, ...]  # at pore_region: nose, cheek, lip factors (1 off each), weight
    fine_sel: np.ndarray
    fine_amp: np.ndarray
    fine_points: np.ndarray
    brow_sel: np.ndarray
    brow_width: np.ndarray
    brow_dy: np.ndarray
    brow_dh2: np.ndarray
    brow_taper: np.ndarray
    brow_hair_w: np.ndarray
    brow_points: np.ndarray
    lash_sel: np.ndarray
    lash_alpha: np.ndarray
    hair_order: np.ndarray  # the texels off the ears (ears < 0.5) by hairline segment, then by height
    hair_y: np.ndarray  # their heights y in that order
    hair_segments: np.ndarray  # (len(_HAIR_KNOTS),) where each segment starts in hair_order
    ear_fade: np.ndarray  # (N,) 1 - smoothstep(0.1, 0.5, ears)
    brow_link: tuple[np.ndarray, np.ndarray] | None  # the coarse link at brow_sel (the patches field)
    beard_sel: np.ndarray
    beard_top: np.ndarray  # float64 cheek line - y
    beard_bottom: np.ndarray  # float64 y - jaw line
    beard_theta: np.ndarray
    beard_cut: np.ndarray
    beard_link: tuple[np.ndarray, np.ndarray] | None  # the coarse link at beard_sel
    strand_w: np.ndarray  # (N,) detail weight of the strands octave
    brow_strands: tuple[np.ndarray, np.ndarray, np.ndarray]  # see _strand_texels
    beard_strands: tuple[np.ndarray, np.ndarray, np.ndarray]
    inside_f: np.ndarray  # (N,) float32 1 inside an island, 0 in the gutter
    n_inside: int
    runs: tuple[tuple[int, int, int], ...]  # runs of consecutive mapped texels: atlas start, stop, first texel
    longest_gap: int  # the most unmapped texels between two runs (or before the first, after the last)


@functools.lru_cache(maxsize=3)
def _painter_plan(template: Template, tile_px: int, gutter: int) -> _Plan:
    """The :class:`_Plan` of ``template`` at (tile_px, gutter), kept for the three most recent sizes."""
    surf = texel_surface(template, tile_px, gutter)
    g = region_geometry(template)
    tm = surf.tm
    ch = surf.channel
    pos, texel_mm = surf.points, tm.texel_mm
    f32 = np.float32

    eye_sel = np.flatnonzero(ch("eye_d") < 27.0)
    eye_d, eye_dy = ch("eye_d")[eye_sel], ch("eye_dy")[eye_sel]
    cheek_sel = np.flatnonzero(ch("cheek_d") < 75.0)
    cheek_d = ch("cheek_d")[cheek_sel]
    nose_sel = np.flatnonzero(ch("nose") > 0.1)
    nose = smoothstep(0.1, 0.7, ch("nose")[nose_sel])
    ear_sel = np.flatnonzero(ch("ears") > 0.1)
    lip_sel = np.flatnonzero(ch("lip_sd") < 0.8)
    lip = 1.0 - smoothstep(-0.8, 0.8, ch("lip_sd")[lip_sel])

    weight = detail_weight(0.55, texel_mm)
    sel = np.flatnonzero(weight > 0)
    fine_w = detail_weight(0.3, texel_mm[sel])
    fine = np.flatnonzero(fine_w > 0.25)

    brow_sel = np.flatnonzero((ch("brow_dh") < 12.0) & (np.abs(ch("brow_dy")) < 15.0))
    brow_t = ch("brow_t")[brow_sel]
    lash = eye_sel[eye_dy > 0]

    beard_sel = np.flatnonzero((surf.theta < 80.0) & (pos[1] < g.sideburn_y + 5.0) & (pos[1] > g.chin_y - 40.0))
    top, bottom, theta_fade, cut = _beard_geometry(surf, g, beard_sel)
    j = _JITTER_BOUND
    live = (top > -5.0 - 3.0 * j) & (bottom > -6.0 - 5.0 * j) & (theta_fade > 0) & (cut > 0)
    strand_w = detail_weight(0.45, texel_mm)

    off_ears = np.flatnonzero(ch("ears") < 0.5)
    segment = np.clip(np.searchsorted(_HAIR_KNOTS, surf.theta[off_ears], side="right") - 1, 0, len(_HAIR_KNOTS) - 2)
    hair_order = off_ears[np.lexsort((pos[1][off_ears], segment))].astype(np.int32)
    hair_segments = np.searchsorted(np.sort(segment), np.arange(len(_HAIR_KNOTS)))

    cheek_pores = 1.0 + 0.5 * np.exp(-0.5 * (cheek_d / 18.0) ** 2)  # the pores' regional factors
    pore_region = np.union1d(np.union1d(nose_sel, cheek_sel), lip_sel)
    inside_f = tm.inside.astype(np.float32)
    runs = _mapped_runs(tm.index)
    plan = _Plan(
        surf=surf,
        face=f32(0.08) * ch("face"),
        eye_sel=eye_sel,
        eye_m=np.exp(-((eye_d / 9.0) ** 2)),
        eye_h=np.log1p(0.5 * np.exp(-((eye_d / 5.0) ** 2)) * smoothstep(-1.0, 1.0, eye_dy)),
        cheek_sel=cheek_sel,
        cheek_h=np.exp(-0.5 * (cheek_d / 22.0) ** 2),
        nose_sel=nose_sel,
        nose=nose,
        ear_sel=ear_sel,
        ear_h=np.log1p(0.6 * smoothstep(0.1, 0.6, ch("ears")[ear_sel])),
        lip_sel=lip_sel,
        lip=lip,
        lip_shade=0.2 * np.exp(-((ch("lip_inner_d")[lip_sel] / 3.0) ** 2)),
        lip_furrow=0.1 * detail_weight(0.5, texel_mm[lip_sel]),
        lip_points=pos[:, lip_sel],
        pores=len(sel) > 0,
        pore_weight=weight,
        pore_region=pore_region,
        pore_factors=(_on_region(pore_region, nose_sel, 1.0 + 0.8 * nose), _on_region(pore_region, cheek_sel, cheek_pores),
                      _on_region(pore_region, lip_sel, 1.0 - lip), weight[pore_region]),
        fine_sel=sel[fine],
        fine_amp=0.3 * fine_w[fine],
        fine_points=pos[:, sel[fine]],
        brow_sel=brow_sel,
        brow_width=1.0 - 0.55 * np.clip(brow_t, 0, 1),
        brow_dy=ch("brow_dy")[brow_sel],
        brow_dh2=ch("brow_dh")[brow_sel] ** 2,
        brow_taper=0.55 + 0.45 * smoothstep(0.0, 0.2, brow_t),
        brow_hair_w=detail_weight(0.35, texel_mm[brow_sel]),
        brow_points=pos[:, brow_sel],
        lash_sel=lash,
        lash_alpha=0.45 * smoothstep(1.6, 0.4, ch("eye_d")[lash]),
        hair_order=hair_order,
        hair_y=pos[1][hair_order],
        hair_segments=hair_segments,
        ear_fade=1.0 - smoothstep(0.1, 0.5, ch("ears")),
        brow_link=surf.link_at(brow_sel) if surf.link is not None else None,
        beard_sel=beard_sel[live],
        beard_top=top[live],
        beard_bottom=bottom[live],
        beard_theta=theta_fade[live],
        beard_cut=cut[live],
        beard_link=surf.link_at(beard_sel[live]) if surf.link is not None else None,
        strand_w=strand_w,
        brow_strands=_strand_texels(pos, strand_w, brow_sel),
        beard_strands=_strand_texels(pos, strand_w, beard_sel[live]),
        inside_f=inside_f,
        n_inside=int(tm.inside.sum()),
        runs=runs,
        longest_gap=_longest_gap(runs, tm.shape[0] * tm.shape[1]),
    )
    for name, value in vars(plan).items():
        for a in value if isinstance(value, tuple) else (value,):
            if isinstance(a, np.ndarray) and a is not pos and name != "surf":  # the surface's own arrays stay as they are
                a.flags.writeable = False
    return plan


def _on_region(region: np.ndarray, sel: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` at the texels ``sel`` (a subset of ``region``, both sorted) placed on ``region``,
    float32 1 at its other texels."""
    out = np.ones(len(region), dtype=np.float32)
    out[np.searchsorted(region, sel)] = values
    return out


def _mapped_runs(index: np.ndarray) -> tuple[tuple[int, int, int], ...]:
    """The runs of consecutive flat indices in ``index`` (sorted, distinct): (first index, last
    index + 1, position of the first in ``index``) each."""
    if len(index) == 0:
        return ()
    if np.any(np.diff(index) <= 0):
        raise ValueError("texel map index must be sorted and distinct")
    starts = np.concatenate([[0], np.flatnonzero(np.diff(index) != 1) + 1])
    stops = np.append(starts[1:], len(index))
    return tuple(zip(index[starts].tolist(), (index[stops - 1] + 1).tolist(), starts.tolist()))


def _longest_gap(runs: tuple[tuple[int, int, int], ...], size: int) -> int:
    """The most unmapped texels of an atlas of ``size`` texels before, between or after ``runs``."""
    ends = [0] + [b for _, b, _ in runs]
    starts = [a for a, _, _ in runs] + [size]
    return max(a - b for a, b in zip(starts, ends))


def _strand_texels(pos: np.ndarray, strand_w: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where in ``sel`` the strands octave is resolved (positions), those texels' points and weights."""
    weight = strand_w.take(sel)
    at = np.flatnonzero(weight > 0)
    return at, np.take(pos, sel.take(at), axis=1), weight.take(at)  # take: faster than fancy indexing


def _strands(noise: SurfaceNoise, n: int, texels: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """The strands field (n,) float32 at a layer's n texels: noise x detail weight where the octave
    is resolved (``texels`` from _strand_texels), 0 elsewhere (where its weight is 0)."""
    at, points, weight = texels
    out = np.zeros(n, dtype=np.float32)
    if len(at):
        field = noise("strands", points, 0.45)
        field *= weight
        out[at] = field
    return out


def _beard_geometry(surf: TexelSurface, g: RegionGeometry, sel: np.ndarray):
    """The template-only terms of the beard mask at texels ``sel``: cheek line - y and y - jaw
    line (float64, mm; the jitter is added to them), the fade toward the ears, and the cut-outs
    (lips, nose, ears), each as :func:`_beard_mask` computes them."""
    pos = surf.points[:, sel]
    y, theta = pos[1], surf.theta[sel]
    ax = np.abs(pos[0])
    mx, my = g.mouth_corner_x, g.mouth_corner_y
    top = np.interp(ax, [0.0, 0.8 * mx, 1.25 * mx, 1.9 * mx, 2.6 * mx, 3.0 * mx],
                    [g.nose_base_y - 4.0, my + 13.0, my + 2.0, my + 16.0, g.sideburn_y - 28.0, g.sideburn_y - 22.0])
    bottom = np.interp(theta, [0.0, 50.0, 78.0], [g.chin_y - 20.0, g.chin_y - 10.0, g.ear_bottom_y - 18.0])
    theta_fade = 1.0 - smoothstep(72.0, 80.0, theta)
    lip = 1.0 - smoothstep(-1.5, 1.0, surf.channel("lip_sd")[sel])
    cut = ((1.0 - lip) * (1.0 - smoothstep(0.2, 0.6, surf.channel("nose")[sel]))
           * (1.0 - smoothstep(0.1, 0.5, surf.channel("ears")[sel])))
    return top - y, y - bottom, theta_fade, cut


def _beard_mask(plan: _Plan, jitter: np.ndarray) -> np.ndarray:
    """Beard-shadow opacity before density at ``plan.beard_sel``, float32 in [0, 1]; ``jitter``
    is the patches field there.

    Below a cheek line running from under the nose past the mouth corners up to the sideburns,
    above a line under the jaw, in front of the ears; not on the lips, the nose or the ears.
    """
    beard = (smoothstep(-5.0, 5.0, plan.beard_top + 3.0 * jitter) * smoothstep(-6.0, 6.0, plan.beard_bottom + 5.0 * jitter)
             * plan.beard_theta)
    beard *= plan.beard_cut
    return beard.astype(np.float32)


_HAIR_KNOTS = np.array([0, 30, 45, 58, 66, 69, 76, 84, 102, 120, 180], dtype=np.float32)  # azimuths, degrees
# Scalp texels lie above the hairline minus 2.5 mm minus 4 |hairline field| (at most 4 x 1.5, as
# _JITTER_BOUND): a texel more than _HAIR_REACH below both knots of its segment is never hair.
_HAIR_REACH = 2.5 + 4.0 * _JITTER_BOUND + 0.5


def _hair_heights(g: RegionGeometry, p: AlbedoParams) -> np.ndarray:
    """(len(_HAIR_KNOTS),) float32 hairline heights, mm, at the knots: the front hairline
    ``hairline_mm`` above the brows (raised by recession), a temple corner at 45°, down to the
    sideburn in front of the ear (66-76°), over the ear (84-102°), behind it, to the nape at 180°."""
    front = g.brow_y + p.hairline_mm + 15.0 * p.recession
    temple = g.brow_y + p.hairline_mm - 14.0 + 30.0 * p.recession
    return np.array([front, front - 3.0, temple, front - 40.0 + 20.0 * p.recession, g.sideburn_y + 10.0,
                     g.sideburn_y - 22.0, g.sideburn_y - 22.0, g.ear_top_y + 6.0, g.ear_top_y + 6.0,
                     g.ear_bottom_y + 4.0, g.ear_bottom_y - 30.0], dtype=np.float32)


def _hair_line(theta: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """float32 height of the scalp hairline, mm, at azimuths ``theta`` (degrees): piecewise
    linear through ``heights`` at _HAIR_KNOTS."""
    return np.interp(theta, _HAIR_KNOTS, heights).astype(np.float32)


def _hair_candidates(plan: _Plan, heights: np.ndarray) -> np.ndarray:
    """The texels off the ears that are not too far below the hairline to be hair (unsorted)."""
    lowest = np.minimum(heights[:-1], heights[1:]) - _HAIR_REACH
    parts = []
    for k, floor in enumerate(lowest):
        s, e = plan.hair_segments[k], plan.hair_segments[k + 1]
        parts.append(plan.hair_order[s + np.searchsorted(plan.hair_y[s:e], floor, side="right"):e])
    return np.concatenate(parts)


def _mix(rgb: np.ndarray, sel: np.ndarray, alpha: np.ndarray, colour) -> None:
    """rgb[:, sel] <- lerp(rgb[:, sel], colour, alpha) in place, rgb (3, N); alpha (len(sel),) is
    clipped to [0, 1]."""
    if len(sel) == 0:
        return
    a = np.clip(alpha, 0.0, 1.0).astype(np.float32, copy=False)
    col = np.broadcast_to(np.asarray(colour, dtype=np.float32), (3,))
    for c in range(3):
        x = rgb[c].take(sel)
        step = np.subtract(col[c], x)
        step *= a
        x += step
        rgb[c][sel] = x


def _texture(base: float, a: float, strands: np.ndarray, b: float, patches: np.ndarray) -> np.ndarray:
    """clip(base + a x strands + b x patches, 0, 1), float32, in place in ``strands`` and ``patches``."""
    strands *= a
    strands += base
    patches *= b
    strands += patches
    return np.clip(strands, 0, 1, out=strands)


_FIELDS = (("blotch_m", 28.0, 3), ("blotch_h", 22.0, 3), ("mottle", 5.0, 2), ("patches", 7.0, 2), ("hairline", 9.0, 2))


def _skin_and_hair(plan: _Plan, g: RegionGeometry, p: AlbedoParams, noise: SurfaceNoise, template: Template,
                   clock: _Clock) -> np.ndarray:
    """(3, N) float32 linear RGB at every mapped texel, one row a channel.

    Regional layers are evaluated only on the texels near their feature (``*_sel`` index
    arrays); the masks are exactly zero outside those cut-offs.
    """
    surf = plan.surf
    n = len(surf.tm.index)
    pos = surf.points
    f32 = np.float32

    # Low-frequency fields (wavelengths of 3 mm and up), computed on the coarse atlas; the
    # mottling everywhere, the hairline and patches only where they are used.
    base = surf.coarse if surf.coarse is not None else surf
    names = [f for f in _FIELDS if f[0] != "hairline" or p.scalp_coverage > 0]
    coarse = {name: noise.fbm(name, base.points, spacing, octaves) for name, spacing, octaves in names}
    clock("coarse_noise")
    blotch_m, blotch_h, mottle = surf.upsample_planes(np.stack([coarse["blotch_m"], coarse["blotch_h"], coarse["mottle"]]))
    # The patches field where it is used: the brows, the beard (if any); the scalp's below.
    patches = np.empty(n, dtype=np.float32)
    patches[plan.brow_sel] = surf.upsample_planes(coarse["patches"][None], plan.brow_sel, plan.brow_link)[0]
    if p.beard:
        patches[plan.beard_sel] = surf.upsample_planes(coarse["patches"][None], plan.beard_sel, plan.beard_link)[0]

    # Chromophores per texel (natural logs of the volume fractions): log_m = log(melanin) +
    # blotch_melanin x blotch_m + 0.05 x mottle + face, in the fields' own arrays.
    log_m = np.multiply(blotch_m, f32(p.blotch_melanin), out=blotch_m)
    log_m += f32(np.log(p.melanin))
    mottle *= f32(0.05)
    log_m += mottle
    log_m += plan.face
    log_h = np.multiply(blotch_h, f32(p.blotch_hemoglobin), out=blotch_h)
    log_h += f32(np.log(p.hemoglobin))

    log_m[plan.eye_sel] += np.log1p(p.periorbital * plan.eye_m)
    log_h[plan.eye_sel] += plan.eye_h
    log_h[plan.cheek_sel] += np.log1p(p.flush * plan.cheek_h)
    log_h[plan.nose_sel] += np.log1p(p.nose_redness * plan.nose)
    log_h[plan.ear_sel] += plan.ear_h
    clock("chromophores")

    if p.freckles > 0 or p.moles:
        texels, values = freckle_and_mole_texels(surf, g, template, p)
        log_m[texels] += values
    clock("spots")
    rgb = SkinLUT(p.eumelanin_fraction, p.oxygenation).lookup_log_planes(log_m, log_h)
    clock("skin_lut")
    # Lips: their own layer (thin epidermis, oxygenated blood), blended in by the lip mask.
    lip_sel = plan.lip_sel
    if len(lip_sel):
        lips = SkinLUT(p.eumelanin_fraction, LIP_OXYGENATION, LIP_EPIDERMIS_MM).lookup_log_planes(
            log_m[lip_sel] + f32(np.log(p.lip_melanin)), log_h[lip_sel] + f32(np.log1p(p.lip_redness)))
        # Darker and moister toward the mouth opening; fine vertical furrows.
        shade = plan.lip_shade.copy()
        shade += plan.lip_furrow * smoothstep(0.0, 0.6, noise.stretched("lip_lines", plan.lip_points, (0.5, 5.0, 5.0)))
        lips *= 1.0 - shade
        alpha = np.clip(plan.lip, 0.0, 1.0).astype(np.float32)
        for c in range(3):
            x = rgb[c].take(lip_sel)
            x += (f32(0.0) - x) * alpha
            x += lips[c] * plan.lip
            rgb[c, lip_sel] = x
    clock("lips")

    # Pores: sparse pits, stronger on the nose and cheeks, none on the lips.
    # Evaluated at every texel: where the octave is not resolved its weight, and so the amount, is
    # 0, and the factor exactly 1.
    if p.pores > 0 and plan.pores:
        # amount = pores x nose x cheek x lip factors x weight, in that order: outside those
        # regions pores x weight; on their union (pore_region) the product, each factor 1 (an
        # exact no-op) off its own region.
        amount = np.multiply(plan.pore_weight, f32(p.pores))
        regional = np.multiply(plan.pore_factors[0], f32(p.pores))
        for factor in plan.pore_factors[1:]:
            regional *= factor
        amount[plan.pore_region] = regional
        pits = noise("pores", pos, 0.55)
        smoothstep(0.15, 0.6, pits, out=pits)
        fine = plan.fine_sel
        if len(fine):  # the finer octave only where it is resolved
            pits[fine] += plan.fine_amp * noise("pores_fine", plan.fine_points, 0.3)
        pits *= amount
        np.subtract(1.0, pits, out=pits)
        rgb *= pits
    clock("pores")

    # Hair layers over the skin (linear RGB, by opacity), each on the texels it touches.
    hair_col = p.hair_color().astype(np.float32)
    brow_sel = plan.brow_sel
    brow_w = p.brow_width_mm * plan.brow_width
    brow_r = np.sqrt((plan.brow_dy + p.brow_offset_mm) ** 2 + plan.brow_dh2)
    brow = 1.0 - smoothstep(brow_w - 1.8, brow_w + 1.2, brow_r + 0.8 * patches[brow_sel])
    brow *= plan.brow_taper  # sparser at the inner end
    brow_hairs = plan.brow_hair_w * noise.stretched("brow_hairs", plan.brow_points, (1.6, 0.35, 0.35))
    clock("brows")
    hair_sel = _EMPTY
    if p.scalp_coverage > 0:
        heights = _hair_heights(g, p)
        mark = np.zeros(n, dtype=bool)
        mark[_hair_candidates(plan, heights)] = True
        cand = np.flatnonzero(mark)
        hairline, cand_patches = surf.upsample_planes(np.stack([coarse["hairline"], coarse["patches"]]), cand)
        rise = pos[1].take(cand)  # y - hairline height + 4 x hairline field, in place
        rise -= _hair_line(surf.theta.take(cand), heights)
        hairline *= 4.0
        rise += hairline
        scalp = np.flatnonzero(rise > -2.5)
        hair_sel = cand.take(scalp)
        hair = rise.take(scalp)
        smoothstep(-2.5, 2.5, hair, out=hair)
        hair *= plan.ear_fade.take(hair_sel)
    clock("scalp")
    beard_sel = _EMPTY
    if p.beard:
        beard_sel = plan.beard_sel
        beard = _beard_mask(plan, patches[beard_sel])
    clock("beard")
    # Strands: where the octave is resolved (elsewhere its weight, and so the field, is 0), at each
    # layer's texels (the few texels two layers share get the same values twice).
    brow_strands = _strands(noise, len(brow_sel), plan.brow_strands)
    if len(hair_sel):
        hair_strands = _strands(noise, len(hair_sel), _strand_texels(pos, plan.strand_w, hair_sel))
    if len(beard_sel):
        beard_strands = _strands(noise, len(beard_sel), plan.beard_strands)
    clock("strands")
    _mix(rgb, brow_sel, p.brow_density * brow * np.clip(0.8 + 0.3 * brow_strands + 0.5 * brow_hairs, 0, 1),
         p.brow_color())
    _mix(rgb, plan.lash_sel, plan.lash_alpha, p.brow_color())
    if len(hair_sel):
        texture = _texture(0.85, 0.5, hair_strands, 0.1, cand_patches.take(scalp))
        _mix(rgb, hair_sel, p.scalp_coverage * hair * texture, hair_col)
    if len(beard_sel):
        shadow = 0.75 * hair_col + 0.25 * np.array([0.05, 0.06, 0.09], dtype=np.float32)
        texture = _texture(0.7, 0.8, beard_strands, 0.2, patches.take(beard_sel))
        _mix(rgb, beard_sel, p.beard_density * beard * texture, shadow)
    clock("hair_mix")
    return rgb


_BLOCK = 65536


def _atlas_image(plan: _Plan, rgb: np.ndarray) -> np.ndarray:
    """Clip (3, N) colour to [0, 1] (in place) and place it in the (H, W, 3) atlas; unmapped
    texels get the mean colour of the islands' texels (the float32 running sum in texel order,
    as ``colours[inside].mean(0)`` makes it)."""
    tm = plan.surf.tm
    n = rgb.shape[1]
    red = np.empty(min(n, _BLOCK), dtype=np.float32)
    green_blue = np.empty(min(n, _BLOCK), dtype=np.complex64)
    sum_r, sum_gb = np.float32(0.0), np.complex64(0.0)
    for s in range(0, n, _BLOCK):
        e = min(n, s + _BLOCK)
        np.clip(rgb[:, s:e], 0.0, 1.0, out=rgb[:, s:e])
        inside = plan.inside_f[s:e]  # gutter texels add exactly 0 to the running sums
        r = np.multiply(rgb[0, s:e], inside, out=red[:e - s])
        r[0] += sum_r
        np.add.accumulate(r, out=r)
        sum_r = r[-1]
        # A complex64 sum is two float32 sums, green's and blue's, in one pass (their chains of
        # dependent additions overlap).
        gb = green_blue[:e - s]
        np.multiply(rgb[1, s:e], inside, out=gb.real)
        np.multiply(rgb[2, s:e], inside, out=gb.imag)
        gb[0] += sum_gb
        np.add.accumulate(gb, out=gb)
        sum_gb = gb[-1]
    fill = np.array([sum_r, sum_gb.real, sum_gb.imag], dtype=np.float32)
    if plan.n_inside:
        np.true_divide(fill, np.intp(plan.n_inside), out=fill, casting="unsafe")
    else:
        fill[:] = 0.5
    h, w = tm.shape
    img = np.empty((h * w, 3), dtype=np.float32)
    # Run by run of consecutive mapped texels: each texel of the atlas is written once, in order;
    # the gaps are copied from rows of the fill colour (faster than broadcasting it).
    gap = np.empty((plan.longest_gap, 3), dtype=np.float32)
    gap[:] = fill
    done = 0
    for a, b, s in plan.runs:
        img[done:a] = gap[:a - done]
        img[a:b] = rgb[:, s:s + b - a].T
        done = b
    img[done:] = gap[:h * w - done]
    return img.reshape(h, w, 3)
