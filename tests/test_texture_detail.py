"""The x8 stage's detail synthesizer (texture/detail.py): fitted statistics, seeded items,
stored with (or instead of) the upscaler network, byte identity through sampling."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from facegen.core.errors import BadInputError
from facegen.texture.albedoset import load_albedo_set
from facegen.texture.detail import BicubicDetail, apply_layout, attach_detail, fit_detail, save_bicubic_detail
from facegen.texture.evaluate import high_frequency_energy
from facegen.texture.sample import load_texture_gan, load_upscaler, sample_encoded
from facegen.texture.upscaler import atlas_downscale, bicubic_up

sys.path.insert(0, str(Path(__file__).parent))
from test_texture_cli import run, save_tiny_upscaler  # noqa: E402
from test_texture_gan import fake_albedo_set, save_tiny_gan  # noqa: E402


@pytest.fixture(scope="module")
def noisy_set(tmp_path_factory):
    """Maps of a flat colour plus fine white noise: all their detail is below a x8 shrink."""
    return load_albedo_set(fake_albedo_set(tmp_path_factory.mktemp("d") / "set", count=6, tile_px=128))


def shrink_up(hr):
    t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1)))[None]
    return bicubic_up(atlas_downscale(t, 8), 8).clamp(0, 1)[0].permute(1, 2, 0).numpy()


def test_synthesized_detail_has_the_training_maps_energy_and_bicubic_has_none(noisy_set):
    model = fit_detail(noisy_set, None, maps=5, progress=False)
    hr = noisy_set.image(5, linear=False).astype(np.float32) / 255.0  # not fitted on
    base = shrink_up(hr)
    e = high_frequency_energy(hr, 8)
    assert high_frequency_energy(base, 8) / e < 0.2
    out = BicubicDetail(model).detail.synthesize(base, 0, 0)
    assert 0.7 < high_frequency_energy(out, 8) / e < 1.4


def test_detail_depends_only_on_seed_and_index(noisy_set):
    model = fit_detail(noisy_set, None, maps=3, progress=False)
    base = np.full((128, 256, 3), 0.5, np.float32)
    a, b = model.synthesize(base, 4, 2), model.synthesize(base, 4, 2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, model.synthesize(base, 4, 3))
    assert not np.array_equal(a, model.synthesize(base, 5, 2))
    with pytest.raises(BadInputError) as e:
        model.synthesize(np.zeros((64, 128, 3), np.float32), 0, 0)
    assert e.value.key == "size"


def test_detail_stage_folders_load_and_sample_byte_identically(noisy_set, tmp_path):
    gan = save_tiny_gan(tmp_path / "gan")  # 16 x 32 -> x8 = 128 x 256, the set's size
    model = fit_detail(noisy_set, None, maps=3, progress=False)
    save_bicubic_detail(model, tmp_path / "bic")
    stage = load_upscaler(tmp_path / "bic")
    assert isinstance(stage, BicubicDetail) and stage.cfg.scale == 8
    G = load_texture_gan(gan)
    x = sample_encoded(G, 3, 1, upscaler=stage)
    assert x.shape == (3, 128, 256, 3)
    assert np.array_equal(sample_encoded(G, 1, 1, start=2, upscaler=stage)[0], x[2])
    plain = sample_encoded(G, 1, 1, upscaler=stage, detail=False)[0]
    assert high_frequency_energy(x[0], 8) > 5 * high_frequency_energy(plain, 8)
    # with a network: the detail is stored beside its weights, in the same folder
    net_up = save_tiny_upscaler(tmp_path / "up")  # x2: a 32 x 64 output
    small = load_albedo_set(fake_albedo_set(tmp_path / "small", count=3, tile_px=16))
    with_net = fit_detail(small, load_upscaler(net_up), maps=3, progress=False)
    attach_detail(net_up, with_net, tmp_path / "up+d")
    loaded = load_upscaler(tmp_path / "up+d")
    assert loaded.detail is not None and load_upscaler(net_up).detail is None
    r = run("texture", "sample", "--count", 2, "--seed", 3, "--out", tmp_path / "s", "--model", gan,
            "--upscaler", tmp_path / "bic")
    assert r.exit_code == 0, r.output


def test_source_scale_draws_the_scales_a_coarser_input_lacks(tmp_path):
    """Maps whose detail is blobs of a few px, between a x16 and a x8 shrink: a synthesizer for
    inputs decoded from half-size parameter maps (source_scale 2) has bands up to 16 px and gives
    them back their energy at those scales; one for source_scale 1 has no such bands."""
    import json

    from scipy import ndimage

    from facegen.io.images import write_image
    from facegen.texture.detail import DetailConfig, source_input

    rng = np.random.default_rng(0)
    folder = tmp_path / "blobs"
    folder.mkdir()
    items = []
    for i in range(5):
        noise = ndimage.gaussian_filter(rng.standard_normal((128, 256)), 3.0, mode="wrap")
        img = np.clip(0.5 + 0.1 * (noise / noise.std())[..., None] * np.array([1.0, 0.8, 0.6]), 0, 1)
        write_image(folder / f"albedo_0_{i}.png", np.round(img * 255).astype(np.uint8))
        items.append({"index": i, "file": f"albedo_0_{i}.png"})
    (folder / "albedo.json").write_text(json.dumps({
        "format": "facegen-albedo", "version": 1, "source": "procedural", "count": 5, "tile_px": 128, "width": 256,
        "height": 128, "template": {"name": "test", "hash": "test"}, "items": items}))
    data = load_albedo_set(folder)
    model = fit_detail(data, None, maps=4, source_scale=2, progress=False)
    assert model.cfg.bands == 5 and model.cfg.sigmas[-1] == 16.0
    assert DetailConfig(**model.cfg.to_json()) == model.cfg
    assert "source_scale" not in DetailConfig().to_json()  # older folders' configs stay as they are

    def mid_energy(x):  # the band the input lacks: between 4 and 16 px
        lum = x.mean(2)
        return float(np.square(ndimage.gaussian_filter(lum, 4.0) - ndimage.gaussian_filter(lum, 16.0)).mean())

    hr = data.image(4, linear=False).astype(np.float32) / 255.0  # not fitted on
    t = torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1)))[None]
    base = bicubic_up(source_input(t, 8, 2), 8).clamp(0, 1)[0].permute(1, 2, 0).numpy()
    base = apply_layout(base, model.layout_index, model.layout_values, model.layout_gain)
    assert mid_energy(base) < 0.3 * mid_energy(hr)
    out = model.synthesize(np.clip(base, 0, 1), 0, 0)
    assert 0.6 < mid_energy(out) / mid_energy(hr) < 1.6
    with pytest.raises(BadInputError) as e:
        DetailConfig(source_scale=3)
    assert e.value.key == "detail.source_scale"


@pytest.fixture(scope="module")
def painted_set(template, tmp_path_factory):
    from facegen.texture.albedoset import write_albedo_set

    folder = tmp_path_factory.mktemp("painted") / "set"
    write_albedo_set(template, 3, 0, folder, tile_px=256, train_px=32)
    return load_albedo_set(folder)


def test_region_aware_detail_has_each_regions_own_tiles_and_distribution(painted_set, template, tmp_path):
    model = fit_detail(painted_set, None, maps=3, source_scale=2, template=template, progress=False)
    cfg = model.cfg
    assert cfg.regions == ("face", "lips", "eyes", "scalp", "neck")
    assert model.tiles.shape == (5, cfg.bands, cfg.variants, cfg.tile, cfg.tile)
    assert np.allclose(model.region_weights.sum(0), 1.0, atol=1e-5)
    # each region's tiles follow its own detail's distribution: the lips' furrows and the face's
    # pits are dark-skewed, so the lookups differ region by region
    assert model.quantiles.shape == (5, 65) and not np.allclose(model.quantiles[0], model.quantiles[3])
    # stored and loaded whole; an item depends only on (seed, index)
    save_bicubic_detail(model, tmp_path / "reg")
    model = load_upscaler(tmp_path / "reg").detail  # (tiles stored in half precision)
    base = np.full((256, 512, 3), 0.5, np.float32)
    a = model.synthesize(base, 3, 1)
    again = load_upscaler(tmp_path / "reg").detail.synthesize(base, 3, 1)
    assert np.array_equal(a, again) and not np.array_equal(a, model.synthesize(base, 3, 2))


def _line_map(c: float, tile_px: int = 128) -> np.ndarray:
    """A flat map of brightness c with a thin dark line whose contrast goes with c (as a lip line's
    with the lips' colour): the detail a x8 shrink loses there is linear in the map's colour."""
    img = np.full((tile_px, 2 * tile_px, 3), c, np.float32)
    img[:, 61:64] *= 0.4
    return img


def test_layout_gain_follows_each_maps_own_contrast(tmp_path):
    import json

    from facegen.io.images import write_image

    folder = tmp_path / "lines"
    folder.mkdir()
    levels = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
    for i, c in enumerate(levels):
        write_image(folder / f"albedo_0_{i}.png", np.round(_line_map(c) * 255).astype(np.uint8))
    (folder / "albedo.json").write_text(json.dumps({
        "format": "facegen-albedo", "version": 1, "source": "procedural", "count": len(levels), "tile_px": 128,
        "width": 256, "height": 128, "template": {"name": "test", "hash": "test"},
        "items": [{"index": i, "file": f"albedo_0_{i}.png"} for i in range(len(levels))]}))
    data = load_albedo_set(folder)
    errors = {}
    for gain in (False, True):
        model = fit_detail(data, None, maps=len(levels), layout_fraction=0.05, layout_gain=gain, progress=False)
        assert model.cfg.layout_gain == gain and (model.layout_gain is not None) == gain
        save_bicubic_detail(model, tmp_path / f"g{gain}")
        stage = load_upscaler(tmp_path / f"g{gain}")  # stored and loaded whole
        err = []
        for c in (0.35, 0.75):  # maps of contrasts between and beside the training maps'
            hr = _line_map(c)
            low = atlas_downscale(torch.from_numpy(np.ascontiguousarray(hr.transpose(2, 0, 1)))[None], 8)
            out = stage.upscale(low)[0].permute(1, 2, 0).numpy()
            err.append(float(np.abs(out - hr)[:, 56:70].mean()))
        errors[gain] = np.mean(err)
    # one mean layout is right for the average map only; the gain follows each map's own line
    assert errors[True] < 0.3 * errors[False]
