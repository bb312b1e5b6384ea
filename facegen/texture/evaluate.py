"""Quality measures of generated and upscaled albedo atlases (docs/textures.md, "Metrics").

All functions take atlases as (N, H, 2H, 3) float32 *linear* RGB in [0, 1] unless noted.

* **Feature space** (:func:`atlas_features`, no learned network, nothing downloaded): per map
  (a) CIELAB means on a 4 x 8 grid of cells over the atlas (96 values), (b) CIELAB mean
  and L* standard deviation of each region (forehead, cheeks, lips, scalp: 16 values),
  (c) log10 of the mean squared Laplacian-pyramid band of L* inside the islands, 4 octaves
  from the finest (4 values, times 10 so one decade weighs 10 L* units). 116 dimensions.
* **Fréchet distance** between two sets of features: ||mu_a - mu_b||^2 +
  tr(C_a + C_b - 2 (C_a C_b)^(1/2)). Reported for generated vs held-out maps beside the
  floor: subsets of the training maps, of the generated set's size, vs the same held-out maps,
  drawn ``floor_draws`` times (:func:`floor_subsets`); the floor is their median, with their 5th
  and 95th percentiles and the share of draws scoring below the generated set
  (``generated_percentile``: about 0.5 for maps of the training distribution). One draw is not a
  floor: at 48 maps the tone (one number copied into some 40 L* dimensions) makes the mean
  term ||mu_a - mu_b||^2 swing by 10x between draws of the same maps (p5 101, p95 1174 on
  data/albedo300 against data/albedo-held100). ``mean_term`` gives that term alone.
* **Region colour Fréchet distance**: the same on the 12-d vector of region CIELAB means.
* **Tones**: the individual typology angle (ITA) of each map's cheek mean colour; histograms
  in 10-degree bins from -90 to 90; coverage = share of the bins holding at least 1 % of the
  training maps in which generated maps also fall.
* **Nearest-training distances**: Euclidean distances in the feature space, standardized by
  the training features' per-dimension standard deviation, from each generated and each
  held-out map to its nearest training map; memorization shows as generated maps sitting
  closer than held-out ones (ratio of medians generated / held-out < 1).
* **Upscaler**: held-out full-size maps are shrunk by the scale as GAN training data is
  (box filter in linear light), then upscaled by the network (plus its synthesized detail when
  it has a detail synthesizer, texture/detail.py) and by bicubic interpolation.
  PSNR on 8-bit sRGB values (peak 255), and the high-frequency energy ratio: mean squared
  value of x - G_sigma(x) with sigma = scale / 2 output pixels (detail the low-resolution
  map cannot hold), output over real.
* **Full resolution** (:func:`full_res_features`, :func:`full_res_report`): per region (face,
  lips, eyes, scalp, neck) 13-number descriptors of CIELAB high-pass (x - G_4px(x)) 64 x 64
  patches at fixed places (energy, radial spectrum, chroma, skewness, kurtosis, anisotropy,
  pits), their Fréchet distance and KID (cubic-kernel MMD) against the held-out maps', and the
  mean squared high-pass L* per region as a ratio to the held-out maps'; each beside the
  real-real floor (as many training maps). KID of the atlas features too (:func:`atlas_kid`).
* **Gamut** (:func:`facegen.texture.skinparams.gamut_report`): share of cheek and forehead
  texels farther than ΔE 6 from every colour of the spectral skin model.
* **Seams**: mean absolute sRGB difference (0-255, averaged over channels) between the two
  sides of every UV seam (both UVs of the same surface point, bilinear), over the mean absolute
  difference between horizontally neighbouring texels inside an island (both centres in an
  island and within 2 texel footprints on the surface). Want <= 1.5.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np
from scipy import linalg

from . import atlas as atlas_mod
from .masks import (  # noqa: F401 (RegionMasks re-exported)
    FULL_REGIONS,
    RegionMasks,
    check_mask_size,
    full_region_masks,
    region_masks,
    window_cover,
)
from .pixels import high_frequency_energy  # noqa: F401 (re-exported)
from .skin import ita_degrees, linear_rgb_to_lab, linear_to_srgb

if TYPE_CHECKING:
    from ..template import Template

REGIONS = ("forehead", "cheeks", "lips", "scalp")
GRID = (4, 8)
ITA_BINS = np.arange(-90.0, 91.0, 10.0)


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
    masks = check_mask_size(masks, h)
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


FLOOR_DRAWS = 128


def floor_subsets(n_train: int, n: int, draws: int = FLOOR_DRAWS, seed: int = 0) -> list[np.ndarray]:
    """Index sets of the real-real floor: ``draws`` random subsets of ``n`` of ``n_train`` training
    maps (the first is the single subset earlier reports used), or all of them, once, when ``n``
    reaches ``n_train``. The same sets serve every measure of one report."""
    n = min(int(n), int(n_train))
    if n >= n_train:
        return [np.arange(n_train)]
    rng = np.random.default_rng(seed)
    return [np.sort(rng.permutation(n_train)[:n]) for _ in range(max(1, int(draws)))]


def mean_term(a: np.ndarray, b: np.ndarray) -> float:
    """||mu_a - mu_b||^2, the Fréchet distance's mean term."""
    return float(((np.asarray(a, np.float64).mean(0) - np.asarray(b, np.float64).mean(0)) ** 2).sum())


