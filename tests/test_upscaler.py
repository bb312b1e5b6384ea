"""Upscaler: shapes, tiled == untiled, degradations, training run, and the evaluation measures."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from facegen.core.errors import BadInputError
from facegen.io.checkpoint import save_checkpoint
from facegen.texture import evaluate as ev
from facegen.texture.albedoset import load_albedo_set
from facegen.texture.pixels import downsample_atlas, from_srgb8, to_srgb8
from facegen.texture.sample import load_upscaler
from facegen.texture.train_upscaler import (
    UpscalerTrainConfig,
    init_from,
    layout_residual,
    random_crops,
    train_upscaler,
)
from facegen.texture.upscaler import (
    Upscaler,
    UpscalerConfig,
    _dct_matrix,
    atlas_downscale,
    bicubic_up,
    count_params,
    degrade,
    jpeg_like,
    upscale_image,
    upscale_tiled,
)

sys.path.insert(0, str(Path(__file__).parent))
from test_texture_gan import fake_albedo_set  # noqa: E402

TINY = UpscalerConfig(scale=4, features=8, blocks=1, rdb_per_block=1, dense_layers=2, growth=4, up_features=8)




@pytest.mark.parametrize("scale", [2, 4, 8])
def test_output_shapes(scale):
    net = Upscaler(UpscalerConfig(**{**TINY.to_json(), "scale": scale}))
    y = net(torch.rand(2, 3, 6, 10))
    assert y.shape == (2, 3, 6 * scale, 10 * scale)
    with pytest.raises(BadInputError):
        UpscalerConfig(scale=3)


def test_default_size_is_compact():
    net = Upscaler()
    assert net.cfg.scale == 8 and count_params(net) < 150_000
    assert 10 < net.receptive_radius() < 16


def test_untrained_network_is_close_to_bilinear():
    torch.manual_seed(0)
    net = Upscaler(TINY).eval()
    x = torch.rand(1, 3, 8, 8)
    with torch.no_grad():
        y = net(x)
    base = torch.nn.functional.interpolate(x, scale_factor=4, mode="bilinear", align_corners=False)
    assert float((y - base).abs().mean()) < 0.05


def test_tiled_equals_untiled():
    torch.manual_seed(0)
    net = Upscaler(TINY).eval()
    with torch.no_grad():
        for p in net.parameters():  # a stronger, non-trivial network
            p.mul_(3.0)
    x = torch.rand(1, 3, 37, 53)
    with torch.no_grad():
        whole = net(x)
    tiled = upscale_tiled(net, x, tile=16, overlap=4)
    assert tiled.shape == whole.shape
    err = (tiled - whole).abs()
    assert float(err.max()) < 1e-4, f"largest difference {float(err.max())} at {np.unravel_index(int(err.argmax()), err.shape)}"
    # Too little context shows: the check above is not vacuous.
    short = upscale_tiled(net, x, tile=16, overlap=4, pad=0)
    assert float((short - whole).abs().max()) > 1e-3


LAYOUT = UpscalerConfig(**{**TINY.to_json(), "layout": [40, 60], "layout_texels": 600})


def _layout_net(seed: int = 0) -> Upscaler:
    """A layout upscaler with a random detail map and a gain that varies with the input."""
    torch.manual_seed(seed)
    net = Upscaler(LAYOUT).eval()
    net.set_layout_detail(torch.randn(3, 160, 240) * 0.1)
    with torch.no_grad():
        net.gain.weight.normal_(0, 0.5)
        net.gain.bias.fill_(0.2)
    return net


def test_layout_config_is_checked_and_round_trips():
    assert UpscalerConfig.from_json(LAYOUT.to_json()) == LAYOUT and LAYOUT.layout == (40, 60)
    assert json.loads(json.dumps(LAYOUT.to_json()))["layout"] == [40, 60]
    for bad in ({"layout_texels": 5}, {"layout": [20, 36], "layout_texels": 0},
                {"layout": [20, 36], "layout_texels": 20 * 36 * 16 + 1}, {"layout": [0, 36], "layout_texels": 1}):
        with pytest.raises(BadInputError):
            UpscalerConfig(**{**TINY.to_json(), **bad})


def test_layout_keeps_the_largest_texels():
    net = Upscaler(LAYOUT)
    detail = torch.zeros(3, 160, 240)
    detail[:, 10:30, 20:50] = 0.01                       # 600 texels, all kept
    detail[1, 60:62, 100:102] = 0.001                    # smaller: dropped once the 600 are chosen
    detail[:, 10:30, 20:50] += torch.rand(3, 20, 30) * 0.01
    kept = net.set_layout_detail(detail)
    dense = net.layout_detail()[0]
    assert torch.allclose(dense[:, 10:30, 20:50], detail[:, 10:30, 20:50])
    assert float(dense[:, 60:62, 100:102].abs().max()) == 0.0 and 0.99 < kept < 1.0
    net.set_layout_detail(-detail)  # the dense map follows the buffers
    assert torch.allclose(net.layout_detail()[0][:, 10:30, 20:50], -detail[:, 10:30, 20:50])


def test_layout_detail_is_added_with_the_gain():
    net = _layout_net()
    x = torch.rand(1, 3, 40, 60)
    detail = net.layout_detail().clone()
    with torch.no_grad():
        with_layout = net(x)
        net.layout_value.zero_()
        without = net(x)
    feats = net.head(x)
    feats = feats + net.trunk(net.body(feats))
    gain = 1 + torch.nn.functional.interpolate(net.gain(feats), scale_factor=4, mode="bilinear", align_corners=False)
    assert torch.allclose(with_layout - without, gain * detail, atol=1e-5)
    # Another size is not the atlas: no detail unless told where it lies.
    y = torch.rand(1, 3, 12, 12)
    with torch.no_grad():
        assert torch.equal(_layout_net()(y), net(y))
    with pytest.raises(ValueError, match="does not lie"):
        net(y, offset=(30, 0))


def test_layout_tiled_equals_untiled_and_crops_know_their_place():
    net = _layout_net()
    x = torch.rand(2, 3, 40, 60)
    with torch.no_grad():
        whole = net(x)
        crop = net(x[:, :, 4:34, 8:48], offset=[(4, 8), (4, 8)])
    tiled = upscale_tiled(net, x, tile=16, overlap=4)
    assert float((tiled - whole).abs().max()) < 1e-4
    # Away from the crop's border (the receptive radius) it matches the whole atlas's output.
    r = int(np.ceil(net.receptive_radius()))
    inner = whole[:, :, (4 + r) * 4: (34 - r) * 4, (8 + r) * 4: (48 - r) * 4]
    assert inner.numel() > 0
    assert torch.allclose(crop[:, :, r * 4: (30 - r) * 4, r * 4: (40 - r) * 4], inner, atol=1e-5)
    # And the tiles' output follows the detail map.
    with torch.no_grad():
        net.layout_value.mul_(2)
    assert float((upscale_tiled(net, x, tile=16, overlap=4) - tiled).abs().max()) > 1e-3


def test_layout_residual_and_aligned_crops(tmp_path):
    data = load_albedo_set(fake_albedo_set(tmp_path / "set", count=3, tile_px=16))
    mean = layout_residual(data, 4, progress=False)
    want = torch.zeros(3, 16, 32, dtype=torch.float64)
    for i in range(3):
        hr = torch.from_numpy(data.image(i, linear=False)).permute(2, 0, 1).double()[None] / 255
        low = torch.round(atlas_downscale(hr.float(), 4) * 255) / 255
        want += (hr - torch.nn.functional.interpolate(low.double(), scale_factor=4, mode="bilinear",
                                                      align_corners=False))[0] / 3
    assert mean.shape == (3, 16, 32) and torch.allclose(mean.double(), want, atol=1e-6)
    images = [data.image(i, linear=False) for i in range(3)]
    crops, corners = random_crops(images, UpscalerTrainConfig(batch_size=6, crop=8), torch.Generator().manual_seed(1), 4)
    for crop, (y, x) in zip(crops, corners):
        assert any(np.array_equal(np.round(crop.permute(1, 2, 0).numpy() * 255), im[4 * y: 4 * y + 8, 4 * x: 4 * x + 8])
                   for im in images)


def test_training_with_a_layout_and_init(tmp_path):
    data = fake_albedo_set(tmp_path / "set", count=3, tile_px=32)
    plain = tmp_path / "plain"
    torch.manual_seed(3)
    save_checkpoint(plain, Upscaler(TINY).state_dict(), {"kind": "texture-upscaler", "upscaler": TINY.to_json()})
    cfg = UpscalerTrainConfig(batch_size=2, crop=16, steps=2, log_every=1, layout_fraction=0.1, init=str(plain))
    out = tmp_path / "run"
    train_upscaler(data, out, TINY, cfg, progress=False)
    net = load_upscaler(out)
    assert net.cfg.layout == (8, 16) and net.cfg.layout_texels == round(0.1 * 32 * 64)
    assert net.layout_index.dtype == torch.int32 and float(net.layout_value.abs().sum()) > 0
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert 0 < log[0]["layout_energy_kept"] <= 1
    # Resumes with the same architecture (the layout's size comes from the maps, not the state).
    r = train_upscaler(data, out, TINY, UpscalerTrainConfig(**{**cfg.to_json(), "steps": 3}), resume=True, progress=False)
    assert r["step"] == 3
    # init copies every shared weight; a different architecture is refused.
    assert json.loads((out / "config.json").read_text())["init"]["from"] == str(plain)
    fresh = Upscaler(net.cfg)
    init_from(fresh, plain)
    src = load_upscaler(plain).state_dict()
    assert all(torch.equal(fresh.state_dict()[k], v) for k, v in src.items())
    with pytest.raises(BadInputError, match="do not match"):
        init_from(Upscaler(UpscalerConfig(**{**net.cfg.to_json(), "features": 12})), plain)
    with pytest.raises(BadInputError, match="expected 'texture-upscaler'"):
        init_from(fresh, save_checkpoint(tmp_path / "g", {}, {"kind": "texture-gan"}) or tmp_path / "g")


def test_upscale_image_range():
    img = np.random.default_rng(0).uniform(0, 1, (10, 20, 3)).astype(np.float32)
    out = upscale_image(Upscaler(TINY), img, tile=8, overlap=2)
    assert out.shape == (40, 80, 3) and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1


def test_degradations():
    g = torch.Generator().manual_seed(0)
    hr = torch.rand(3, 3, 32, 48)
    lr = degrade(hr, 4, g)
    assert lr.shape == (3, 3, 8, 12) and 0 <= float(lr.min()) and float(lr.max()) <= 1
    assert torch.allclose(lr * 255, torch.round(lr * 255), atol=1e-4)  # 8-bit values
    again = degrade(hr, 4, torch.Generator().manual_seed(0))
    assert torch.equal(lr, again)


def test_dct_is_orthonormal_and_jpeg_quality_orders_error():
    m = _dct_matrix()
    assert torch.allclose(m @ m.T, torch.eye(8), atol=1e-6)
    x = torch.rand(1, 3, 19, 21) * 0.5 + 0.25
    e_hi = float((jpeg_like(x, 98) - x).abs().mean())
    e_lo = float((jpeg_like(x, 20) - x).abs().mean())
    assert jpeg_like(x, 50).shape == x.shape and e_hi < e_lo and e_hi < 0.01


def test_atlas_downscale_matches_the_training_stacks():
    rng = np.random.default_rng(1)
    srgb8 = rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)
    want = to_srgb8(downsample_atlas(from_srgb8(srgb8), 4))
    t = torch.from_numpy(srgb8.transpose(2, 0, 1).astype(np.float32) / 255)[None]
    got = np.round(atlas_downscale(t, 4)[0].permute(1, 2, 0).numpy() * 255).astype(int)
    assert np.abs(got - want.astype(int)).max() <= 1


def test_training_run_and_resume(tmp_path):
    data = fake_albedo_set(tmp_path / "set", count=3, tile_px=32)
    cfg = UpscalerTrainConfig(batch_size=2, crop=16, steps=3, log_every=1, gan_weight=0.01, gan_start=0.0)
    out = tmp_path / "run"
    r = train_upscaler(data, out, TINY, cfg, progress=False)
    assert r["step"] == 3 and "adv" in r
    assert json.loads((out / "config.json").read_text())["kind"] == "texture-upscaler"
    assert list((out / "samples").glob("step_*.png"))
    r = train_upscaler(data, out, TINY, UpscalerTrainConfig(**{**cfg.to_json(), "steps": 5}), resume=True,
                       progress=False)
    assert r["step"] == 5
    net = load_upscaler(out)
    assert net(torch.rand(1, 3, 4, 8)).shape == (1, 3, 16, 32)
    with pytest.raises(BadInputError, match="crop"):
        train_upscaler(data, tmp_path / "other", TINY, UpscalerTrainConfig(crop=18, steps=1), progress=False)


# ---------------------------------------------------------------------------------------------
# Measures


def test_frechet_distance():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((500, 3))
    assert abs(ev.frechet_distance(a, a)) < 1e-6
    assert ev.frechet_distance(a, a + np.array([2.0, 0, 0])) == pytest.approx(4.0, abs=1e-6)


def test_psnr_and_high_frequency_energy():
    rng = np.random.default_rng(0)
    hr = rng.uniform(0, 1, (64, 128, 3))
    t = torch.from_numpy(hr.transpose(2, 0, 1).astype(np.float32))[None]
    bi = bicubic_up(atlas_downscale(t, 4), 4).clamp(0, 1)[0].permute(1, 2, 0).numpy()
    assert ev.psnr(hr, hr) == float("inf") and ev.psnr(bi, hr) < 20
    assert ev.high_frequency_energy(bi, 4) < 0.5 * ev.high_frequency_energy(hr, 4)
    report = ev.upscaler_report(Upscaler(TINY), [hr.astype(np.float32)])
    assert {"psnr_model_db", "psnr_bicubic_db", "psnr_gain_db", "hf_ratio_model", "hf_ratio_bicubic"} <= set(report)


def test_tone_and_memorization_reports():
    train = np.array([-40.0, 0.0, 20.0, 45.0, 60.0])
    r = ev.tone_report(train, np.array([-35.0, 5.0, 50.0]))
    assert sum(r["train_hist"]) == 5 and 0 < r["coverage"] < 1
    rng = np.random.default_rng(0)
    ft = rng.standard_normal((50, 4))
    copied = ev.memorization_report(ft[:10] + 1e-3, rng.standard_normal((10, 4)), ft)
    assert copied["median_ratio"] < 0.1


def test_runs_from_before_the_layout_options_resume(tmp_path):
    """A run whose state predates the layout keys resumes with --layout-fraction 0, and says so
    when the layout is asked for."""
    data = fake_albedo_set(tmp_path / "set", count=2, tile_px=32)
    cfg = UpscalerTrainConfig(batch_size=2, crop=16, steps=1, layout_fraction=0.0)
    out = tmp_path / "run"
    train_upscaler(data, out, TINY, cfg, progress=False)
    state = out / "train_state.json"
    meta = json.loads(state.read_text())
    for k in ("layout", "layout_texels"):
        del meta["upscaler"][k]
    state.write_text(json.dumps(meta))
    r = train_upscaler(data, out, TINY, UpscalerTrainConfig(**{**cfg.to_json(), "steps": 2}), resume=True,
                       progress=False)
    assert r["step"] == 2
    with pytest.raises(BadInputError, match="--layout-fraction 0"):
        train_upscaler(data, out, TINY, UpscalerTrainConfig(**{**cfg.to_json(), "steps": 3, "layout_fraction": 0.1}),
                       resume=True, progress=False)
