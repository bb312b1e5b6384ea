"""Skin-parameter maps (texture/skinparams.py): fitting recovers known parameters, decoding stays
in the skin gamut, and the parameter generator trains, samples and decodes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from facegen.core.errors import BadInputError
from facegen.texture import skinparams as sp
from facegen.texture.evaluate import region_masks
from facegen.texture.gan import GanConfig, Generator
from facegen.texture.procedural import make_albedo
from facegen.texture.skin import skin_rgb

sys.path.insert(0, str(Path(__file__).parent))

PX = 32


def known_params(template, px=PX, hair_cand=30, e=0.75, seed=0):
    """A parameter map with smooth melanin / hemoglobin fields, hair on the scalp only, no residual."""
    rng = np.random.default_rng(seed)
    h, w = px, 2 * px
    yy, xx = np.mgrid[0:h, 0:w] / px
    phys = np.zeros((sp.N_CHANNELS, h, w))
    phys[0] = np.log(0.02) + 0.3 * np.sin(3 * xx + rng.random()) * np.cos(2 * yy)
    phys[1] = np.log(0.04) + 0.4 * np.cos(4 * yy + rng.random())
    scalp = region_masks(template, px).masks["scalp"]
    phys[2] = np.where(scalp, 0.85, 0.0)
    phys[6] = e
    phys[7:10] = sp._hair_candidates()[hair_cand][:, None, None]
    return sp.normalize(phys), scalp


def test_fitting_recovers_a_map_made_from_known_parameters(template):
    truth, scalp = known_params(template)
    inside = region_masks(template, PX).inside
    image = sp.decode_numpy(truth, inside)
    fit = sp.fit_params(image, template)
    back = sp.decode_numpy(fit, inside)
    assert np.abs(back - image).max() < 1e-5  # colour exact (the residual closes the gap)
    t, f = sp.denormalize(truth), sp.denormalize(fit)
    skin = inside & ~scalp
    assert abs(f[6, 0, 0] - t[6, 0, 0]) < 0.11  # the pigment blend: one table level
    # the hair colour (pigments can trade off against each other; the colour cannot)
    assert np.abs(sp.hair_colour(*f[7:10, 0, 0]) - sp.hair_colour(*t[7:10, 0, 0])).max() < 0.01
    assert np.median(np.abs(f[0][skin] - t[0][skin])) < 0.1  # ln melanin, one table step is 0.13
    assert np.median(np.abs(f[1][skin] - t[1][skin])) < 0.12  # ln hemoglobin
    assert np.abs(f[2][skin]).mean() < 0.03  # no hair on the skin
    assert np.abs(f[2][scalp] - 0.85).mean() < 0.1  # and the hair's opacity on the scalp
    assert (np.abs(fit[3:6][:, skin]) ** 3).mean() * sp.RESIDUAL < 0.01  # small residual


def test_fitting_a_procedural_map_keeps_it_in_gamut_with_a_small_residual(template):
    img = make_albedo(template, 3, 7, tile_px=PX)
    fit = sp.fit_params(img, template)
    masks = region_masks(template, PX)
    assert np.abs(sp.decode_numpy(fit, masks.inside) - img).max() < 1e-4
    skin = masks.masks["cheeks"] | masks.masks["forehead"]
    assert (np.abs(fit[3:6]) ** 3 * sp.RESIDUAL).max(0)[skin].mean() < 0.02
    assert sp.gamut_report(img[None], template)["out_of_gamut_share"] < 0.01


def test_decoded_maps_never_leave_the_gamut_whatever_the_generator_says(template):
    x = torch.randn(4, sp.N_CHANNELS, PX, 2 * PX) * 5  # far outside [-1, 1]: clamped
    x[:, 3:6] = 0  # no residual: every texel is model skin, or model skin under model hair
    x[:, 2] = -1   # no hair
    rgb = sp.decode(x).permute(0, 2, 3, 1).numpy()
    assert rgb.min() >= 0 and rgb.max() <= 1
    report = sp.gamut_report(rgb, template)
    assert report["out_of_gamut_share"] == 0.0 and report["median_delta_e"] < 1.5


def test_gamut_check_flags_colours_no_skin_has(template):
    green = np.tile(np.float32([0.1, 0.35, 0.1]), (1, PX, 2 * PX, 1))
    grey_green = np.tile(np.float32([0.22, 0.28, 0.2]), (1, PX, 2 * PX, 1))
    assert sp.gamut_report(green, template)["out_of_gamut_share"] == 1.0
    assert sp.gamut_report(grey_green, template)["out_of_gamut_share"] == 1.0
    near_grey = np.tile(np.float32([0.3, 0.33, 0.28]), (1, PX, 2 * PX, 1))  # not skin, though grey hair comes close
    assert sp.gamut_report(near_grey, template)["skin_only_out_of_gamut_share"] == 1.0
    skin = np.tile(skin_rgb(0.05, 0.04).astype(np.float32), (1, PX, 2 * PX, 1))
    assert sp.gamut_report(skin, template)["out_of_gamut_share"] == 0.0
    assert sp.skin_gamut_distance(skin_rgb(np.array([0.01, 0.3]), 0.02)).max() < 1.5


def test_decode_refuses_wrong_channels():
    with pytest.raises(BadInputError) as e:
        sp.decode(torch.zeros(1, 3, 4, 8))
    assert e.value.key == "params"
    with pytest.raises(BadInputError) as e:
        GanConfig(output="skin-params", channels=3)
    assert e.value.key == "channels"


def test_parameter_generator_decodes_to_colour_at_its_scale():
    cfg = GanConfig(height=16, width=32, z_dim=8, w_dim=8, mapping_layers=1, channel_base=64, channel_max=8,
                    output="skin-params", channels=10, decode_scale=2, mean_base=True)
    G = Generator(cfg).eval()
    with torch.no_grad():
        out = G.decode(G(torch.randn(2, 8)))
    assert out.shape == (2, 3, 32, 64) and out.min() >= -1 and out.max() <= 1


def test_full_resolution_measures_floor_is_zero_and_flat_maps_are_far(template):
    from facegen.texture import evaluate as ev

    real = [make_albedo(template, 0, i, tile_px=256) for i in range(3)]
    other = [make_albedo(template, 1, i, tile_px=256) for i in range(3)]
    flat = [np.full_like(real[0], 0.4) + 0.001 * np.random.default_rng(i).standard_normal(real[0].shape).astype(np.float32)
            for i in range(3)]
    fr, fo, ff = (ev.full_res_features(x, template) for x in (real, other, flat))
    same = ev.full_res_report(fr, fr, fr)
    assert all(abs(v["floor"]) < 1e-6 for v in same["patch_frechet"].values())
    rep = ev.full_res_report(ff, fo, fr)
    for r in ev.FULL_REGIONS:
        assert rep["patch_frechet"][r]["generated"] > 5 * rep["patch_frechet"][r]["floor"]
        assert rep["hf_ratio"][r] < 0.1 and 0.3 < rep["hf_ratio_floor"][r] < 3
    assert ev.kid(np.ones((4, 3)), np.ones((5, 3))) == pytest.approx(0.0, abs=1e-9)


def test_parameter_gan_trains_resumes_and_samples(template, tmp_path):
    from facegen.texture.albedoset import write_albedo_set
    from facegen.texture.sample import load_texture_gan, sample_encoded
    from facegen.texture.train_gan import GanTrainConfig, train_texture_gan

    data = tmp_path / "set"
    write_albedo_set(template, 3, 0, data, tile_px=32, train_px=32)
    arch = GanConfig(height=16, width=32, z_dim=8, w_dim=8, mapping_layers=1, channel_base=64, channel_max=8,
                     output="skin-params", channels=10, decode_scale=2, mean_base=True)
    cfg = GanTrainConfig(batch_size=2, kimg=0.004, checkpoint_minutes=0, sample_minutes=0)
    train_texture_gan(data, tmp_path / "run", arch, cfg, template=template, progress=False)
    assert (data / "skinparams_16.npy").exists()
    r = train_texture_gan(data, tmp_path / "run", arch, dataclasses_replace(cfg, kimg=0.008), resume=True,
                          template=template, progress=False)
    assert r["kimg"] == 0.008
    G = load_texture_gan(tmp_path / "run")
    assert G.cfg.output == "skin-params" and G.inside.sum() > 0
    # the training maps' parameter range is recorded and kept across the resume
    assert G.cfg.param_range is not None and len(G.cfg.param_range.lo) == 10
    x = sample_encoded(G, 2, 0)
    assert x.shape == (2, 32, 64, 3)
    with pytest.raises(BadInputError) as e:
        train_texture_gan(data, tmp_path / "run2", arch, cfg, progress=False)
    assert e.value.key == "template"


def dataclasses_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def test_residual_bound_limits_casts_to_what_the_training_maps_needed(template):
    fits = np.stack([sp.fit_params(make_albedo(template, 0, i, tile_px=PX), template) for i in range(3)])
    bound = sp.residual_bound(fits)
    assert bound.shape == (PX, 2 * PX) and (bound <= sp.RESIDUAL + 1e-6).all() and bound.min() > 0
    wild = fits[:1].copy()
    wild[:, 3:6] = 1.0  # the largest residual a generator can emit
    t = torch.from_numpy
    none = wild.copy()
    none[:, 3:6] = 0.0
    free = sp.decode(t(wild)) - sp.decode(t(none))
    held = sp.decode(t(wild), bound=t(bound)) - sp.decode(t(none))
    assert float(free.abs().max()) > 0.09
    assert (held.abs().amax(1)[0].numpy() <= bound + 1e-5).all()
    # the fitted maps themselves decode (nearly) unchanged under their own bound
    inside = region_masks(template, PX).inside
    exact = sp.decode_numpy(fits[0], inside)
    bounded = sp.decode(t(fits[:1]), t(inside), bound=t(bound))[0].permute(1, 2, 0).numpy()
    assert np.quantile(np.abs(bounded - exact), 0.95) < 1e-4
