"""Quality measures of generated and upscaled albedo atlases (docs/textures.md, "Metrics").

All functions take atlases as (N, H, 2H, 3) float32 *linear* RGB in [0, 1] unless noted.

* **Feature space** (:func:`atlas_features`, no learned network, nothing downloaded): per map
  (a) CIELAB means on a 4 x 8 grid of cells over the atlas (96 values), (b) CIELAB mean
  and L* standard deviation of each region (forehead, cheeks, lips, scalp: 16 values),
  (c) log10 of the mean squared Laplacian-pyramid band of L* inside the islands, 4 octaves
  from the finest (4 values, times 10 so one decade weighs 10 L* units). 116 dimensions.
* **Fréchet distance** between two sets of features: ||mu_a - mu_b||^2 +
  tr(C_a + C_b - 2 (C_a C_b)^(1/2)). Reported for generated vs held-out maps beside the
  floor: a subset of the training maps, of the generated set's size, vs the same held-out maps.
* **Region colour Fréchet distance**: the same on the 12-d vector of region CIELAB means.
* **Tones**: the individual typology angle (ITA) of each map's cheek mean colour; histograms
  in 10-degree bins from -90 to 90; coverage = share of the bins holding at least 1 % of the
  training maps in which generated maps also fall.
* **Nearest-training distances**: Euclidean distances in the feature space, standardized by
  the training features' per-dimension standard deviation, from each generated and each
  held-out map to its nearest training map; memorization shows as generated maps sitting
  closer than held-out ones (ratio of medians generated / held-out < 1).
* **Upscaler**: held-out full-size maps are shrunk by the scale as GAN training data is
  (box filter in linear light), then upscaled by the network and by bicubic interpolation.
  PSNR on 8-bit sRGB values (peak 255), and the high-frequency energy ratio: mean squared
  value of x - G_sigma(x) with sigma = scale / 2 output pixels (detail the low-resolution
  map cannot hold), output over real.
* **Seams**: mean absolute sRGB difference (0-255, averaged over channels) between the two
  sides of every UV seam (both UVs of the same surface point, bilinear), over the mean absolute
  difference between horizontally neighbouring texels inside an island (both centres in an
  island and within 2 texel footprints on the surface). Want <= 1.5.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import linalg

from . import atlas as atlas_mod
from .regions import RegionGeometry, region_geometry
from .skin import ita_degrees, linear_rgb_to_lab, linear_to_srgb
from .surface import texel_surface

if TYPE_CHECKING:
    from ..template import Template

REGIONS = ("forehead", "cheeks", "lips", "scalp")
GRID = (4, 8)
ITA_BINS = np.arange(-90.0, 91.0, 10.0)


@dataclass(frozen=True)
class RegionMasks:
    """(H, W) bool masks of each region at one atlas size (texel centres inside the islands)."""

    tile_px: int
    masks: dict
    inside: np.ndarray


@functools.lru_cache(maxsize=4)
def region_masks(template: Template, tile_px: int) -> RegionMasks:
    """Forehead (its part), cheeks (within 18 mm of the cheek centres, off the lips and nose),
    lips (inside the outer lip contour, outside the inner one), scalp (off the face, above the
    ears' top), from the procedural model's per-vertex geometry. Kept per (template, size)."""
    surf = texel_surface(template, int(tile_px), 0)
    g = region_geometry(template)
    ch = {n: surf.channels[:, k] for k, n in enumerate(RegionGeometry.CHANNELS)}
    y = surf.tm.positions[:, 1]
    inside = surf.tm.inside
    sel = {
        "forehead": (ch["forehead"] > 0.5) & (ch["brow_dy"] > 8.0),
        "cheeks": (ch["cheek_d"] < 18.0) & (ch["lip_sd"] > 4.0) & (ch["nose"] < 0.3) & (ch["eye_d"] > 6.0),
        "lips": (ch["lip_sd"] < -0.5) & (ch["lip_inner_d"] > 1.0),
        "scalp": (ch["face"] < 0.2) & (ch["ears"] < 0.1) & (y > g.ear_top_y + 10.0),
    }
    h, w = surf.tm.shape
    masks = {}
    for name, m in sel.items():
        img = np.zeros(h * w, bool)
        img[surf.tm.index[m & inside]] = True
        masks[name] = img.reshape(h, w)
    inside_img = np.zeros(h * w, bool)
    inside_img[surf.tm.index[inside]] = True
    return RegionMasks(int(tile_px), masks, inside_img.reshape(h, w))


def _resize_masks(masks: RegionMasks, h: int) -> RegionMasks:
    if masks.tile_px == h:
        return masks
    raise ValueError(f"masks are for {masks.tile_px} px tiles, images are {h} px")


def region_lab(images: np.ndarray, masks: RegionMasks) -> np.ndarray:
    """(N, 4, 4): per region CIELAB mean (3) and L* standard deviation, regions in REGIONS order."""
    out = np.zeros((len(images), len(REGIONS), 4))
    for k, name in enumerate(REGIONS):
        m = masks.masks[name]
        if not m.any():
            continue
        lab = linear_rgb_to_lab(images[:, m])  # (N, M, 3)
        out[:, k, :3] = lab.mean(1)
        out[:, k, 3] = lab[..., 0].std(1)
    return out


def _band_energies(lstar: np.ndarray, inside: np.ndarray, levels: int = 4) -> np.ndarray:
    """(N, levels) log10 mean squared Laplacian band of L* images (N, H, W) inside the islands."""
    from scipy import ndimage

    out = []
    x = lstar
    m = inside.astype(np.float64)
    for _ in range(levels):
        low = ndimage.gaussian_filter(x, sigma=(0, 1.0, 1.0), mode="nearest")
        band = x - low
        e = (band ** 2 * m).sum((1, 2)) / max(m.sum(), 1)
        out.append(np.log10(e + 1e-6))
        x = low[:, ::2, ::2]
        m = m[::2, ::2]
    return np.stack(out, 1)


def atlas_features(images: np.ndarray, masks: RegionMasks) -> np.ndarray:
    """(N, 116) features of atlases (N, H, 2H, 3) linear RGB (see the module docstring)."""
    images = np.asarray(images, dtype=np.float32)
    n, h, w, _ = images.shape
    masks = _resize_masks(masks, h)
    gh, gw = GRID
    lab = linear_rgb_to_lab(images.reshape(-1, 3)).reshape(n, h, w, 3)
    cells = lab[:, : h - h % gh, : w - w % gw].reshape(n, gh, h // gh, gw, w // gw, 3).mean((2, 4)).reshape(n, -1)
    regions = region_lab(images, masks).reshape(n, -1)
    bands = 10.0 * _band_energies(lab[..., 0].astype(np.float64), masks.inside)
    return np.concatenate([cells, regions, bands], 1)


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to feature sets a (N, D) and b (M, D)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    mu_a, mu_b = a.mean(0), b.mean(0)
    ca = np.atleast_2d(np.cov(a, rowvar=False))
    cb = np.atleast_2d(np.cov(b, rowvar=False))
    with np.errstate(all="ignore"):
        covmean = linalg.sqrtm(ca @ cb)
    if isinstance(covmean, tuple):  # older SciPy
        covmean = covmean[0]
    if not np.isfinite(covmean).all():
        eps = np.eye(len(ca)) * 1e-6
        covmean = linalg.sqrtm((ca + eps) @ (cb + eps))
    covmean = np.real(covmean)
    return float(((mu_a - mu_b) ** 2).sum() + np.trace(ca + cb - 2 * covmean))


def tone_angles(images: np.ndarray, masks: RegionMasks) -> np.ndarray:
    """(N,) ITA in degrees of each map's cheek mean colour."""
    lab = region_lab(images, masks)[:, REGIONS.index("cheeks"), :3]
    return ita_degrees(lab)


def tone_report(train_ita: np.ndarray, gen_ita: np.ndarray) -> dict:
    ht, _ = np.histogram(train_ita, ITA_BINS)
    hg, _ = np.histogram(gen_ita, ITA_BINS)
    occupied = ht >= max(1, 0.01 * len(train_ita))
    coverage = float((hg[occupied] > 0).mean()) if occupied.any() else float("nan")
    return {"bins_deg": ITA_BINS.tolist(), "train_hist": ht.tolist(), "generated_hist": hg.tolist(),
            "coverage": coverage, "train_range_deg": [float(train_ita.min()), float(train_ita.max())],
            "generated_range_deg": [float(gen_ita.min()), float(gen_ita.max())]}


def nearest_distances(query: np.ndarray, train: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(Q,) distance of each query feature to its nearest training feature, standardized by ``scale`` (D,)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(train / scale).query(query / scale, k=1)
    return d


def _quantiles(x: np.ndarray) -> dict:
    q = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95])
    return dict(zip(("p5", "p25", "median", "p75", "p95"), (float(v) for v in q)))


