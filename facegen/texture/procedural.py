"""Procedural albedo maps in the template's UV atlas: the painters of skin, lips, pores and hair.

A map is a function of (template, seed, index, tile_px): :func:`make_albedo` samples the
parameters (:mod:`facegen.texture.params`) and :func:`render_albedo` paints them. Every
spatial field (regional masks, mottling, freckles, moles, pores, hair) is evaluated at the 3D
surface point each texel shows (:mod:`facegen.texture.surface`), never in UV space, so colour
is continuous across UV seams wherever the surface is. Colour comes from a chromophore model
(:mod:`facegen.texture.skin`): per texel a melanin and a hemoglobin volume fraction, then hair
layers mixed over the skin in linear RGB.

See docs/textures.md for the layout and the parameter distributions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import BadInputError
from .noise import SurfaceNoise, detail_weight, smoothstep
from .params import AlbedoOptions, AlbedoParams, sample_albedo_params
from .regions import RegionGeometry, region_geometry
from .skin import LIP_EPIDERMIS_MM, LIP_OXYGENATION, SkinLUT
from .spots import freckles_and_moles
from .surface import TexelSurface, texel_surface

if TYPE_CHECKING:
    from ..template import Template


def make_albedo(template: Template, seed: int, index: int, tile_px: int = 1024,
                options: AlbedoOptions = AlbedoOptions()) -> np.ndarray:
    """Item ``index`` of albedo set ``seed``: (tile_px, 2 * tile_px, 3) float32 linear RGB in [0, 1].

    Depends only on (template, seed, index, tile_px, options); the parameters themselves do not
    depend on ``tile_px``, so one item at two sizes shows the same person. See
    :func:`facegen.texture.pixels.to_srgb8` for an 8-bit sRGB image.
    """
    return render_albedo(template, sample_albedo_params(seed, index, options), tile_px, options.gutter_px)


def render_albedo(template: Template, params: AlbedoParams, tile_px: int = 1024, gutter_px: int | None = None) -> np.ndarray:
    """Render sampled ``params`` into a (tile_px, 2 * tile_px, 3) float32 linear-RGB atlas."""
    if int(tile_px) < 16:
        raise BadInputError(f"tile_px must be at least 16, got {tile_px}", key="tile_px")
    surf = texel_surface(template, int(tile_px), gutter_px)
    geometry = region_geometry(template)
    noise = SurfaceNoise(params.noise_seed)
    rgb = _skin_and_hair(surf, geometry, params, noise, template)
    np.clip(rgb, 0.0, 1.0, out=rgb)
    inside = surf.tm.inside
    fill = rgb[inside].mean(0) if inside.any() else np.full(3, 0.5, np.float32)
    return surf.tm.scatter(rgb, fill)


def _coarse_fields(surf: TexelSurface, noise: SurfaceNoise) -> dict[str, np.ndarray]:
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


def _hair_line(surf: TexelSurface, g: RegionGeometry, p: AlbedoParams) -> np.ndarray:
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


def _beard_mask(surf: TexelSurface, g: RegionGeometry, jitter: np.ndarray, sel: np.ndarray) -> np.ndarray:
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
    beard = (smoothstep(-5.0, 5.0, top - y + 3.0 * j) * smoothstep(-6.0, 6.0, y - bottom + 5.0 * j)
             * (1.0 - smoothstep(72.0, 80.0, theta)))
    lip = 1.0 - smoothstep(-1.5, 1.0, surf.channel("lip_sd")[sel])
    beard *= ((1.0 - lip) * (1.0 - smoothstep(0.2, 0.6, surf.channel("nose")[sel]))
              * (1.0 - smoothstep(0.1, 0.5, surf.channel("ears")[sel])))
    return beard.astype(np.float32)


def _mix(rgb: np.ndarray, sel: np.ndarray, alpha: np.ndarray, colour) -> None:
    """rgb[sel] <- lerp(rgb[sel], colour, alpha) in place; alpha (len(sel),) is clipped to [0, 1]."""
    if len(sel) == 0:
        return
    a = np.clip(alpha, 0.0, 1.0).astype(np.float32)[:, None]
    rgb[sel] += (np.asarray(colour, dtype=np.float32)[None] - rgb[sel]) * a


def _skin_and_hair(surf: TexelSurface, g: RegionGeometry, p: AlbedoParams, noise: SurfaceNoise, template: Template) -> np.ndarray:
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
    log_h[eye_sel] += np.log1p(0.5 * np.exp(-((eye_d / 5.0) ** 2)) * smoothstep(-1.0, 1.0, eye_dy))
    cheek_sel = np.flatnonzero(ch("cheek_d") < 75.0)
    cheek_d = ch("cheek_d")[cheek_sel]
    log_h[cheek_sel] += np.log1p(p.flush * np.exp(-0.5 * (cheek_d / 22.0) ** 2))
    nose_sel = np.flatnonzero(ch("nose") > 0.1)
    nose = smoothstep(0.1, 0.7, ch("nose")[nose_sel])
    log_h[nose_sel] += np.log1p(p.nose_redness * nose)
    ear_sel = np.flatnonzero(ch("ears") > 0.1)
    log_h[ear_sel] += np.log1p(0.6 * smoothstep(0.1, 0.6, ch("ears")[ear_sel]))
    lip = np.zeros(n, dtype=np.float32)
    lip_sel = np.flatnonzero(ch("lip_sd") < 0.8)
    lip[lip_sel] = 1.0 - smoothstep(-0.8, 0.8, ch("lip_sd")[lip_sel])

    if p.freckles > 0 or p.moles:
        log_m += freckles_and_moles(surf, g, template, p)
    rgb = SkinLUT(p.eumelanin_fraction, p.oxygenation).lookup_log(log_m, log_h)
    # Lips: their own layer (thin epidermis, oxygenated blood), blended in by the lip mask.
    if len(lip_sel):
        lips = SkinLUT(p.eumelanin_fraction, LIP_OXYGENATION, LIP_EPIDERMIS_MM).lookup_log(
            log_m[lip_sel] + f32(np.log(p.lip_melanin)), log_h[lip_sel] + f32(np.log1p(p.lip_redness)))
        # Darker and moister toward the mouth opening; fine vertical furrows.
        shade = 0.2 * np.exp(-((ch("lip_inner_d")[lip_sel] / 3.0) ** 2))
        furrow_w = detail_weight(0.5, texel_mm[lip_sel])
        shade += 0.1 * furrow_w * smoothstep(0.0, 0.6, noise.stretched("lip_lines", pos[:, lip_sel], (0.5, 5.0, 5.0)))
        lips *= (1.0 - shade)[:, None]
        _mix(rgb, lip_sel, lip[lip_sel], 0.0)
        rgb[lip_sel] += lips * lip[lip_sel, None]

    # Pores: sparse pits, stronger on the nose and cheeks, none on the lips.
    if p.pores > 0:
        weight = detail_weight(0.55, texel_mm)
        sel = np.flatnonzero(weight > 0)
        if len(sel):
            amount = np.full(n, p.pores, dtype=np.float32)
            amount[nose_sel] *= 1.0 + 0.8 * nose
            amount[cheek_sel] *= 1.0 + 0.5 * np.exp(-0.5 * (cheek_d / 18.0) ** 2)
            amount[lip_sel] *= 1.0 - lip[lip_sel]
            amount *= weight
            pts = pos if len(sel) == n else pos[:, sel]
            pits = smoothstep(0.15, 0.6, noise("pores", pts, 0.55))
            fine_w = detail_weight(0.3, texel_mm[sel])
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
    brow = 1.0 - smoothstep(brow_w - 1.8, brow_w + 1.2, brow_r + 0.8 * low["patches"][brow_sel])
    brow *= 0.55 + 0.45 * smoothstep(0.0, 0.2, brow_t)  # sparser at the inner end
    brow_hairs = detail_weight(0.35, texel_mm[brow_sel]) * noise.stretched("brow_hairs", pos[:, brow_sel],
                                                                              (1.6, 0.35, 0.35))
    hair_sel = np.zeros(0, dtype=np.int64)
    if p.scalp_coverage > 0:
        rise = pos[1] - _hair_line(surf, g, p) + 4.0 * low["hairline"]
        hair_sel = np.flatnonzero((rise > -2.5) & (ch("ears") < 0.5))
        hair = (smoothstep(-2.5, 2.5, rise[hair_sel]) * (1.0 - smoothstep(0.1, 0.5, ch("ears")[hair_sel])))
    beard_sel = np.zeros(0, dtype=np.int64)
    if p.beard:
        beard_sel = np.flatnonzero((surf.theta < 80.0) & (pos[1] < g.sideburn_y + 5.0) & (pos[1] > g.chin_y - 40.0))
        beard = _beard_mask(surf, g, low["patches"], beard_sel)
    touched = np.zeros(n, dtype=bool)
    for sel in (brow_sel, hair_sel, beard_sel):
        touched[sel] = True
    hairy = np.flatnonzero(touched)
    if len(hairy):
        strands[hairy] = noise("strands", pos[:, hairy], 0.45) * detail_weight(0.45, texel_mm[hairy])
    _mix(rgb, brow_sel, p.brow_density * brow * np.clip(0.8 + 0.3 * strands[brow_sel] + 0.5 * brow_hairs, 0, 1),
         p.brow_color())
    lash = eye_sel[eye_dy > 0]
    _mix(rgb, lash, 0.45 * smoothstep(1.6, 0.4, ch("eye_d")[lash]), p.brow_color())
    if len(hair_sel):
        texture = np.clip(0.85 + 0.5 * strands[hair_sel] + 0.1 * low["patches"][hair_sel], 0, 1)
        _mix(rgb, hair_sel, p.scalp_coverage * hair * texture, hair_col)
    if len(beard_sel):
        shadow = 0.75 * hair_col + 0.25 * np.float32([0.05, 0.06, 0.09])
        texture = np.clip(0.7 + 0.8 * strands[beard_sel] + 0.2 * low["patches"][beard_sel], 0, 1)
        _mix(rgb, beard_sel, p.beard_density * beard * texture, shadow)
    return rgb