def _against_floor(generated: float, floors) -> dict:
    v = np.asarray(floors, np.float64)
    return {"generated_vs_heldout": float(generated), "floor_train_vs_heldout": float(np.median(v)),
            "floor_p5": float(np.percentile(v, 5)), "floor_p95": float(np.percentile(v, 95)),
            "floor_draws": int(len(v)),
            "generated_percentile": float((v < generated).mean() + 0.5 * (v == generated).mean())}


def frechet_report(gen_f: np.ndarray, train_f: np.ndarray, held_f: np.ndarray,
                   subsets: list[np.ndarray] | None = None) -> dict:
    """Fréchet distance of generated vs held-out features beside the floor: training subsets
    (``subsets``, default :func:`floor_subsets` of the generated set's size) vs the same held-out
    features, as the median, p5 and p95 over the draws; the mean term of each (median for the floor)."""
    if subsets is None:
        subsets = floor_subsets(len(train_f), len(gen_f))
    out = _against_floor(frechet_distance(gen_f, held_f), [frechet_distance(train_f[p], held_f) for p in subsets])
    out["floor_n"] = int(len(subsets[0]))
    out["mean_term"] = {"generated": mean_term(gen_f, held_f),
                        "floor": float(np.median([mean_term(train_f[p], held_f) for p in subsets]))}
    return out


def tone_angles(images: np.ndarray, masks: RegionMasks) -> np.ndarray:
    """(N,) ITA in degrees of each map's cheek mean colour."""
    lab = region_lab(images, masks)[:, REGIONS.index("cheeks"), :3]
    return ita_degrees(lab)


def tone_report(train_ita: np.ndarray, gen_ita: np.ndarray, held_ita: np.ndarray | None = None) -> dict:
    ht, _ = np.histogram(train_ita, ITA_BINS)
    hg, _ = np.histogram(gen_ita, ITA_BINS)
    occupied = ht >= max(1, 0.01 * len(train_ita))
    coverage = float((hg[occupied] > 0).mean()) if occupied.any() else float("nan")
    out = {"bins_deg": ITA_BINS.tolist(), "train_hist": ht.tolist(), "generated_hist": hg.tolist(),
           "coverage": coverage, "train_range_deg": [float(train_ita.min()), float(train_ita.max())],
           "generated_range_deg": [float(gen_ita.min()), float(gen_ita.max())],
           "train_mean_deg": float(np.mean(train_ita)), "generated_mean_deg": float(np.mean(gen_ita))}
    if held_ita is not None:
        out["heldout_mean_deg"] = float(np.mean(held_ita))
    return out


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


