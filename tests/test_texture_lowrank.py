"""The low-rank skin-parameter generator (texture/gan.py: low_rank, fill_outside): its low
frequencies come only from the training maps' own principal modes, and off-island texels carry
the map's mean island colour."""

import numpy as np
import pytest
import torch

from facegen.core.errors import BadInputError
from facegen.texture.gan import GanConfig, Generator, blur, low_rank_basis

SMALL = dict(height=16, width=32, z_dim=8, w_dim=8, mapping_layers=1, channel_base=64, channel_max=8,
             output="skin-params", channels=10, decode_scale=2, mean_base=True)


def _smooth_maps(n: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n maps (N, 10, 16, 32) = mean + a k-dimensional family of smooth modes; the modes too."""
    rng = np.random.default_rng(seed)
    modes = blur(torch.from_numpy(rng.standard_normal((k, 10, 16, 32)).astype(np.float32)), 4.0).numpy()
    coef = rng.standard_normal((n, k)).astype(np.float32)
    return 0.1 + np.einsum("nk,kchw->nchw", coef, modes), modes


def test_basis_spans_the_maps_modes_with_unit_coefficients():
    maps, modes = _smooth_maps(200, 3)
    basis = low_rank_basis(maps, 3, 0.5).numpy().reshape(3, -1)
    # every true mode (blurred as the basis is) lies in the basis' span
    target = blur(torch.from_numpy(modes), 0.5).numpy().reshape(3, -1)
    coef, *_ = np.linalg.lstsq(basis.T, target.T, rcond=None)
    resid = target.T - basis.T @ coef
    assert np.linalg.norm(resid) < 1e-3 * np.linalg.norm(target)
    # the maps' coordinates in the scaled basis have unit variance (unit coefficients span the data)
    low = blur(torch.from_numpy(maps.astype(np.float32)), 0.5).numpy().reshape(200, -1)
    c, *_ = np.linalg.lstsq(basis.T, (low - low.mean(0)).T, rcond=None)
    assert np.allclose(c.var(1, ddof=1), 1.0, atol=1e-3)
    with pytest.raises(BadInputError) as e:
        low_rank_basis(maps[:3], 3, 0.5)
    assert e.value.key == "low_rank"


def test_low_rank_output_is_base_plus_modes_plus_only_high_frequencies():
    cfg = GanConfig(**SMALL, low_rank=3, low_sigma=2.0)
    G = Generator(cfg).eval()
    maps, _ = _smooth_maps(50, 3)
    with torch.no_grad():
        G.base.copy_(torch.from_numpy(maps.mean(0, keepdims=True)))
        G.basis.copy_(low_rank_basis(maps, 3, 2.0))
        # a synthesis that adds a strong low-frequency blotch: the output keeps none of it
        for b in G.blocks:
            b.torgb.conv.weight.normal_()
        z = torch.randn(4, 8, generator=torch.Generator().manual_seed(0))
        ws = G.mapping(z)
        free = G.synthesis(ws) - G.base - torch.einsum("nk,kchw->nchw", G.coef(ws[:, 0]), G.basis)
    # what the synthesis added is high-pass: its own blur is a small fraction of it
    assert blur(free, 4.0).square().mean() < 0.05 * free.square().mean()
    # at the start of training (to-RGB weights zero) the generator is the low-rank model itself
    G0 = Generator(cfg).eval()
    with torch.no_grad():
        G0.base.copy_(G.base)
        G0.basis.copy_(G.basis)
        ws = G0.mapping(z)
        out = G0.synthesis(ws)
        expect = G0.base + torch.einsum("nk,kchw->nchw", G0.coef(ws[:, 0]), G0.basis)
    assert torch.allclose(out, expect, atol=1e-6)


def test_low_rank_config_is_checked_and_absent_from_old_configs():
    assert "low_rank" not in GanConfig(**SMALL).to_json() and "fill_outside" not in GanConfig(**SMALL).to_json()
    cfg = GanConfig(**SMALL, low_rank=4, fill_outside=True)
    assert GanConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(BadInputError) as e:
        GanConfig(**{**SMALL, "mean_base": False}, low_rank=4)
    assert e.value.key == "low_rank"
    with pytest.raises(BadInputError) as e:
        GanConfig(fill_outside=True)  # rgb
    assert e.value.key == "fill_outside"


def test_fill_outside_gives_off_island_texels_the_island_mean():
    G = Generator(GanConfig(**SMALL, fill_outside=True)).eval()
    inside = torch.zeros(16, 32)
    inside[2:12, 3:20] = 1
    G.inside.copy_(inside)
    with torch.no_grad():
        rgb = (G.decode(G(torch.randn(2, 8))) + 1) / 2
    lin = torch.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    m = torch.nn.functional.interpolate(inside[None, None], size=(32, 64), mode="nearest")[0, 0] > 0.5
    for x in lin:
        off, on = x[:, ~m], x[:, m]
        assert torch.allclose(off, on.mean(1, keepdim=True).expand_as(off), atol=1e-4)


def test_coefficient_calibration_gives_the_training_maps_moments():
    from facegen.texture.gan import calibrate_coefficients

    G = Generator(GanConfig(**SMALL, low_rank=3)).eval()
    with torch.no_grad():
        G.coef.weight.mul_(0.3)  # an under-dispersed, shifted coefficient head
        G.coef.bias.fill_(0.5)
    info = calibrate_coefficients(G, count=4096, seed=1)
    assert max(info["std_before"]) < 0.6
    with torch.no_grad():
        ws = G.mapping(torch.randn(4096, 8, generator=torch.Generator().manual_seed(2)))
        c = ((G.coef(ws[:, 0]) - G.coef_shift) @ G.coef_matrix).double()
    assert c.mean(0).abs().max() < 0.1
    assert torch.allclose(torch.cov(c.T), torch.eye(3, dtype=torch.float64), atol=0.1)


def test_training_sets_the_basis_saves_a_calibrated_model_and_resumes_uncalibrated(template, tmp_path):
    import json

    from facegen.io import trainstate
    from facegen.texture.albedoset import write_albedo_set
    from facegen.texture.sample import load_texture_gan
    from facegen.texture.train_gan import GanTrainConfig, train_texture_gan

    data = tmp_path / "set"
    write_albedo_set(template, 4, 0, data, tile_px=32, train_px=32)
    arch = GanConfig(**SMALL, low_rank=2)
    cfg = GanTrainConfig(batch_size=2, kimg=0.002, checkpoint_minutes=0, sample_minutes=0)
    train_texture_gan(data, tmp_path / "run", arch, cfg, template=template, progress=False)
    G = load_texture_gan(tmp_path / "run")
    assert G.cfg.low_rank == 2  # the training maps' own modes, set when training starts
    assert torch.allclose(G.basis, low_rank_basis(np.load(data / "skinparams_16.npy"), 2, arch.low_sigma), atol=1e-5)
    assert not torch.equal(G.coef_matrix, torch.eye(2))
    assert "coefficient_calibration" in json.loads((tmp_path / "run" / "config.json").read_text())
    tensors, _ = trainstate.read_train_state(tmp_path / "run")
    assert torch.equal(tensors["G_ema/coef_matrix"], torch.eye(2))
    r = train_texture_gan(data, tmp_path / "run", arch, GanTrainConfig(**{**cfg.to_json(), "kimg": 0.004}),
                          resume=True, template=template, progress=False)
    assert r["kimg"] == 0.004
    # with a coefficient bank: the training maps' own coefficients, and no calibration to apply
    from facegen.texture.gan import low_rank_coefficients

    bank = GanConfig(**SMALL, low_rank=2, coef_bank=4)
    train_texture_gan(data, tmp_path / "bank", bank, cfg, template=template, progress=False)
    Gb = load_texture_gan(tmp_path / "bank")
    stack = np.load(data / "skinparams_16.npy")
    assert torch.allclose(Gb.coef_values, low_rank_coefficients(stack, Gb.basis, bank.low_sigma), atol=1e-5)
    assert "coefficient_calibration" not in json.loads((tmp_path / "bank" / "config.json").read_text())
    with pytest.raises(BadInputError) as e:
        train_texture_gan(data, tmp_path / "bank5", GanConfig(**SMALL, low_rank=2, coef_bank=5), cfg,
                          template=template, progress=False)
    assert e.value.key == "coef_bank"


def test_coefficient_bank_draws_the_maps_own_coefficients_with_their_moments():
    from facegen.texture.gan import low_rank_coefficients

    maps, _ = _smooth_maps(60, 3)
    cfg = GanConfig(**SMALL, low_rank=3, coef_bank=60, coef_bandwidth=0.5)
    assert GanConfig.from_json(cfg.to_json()) == cfg and "coef_bank" not in GanConfig(**SMALL, low_rank=3).to_json()
    G = Generator(cfg).eval()
    basis = low_rank_basis(maps, 3, 2.0)
    coefs = low_rank_coefficients(maps, basis, 2.0)
    # the maps' coordinates: mean 0, covariance I, and they rebuild the maps' low-pass part
    assert coefs.mean(0).abs().max() < 1e-4
    assert torch.allclose(torch.cov(coefs.T.double()), torch.eye(3, dtype=torch.float64), atol=1e-3)
    with torch.no_grad():
        G.base.copy_(torch.from_numpy(maps.mean(0, keepdims=True)))
        G.basis.copy_(basis)
        G.coef_values.copy_(coefs)
        z = torch.randn(8192, 8, generator=torch.Generator().manual_seed(3))
        c = G.prior_coefficients(z).double()
        # a draw is a kernel around one training map's coefficients: the maps' moments again
        assert c.mean(0).abs().max() < 0.06
        assert torch.allclose(torch.cov(c.T), torch.eye(3, dtype=torch.float64), atol=0.08)
        # each item's draw depends on its own z only, and the output's low part is that draw
        assert torch.equal(G.prior_coefficients(z[5:6]), G.prior_coefficients(z)[5:6])
        zin, coef = G.latent_input(z[:4])
        assert torch.equal(zin[:, :3], coef) and torch.equal(zin[:, 3:], z[:4, 3:])
        out = G(z[:4])
        expect = G.base + torch.einsum("nk,kchw->nchw", coef, G.basis)
    assert torch.allclose(out, expect, atol=1e-5)  # to-RGB weights at zero: the low-rank draw itself
    for bad in (dict(low_rank=0, mean_base=True, coef_bank=4), dict(low_rank=3, coef_bank=4, coef_bandwidth=1.0)):
        with pytest.raises(BadInputError) as e:
            GanConfig(**{**SMALL, **bad})
        assert e.value.key == "coef_bank"