def memorization_report(gen_f: np.ndarray, held_f: np.ndarray, train_f: np.ndarray) -> dict:
    scale = train_f.std(0) + 1e-6
    dg = nearest_distances(gen_f, train_f, scale)
    dh = nearest_distances(held_f, train_f, scale)
    return {"generated": _quantiles(dg), "heldout": _quantiles(dh),
            "median_ratio": float(np.median(dg) / max(np.median(dh), 1e-12))}


# --------------------------------------------------------------------------------------------
# Upscaler


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two sRGB-encoded float images in [0, 1], measured on 8-bit values."""
    a8 = np.round(np.clip(a, 0, 1) * 255.0)
    b8 = np.round(np.clip(b, 0, 1) * 255.0)
    mse = float(((a8 - b8) ** 2).mean())
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def high_frequency_energy(x: np.ndarray, scale: int) -> float:
    """Mean squared x - G_sigma(x), sigma = scale / 2 px, of an (H, W, 3) sRGB-encoded image."""
    from scipy import ndimage

    low = ndimage.gaussian_filter(np.asarray(x, np.float64), sigma=(scale / 2, scale / 2, 0), mode="nearest")
    return float(((x - low) ** 2).mean())


def upscaler_report(net, hr_images_srgb: list[np.ndarray]) -> dict:
    """hr_images_srgb: full-size (H, W, 3) sRGB-encoded float maps in [0, 1]."""
    import torch

    from .upscaler import atlas_downscale, bicubic_up, upscale_tiled

    s = net.cfg.scale
    rows = []
    for hr in hr_images_srgb:
        t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1), dtype=np.float32))[None]
        low = atlas_downscale(t, s)
        sr = upscale_tiled(net.eval(), low).clamp(0, 1)[0].permute(1, 2, 0).numpy()
        bi = bicubic_up(low, s).clamp(0, 1)[0].permute(1, 2, 0).numpy()
        e_hr = high_frequency_energy(hr, s)
        rows.append((psnr(sr, hr), psnr(bi, hr), high_frequency_energy(sr, s) / e_hr,
                     high_frequency_energy(bi, s) / e_hr))
    r = np.array(rows)
    return {"maps": len(rows), "psnr_model_db": float(r[:, 0].mean()), "psnr_bicubic_db": float(r[:, 1].mean()),
            "psnr_gain_db": float((r[:, 0] - r[:, 1]).mean()), "hf_ratio_model": float(r[:, 2].mean()),
            "hf_ratio_bicubic": float(r[:, 3].mean())}


# --------------------------------------------------------------------------------------------
# Seams


@functools.lru_cache(maxsize=4)
def _neighbour_pairs(template: Template, tile_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the texels whose right-hand neighbour shows the same island nearby on
    the surface (both inside, within 2 texel footprints). Kept per (template, size)."""
    tm = atlas_mod.texel_map(template, tile_px, 0)
    h, w = tm.shape
    pos = np.full((h * w, 3), np.nan, np.float32)
    foot = np.full(h * w, np.nan, np.float32)
    pos[tm.index[tm.inside]] = tm.positions[tm.inside]
    foot[tm.index[tm.inside]] = tm.texel_mm[tm.inside]
    pos, foot = pos.reshape(h, w, 3), foot.reshape(h, w)
    d = np.linalg.norm(pos[:, 1:] - pos[:, :-1], axis=-1)
    ok = np.isfinite(d) & (d < 2.0 * np.fmax(foot[:, 1:], foot[:, :-1]))
    rows, cols = np.nonzero(ok)
    return rows, cols


