"""Upscaler: shapes, tiled == untiled, degradations, training run, and the evaluation measures."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from facegen.errors import BadInputError
from facegen.texture import evaluate as ev
from facegen.texture.albedo import downsample_atlas, from_srgb8, to_srgb8
from facegen.texture.sample import load_upscaler
from facegen.texture.train_upscaler import UpscalerTrainConfig, train_upscaler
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