def upscaler_report(net, hr_images_srgb: list[np.ndarray], template: Template | None = None) -> dict:
    """hr_images_srgb: full-size (H, W, 3) sRGB-encoded float maps in [0, 1]. With ``template``, a
    detail synthesizer gets each map's hair opacity fitted from the shrunk map (at 64 px tiles,
    as a skin-parameter generator gives it), else its training mean. The input is what the stage
    is made for: the map shrunk x scale, or for a detail model with source_scale k the map
    shrunk k times further and brought back bilinearly (detail.source_input); bicubic starts
    from the same input."""
    import torch

    from .detail import source_input
    from .upscaler import bicubic_up, upscale_tiled

    s = net.cfg.scale
    detail = getattr(net, "detail", None)
    k = detail.cfg.source_scale if detail is not None else 1
    rows = []
    for j, hr in enumerate(hr_images_srgb):
        t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1), dtype=np.float32))[None]
        low = source_input(t, s, k)
        with torch.no_grad():
            sr = net.upscale(low) if hasattr(net, "upscale") else upscale_tiled(net.eval(), low)
            sr = sr.clamp(0, 1)[0].permute(1, 2, 0).numpy()
        if getattr(net, "detail", None) is not None:  # the whole x8 stage: prediction + synthesized detail
            hair = None
            if template is not None:
                from .pixels import downsample_atlas
                from .skin import srgb_to_linear
                from .skinparams import fit_params

                lin = srgb_to_linear(np.asarray(hr, np.float64)).astype(np.float32)
                hair = (fit_params(downsample_atlas(lin, max(16, hr.shape[0] // 16)), template)[2] + 1) * 0.5
            sr = net.detail.synthesize(sr, 0, j, hair)
        bi = bicubic_up(low, s).clamp(0, 1)[0].permute(1, 2, 0).numpy()
        e_hr = high_frequency_energy(hr, s)
        rows.append((psnr(sr, hr), psnr(bi, hr), high_frequency_energy(sr, s) / e_hr,
                     high_frequency_energy(bi, s) / e_hr))
    r = np.array(rows)
    return {"maps": len(rows), "source_scale": k, "psnr_model_db": float(r[:, 0].mean()), "psnr_bicubic_db": float(r[:, 1].mean()),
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


def shipped_samples(G, up, template: Template, count: int, seed: int, px: int, keep_full: int = 16):
    """Every map as ``facegen`` ships it (the x8 stage, seams blended, 8-bit sRGB), one at a time.

    Returns (low, full, raw): all ``count`` maps shrunk to ``px`` tiles as the sets' stacks are
    (albedoset.stack_item, then decoded as the stacks are), so the atlas measures see the shipped
    maps and not the generator's own output before the x8 stage; the first ``keep_full`` at full
    size, linear RGB, and the same before seam blending. Memory stays at ``keep_full`` full maps.
    """
    from .albedoset import stack_item
    from .atlas import blend_seams
    from .pixels import from_srgb8, to_srgb8
    from .sample import sample_encoded
    from .skin import srgb_to_linear

    low, full, raw = [], [], []
    for i in range(count):
        enc = sample_encoded(G, 1, seed, start=i, upscaler=up)[0]
        shipped = from_srgb8(to_srgb8(srgb_to_linear(np.clip(blend_seams(enc, template), 0.0, 1.0))))
        low.append(from_srgb8(stack_item(shipped, px)))
        if i < keep_full:
            full.append(shipped)
            raw.append(srgb_to_linear(enc).astype(np.float32))
    return np.stack(low), full, raw


# --------------------------------------------------------------------------------------------
# The report


def texture_report(template: Template, generated: np.ndarray, train: np.ndarray, heldout: np.ndarray, *,
                   generated_full: np.ndarray | None = None, upscaler=None,
                   heldout_full_srgb: list[np.ndarray] | None = None, seed: int = 0,
                   floor_draws: int = FLOOR_DRAWS) -> dict:
    """All measures of docs/textures.md.

    generated, train, heldout: (N, H, 2H, 3) linear RGB at the GAN's resolution, each through
    the same path (8-bit sRGB at that resolution, decoded by from_srgb8: the sets' stacks are);
    generated_full: the generated maps after upscaling (for the seam measure; default
    ``generated``); heldout_full_srgb: full-size held-out maps for the upscaler measure.
    The floors are ``floor_draws`` training subsets of the generated set's size
    (:func:`floor_subsets`), the same for every measure.
    """
    masks = region_masks(template, generated.shape[1])
    fg, ft, fh = (atlas_features(x, masks) for x in (generated, train, heldout))
    subsets = floor_subsets(len(ft), len(fg), floor_draws, seed)
    rg, rt, rh = (region_lab(x, masks)[:, :, :3].reshape(len(x), -1) for x in (generated, train, heldout))
    report = {
        "counts": {"generated": len(generated), "train": len(train), "heldout": len(heldout)},
        "fid_features": frechet_report(fg, ft, fh, subsets),
        "fid_region_lab": frechet_report(rg, rt, rh, subsets),
        "kid_features": atlas_kid(fg, fh, ft, subsets),
        "tones": tone_report(tone_angles(train, masks), tone_angles(generated, masks), tone_angles(heldout, masks)),
        "nearest_train": memorization_report(fg, fh, ft),
        "seams": seam_report(template, generated if generated_full is None else generated_full),
    }
    if upscaler is not None and heldout_full_srgb:
        report["upscaler"] = upscaler_report(upscaler, heldout_full_srgb, template)
    return report


# --------------------------------------------------------------------------------------------
# Full resolution: high-pass patches and high-frequency energy per region (issue 20)

PATCH = 64
HP_SIGMA = 4.0  # px at 1024 per tile: the detail a x8 stage adds (scale / 2, as the upscaler measure)


@functools.lru_cache(maxsize=2)
def patch_corners(template: Template, tile_px: int, patch: int = PATCH, per_region: int = 12) -> dict:
    """Top-left corners (K, 2) of up to ``per_region`` patches per region, the same in every map:
    on a stride-patch/2 grid, patches at least 70 % inside the region, spread evenly over them."""
    masks = full_region_masks(template, tile_px)
    out = {}
    for name, m in masks.items():
        r, q, share = window_cover(m, patch)
        ok = np.flatnonzero(share >= 0.7)
        if len(ok) == 0:  # small regions at low resolution: the best-covered patches
            ok = np.argsort(-share)[:per_region]
        pick = ok[np.linspace(0, len(ok) - 1, min(per_region, len(ok))).astype(np.int64)]
        out[name] = np.stack([r[pick], q[pick]], 1)
    return out


def _high_pass_lab(image: np.ndarray, sigma: float) -> np.ndarray:
    """(H, W, 3) CIELAB high-pass (x - G_sigma(x)) of a linear-RGB atlas."""
    from scipy import ndimage

    lab = linear_rgb_to_lab(np.asarray(image, np.float32).reshape(-1, 3)).reshape(image.shape).astype(np.float32)
    return lab - ndimage.gaussian_filter(lab, sigma=(sigma, sigma, 0), mode="nearest")


_BANDS = np.array([2.0, 4.0, 8.0, 16.0, 32.0])  # cycles per patch, band edges (log-spaced)


def patch_descriptor(hp: np.ndarray) -> np.ndarray:
    """13 numbers for a high-pass CIELAB patch (P, P, 3): log energy of L*; L* power in 4
    radial bands; log std of a*, b*; skewness and kurtosis of L*; gradient anisotropy
    (horizontal vs vertical, diagonal); the share of dark outliers (pits: L* < -3 std)."""
    p = hp.shape[0]
    lum = hp[..., 0].astype(np.float64)
    e = lum.var() + 1e-6
    win = np.hanning(p)[:, None] * np.hanning(p)[None]
    spec = np.abs(np.fft.fft2((lum - lum.mean()) * win)) ** 2
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(p) * p, np.fft.fftfreq(p) * p, indexing="ij"))
    bands = [np.log10(spec[(f >= a) & (f < b)].mean() / spec.mean() + 1e-9) for a, b in zip(_BANDS[:-1], _BANDS[1:])]
    z = (lum - lum.mean()) / np.sqrt(e)
    gx, gy = np.diff(lum, axis=1)[:-1], np.diff(lum, axis=0)[:, :-1]
    ex, ey = (gx ** 2).mean(), (gy ** 2).mean()
    d1, d2 = ((gx + gy) ** 2).mean(), ((gx - gy) ** 2).mean()
    return np.array([np.log10(e), *bands, 0.5 * np.log10(hp[..., 1].var() + 1e-6), 0.5 * np.log10(hp[..., 2].var() + 1e-6),
                     (z ** 3).mean(), np.log10((z ** 4).mean()), (ex - ey) / (ex + ey + 1e-9),
                     (d1 - d2) / (d1 + d2 + 1e-9), (z < -3).mean() * 100])


def full_res_features(images, template: Template, sigma: float = HP_SIGMA) -> dict:
    """Per-region patch descriptors and high-frequency energies of full-size atlases (iterable of
    (H, 2H, 3) linear RGB): {"patches": {region: (N * K, 13)}, "hf": {region: (N,)} mean squared
    high-pass L* in the region}."""
    patches = {r: [] for r in FULL_REGIONS}
    hf = {r: [] for r in FULL_REGIONS}
    masks = corners = None
    for img in images:
        if masks is None:
            masks = full_region_masks(template, img.shape[0])
            corners = patch_corners(template, img.shape[0])
        hp = _high_pass_lab(img, sigma)
        for r in FULL_REGIONS:
            hf[r].append(float((hp[..., 0][masks[r]] ** 2).mean()))
            patches[r] += [patch_descriptor(hp[a: a + PATCH, b: b + PATCH]) for a, b in corners[r]]
    return {"patches": {r: np.array(v) for r, v in patches.items()}, "hf": {r: np.array(v) for r, v in hf.items()}}


def kid(a: np.ndarray, b: np.ndarray) -> float:
    """Kernel inception distance (unbiased MMD², cubic polynomial kernel (x.y / d + 1)^3) of two
    feature sets (N, D), (M, D), in whatever feature space they are given."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = a.shape[1]
    kaa, kbb, kab = ((a @ a.T) / d + 1) ** 3, ((b @ b.T) / d + 1) ** 3, ((a @ b.T) / d + 1) ** 3
    n, m = len(a), len(b)
    return float((kaa.sum() - np.trace(kaa)) / (n * (n - 1)) + (kbb.sum() - np.trace(kbb)) / (m * (m - 1))
                 - 2 * kab.mean())


def _standardize(ref: np.ndarray, *xs):
    mu, sd = ref.mean(0), ref.std(0) + 1e-6
    return [(x - mu) / sd for x in xs]


def full_res_report(gen: dict, train: dict, held: dict) -> dict:
    """Patch Fréchet / KID per region and HF energy ratios per region, with the real-real floor
    (training maps vs held-out), from :func:`full_res_features` of each set. Descriptors are
    standardized by the held-out maps' statistics (so every dimension weighs alike)."""
    out = {"patch_frechet": {}, "patch_kid": {}, "hf_ratio": {}, "hf_ratio_floor": {}}
    for r in FULL_REGIONS:
        h, g, t = held["patches"][r], gen["patches"][r], train["patches"][r]
        hs, gs, ts = _standardize(h, h, g, t)
        out["patch_frechet"][r] = {"generated": frechet_distance(gs, hs), "floor": frechet_distance(ts, hs)}
        out["patch_kid"][r] = {"generated": kid(gs, hs), "floor": kid(ts, hs)}
        e_h = float(held["hf"][r].mean())
        out["hf_ratio"][r] = float(gen["hf"][r].mean()) / e_h
        out["hf_ratio_floor"][r] = float(train["hf"][r].mean()) / e_h
    out["patches_per_region"] = {r: int(len(gen["patches"][r])) for r in FULL_REGIONS}
    return out


def atlas_kid(gen_f: np.ndarray, held_f: np.ndarray, train_f: np.ndarray,
              subsets: list[np.ndarray] | None = None) -> dict:
    """KID of the 116-d atlas features (standardized by the held-out maps'), generated and floor:
    all of ``train_f`` once, or the median (p5, p95) over the training subsets ``subsets``."""
    hs, gs, ts = _standardize(held_f, held_f, gen_f, train_f)
    if subsets is None:
        subsets = [np.arange(len(ts))]
    return _against_floor(kid(gs, hs), [kid(ts[p], hs) for p in subsets])