def seam_report(template: Template, images: np.ndarray) -> dict:
    """Mean seam jump over mean neighbour jump, for atlases (N, H, 2H, 3) linear RGB."""
    uv_a, uv_b = atlas_mod.seam_pairs(template)
    rows, cols = _neighbour_pairs(template, images.shape[1])
    seam, inner = [], []
    for img in images:
        enc = linear_to_srgb(np.asarray(img, np.float64)) * 255.0
        seam.append(np.abs(atlas_mod.sample_bilinear(enc, uv_a) - atlas_mod.sample_bilinear(enc, uv_b)).mean())
        inner.append(np.abs(enc[rows, cols + 1] - enc[rows, cols]).mean())
    seam, inner = float(np.mean(seam)), float(np.mean(inner))
    return {"seam_jump": seam, "neighbour_jump": inner, "ratio": seam / max(inner, 1e-12),
            "seam_points": int(len(uv_a)), "maps": int(len(images))}


def upscaled_samples(G, up, template: Template, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(as shipped, network output): ``count`` upscaled maps, linear RGB, with and without the
    seam blending that sampling applies last (atlas.blend_seams)."""
    from .atlas import blend_seams
    from .sample import sample_encoded
    from .skin import srgb_to_linear

    raw = sample_encoded(G, count, seed, upscaler=up)
    blended = np.stack([np.clip(blend_seams(x, template), 0.0, 1.0) for x in raw])
    return srgb_to_linear(blended).astype(np.float32), srgb_to_linear(raw).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The report


def texture_report(template: Template, generated: np.ndarray, train: np.ndarray, heldout: np.ndarray, *,
                   generated_full: np.ndarray | None = None, upscaler=None,
                   heldout_full_srgb: list[np.ndarray] | None = None, seed: int = 0) -> dict:
    """All measures of docs/textures.md.

    generated, train, heldout: (N, H, 2H, 3) linear RGB at the GAN's resolution;
    generated_full: the generated maps after upscaling (for the seam measure; default
    ``generated``); heldout_full_srgb: full-size held-out maps for the upscaler measure.
    """
    masks = region_masks(template, generated.shape[1])
    fg, ft, fh = (atlas_features(x, masks) for x in (generated, train, heldout))
    rng = np.random.default_rng(seed)
    pick = rng.permutation(len(ft))[: min(len(ft), len(fg))]
    rg, rt, rh = (region_lab(x, masks)[:, :, :3].reshape(len(x), -1) for x in (generated, train, heldout))
    report = {
        "counts": {"generated": len(generated), "train": len(train), "heldout": len(heldout)},
        "fid_features": {"generated_vs_heldout": frechet_distance(fg, fh),
                         "floor_train_vs_heldout": frechet_distance(ft[pick], fh)},
        "fid_region_lab": {"generated_vs_heldout": frechet_distance(rg, rh),
                           "floor_train_vs_heldout": frechet_distance(rt[pick], rh)},
        "tones": tone_report(tone_angles(train, masks), tone_angles(generated, masks)),
        "nearest_train": memorization_report(fg, fh, ft),
        "seams": seam_report(template, generated if generated_full is None else generated_full),
    }
    if upscaler is not None and heldout_full_srgb:
        report["upscaler"] = upscaler_report(upscaler, heldout_full_srgb)
    return report
