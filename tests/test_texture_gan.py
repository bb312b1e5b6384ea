"""Texture GAN: network shapes, modulated-convolution parity, ADA, per-item sampling, training runs.

Tiny configurations (16 x 32 atlases, a few thousand parameters) on synthetic albedo sets, so
nothing here needs the ICT-FaceKit.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from facegen.core.errors import BadInputError
from facegen.io.checkpoint import save_checkpoint
from facegen.io.images import write_image
from facegen.texture.ada import AdaController, augment
from facegen.texture.gan import Discriminator, GanConfig, Generator, ModulatedConv, count_params, item_inputs
from facegen.texture.sample import load_texture_gan, sample_albedo
from facegen.texture.train_gan import GanTrainConfig, train_texture_gan

TINY = GanConfig(height=16, width=32, z_dim=8, w_dim=8, mapping_layers=2, channel_base=64, channel_max=16)


def fake_albedo_set(path, count: int = 4, tile_px: int = 16, stack_px: int | None = None, seed: int = 0):
    """An albedo set of smooth random atlases, written like facegen.texture.albedoset does."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    items, stack = [], []
    for i in range(count):
        base = rng.uniform(0.2, 0.8, 3)
        img = np.clip(base + 0.1 * rng.standard_normal((tile_px, 2 * tile_px, 3)), 0, 1)
        img8 = np.round(img * 255).astype(np.uint8)
        write_image(path / f"albedo_{seed}_{i}.png", img8)
        items.append({"index": i, "file": f"albedo_{seed}_{i}.png"})
        stack.append(img8)
    meta = {"format": "facegen-albedo", "version": 1, "source": "procedural", "count": count, "tile_px": tile_px,
            "width": 2 * tile_px, "height": tile_px, "template": {"name": "test", "hash": "test"}, "items": items}
    if stack_px:
        assert stack_px == tile_px
        np.save(path / f"train_{tile_px}.npy", np.stack(stack), allow_pickle=False)
        meta["stacks"] = {str(tile_px): f"train_{tile_px}.npy"}
    (path / "albedo.json").write_text(json.dumps(meta))
    return path


def save_tiny_gan(folder, cfg: GanConfig = TINY, seed: int = 0):
    torch.manual_seed(seed)
    G = Generator(cfg)
    save_checkpoint(folder, G.state_dict(), {"kind": "texture-gan", "gan": cfg.to_json()})
    return folder


# ---------------------------------------------------------------------------------------------
# Networks


@pytest.mark.parametrize("cfg", [TINY, GanConfig(height=8, width=32, z_dim=4, w_dim=6, mapping_layers=1,
                                                 channel_base=32, channel_max=8, base_h=2)])
def test_generator_and_discriminator_shapes(cfg):
    G, D = Generator(cfg), Discriminator(cfg)
    z = torch.randn(3, cfg.z_dim)
    img = G(z)
    assert img.shape == (3, 3, cfg.height, cfg.width)
    assert G.num_ws == 2 * len(cfg.block_heights)
    assert G.noise_shapes()[-1] == (cfg.height, cfg.width)
    assert G.noise_shapes()[0] == (cfg.base_h, cfg.base_h * cfg.aspect)
    assert D(img).shape == (3, 1)
    assert count_params(G) > 0 and count_params(D) > 0
    with pytest.raises(ValueError):
        G(torch.randn(3, cfg.z_dim + 1))
    with pytest.raises(ValueError):
        D(torch.randn(2, 3, cfg.height, cfg.height))


def test_default_architecture_sizes():
    cfg = GanConfig()
    assert (cfg.height, cfg.width) == (128, 256)
    assert [cfg.channels_at(h) for h in cfg.block_heights] == [128, 128, 128, 64, 32, 16]
    assert 0.8e6 < count_params(Generator(cfg)) < 2e6


@pytest.mark.parametrize("kwargs,key", [({"height": 24, "width": 48}, "height"), ({"width": 40}, "width"),
                                        ({"z_dim": 0}, "z_dim")])
def test_config_is_validated(kwargs, key):
    with pytest.raises(BadInputError) as err:
        GanConfig(**{**TINY.to_json(), **kwargs})
    assert err.value.key == key
    with pytest.raises(BadInputError, match="typo"):
        GanConfig.from_json({**TINY.to_json(), "typo": 1})


@pytest.mark.parametrize("demodulate", [True, False])
def test_modulated_conv_matches_per_sample_weights(demodulate):
    """The activation-side modulation equals the paper's per-sample weights (grouped convolution)."""
    torch.manual_seed(0)
    conv = ModulatedConv(5, 7, 3, w_dim=4, demodulate=demodulate)
    x, w = torch.randn(2, 5, 6, 10), torch.randn(2, 4)
    got = conv(x, w)
    s = conv.affine(w)
    weight = conv.weight[None] * conv.gain * s[:, None, :, None, None]  # (N, out, in, k, k)
    if demodulate:
        weight = weight * torch.rsqrt(weight.pow(2).sum((2, 3, 4), keepdim=True) + 1e-8)
    want = F.conv2d(x.reshape(1, 10, 6, 10), weight.reshape(14, 5, 3, 3), padding=1, groups=2).reshape(2, 7, 6, 10)
    assert torch.allclose(got, want, atol=1e-5), float((got - want).abs().max())
    if demodulate:  # unit-variance inputs give about unit-variance outputs
        big = conv(torch.randn(64, 5, 16, 16), torch.randn(64, 4))
        assert 0.7 < float(big.detach().std()) < 1.3


def test_noise_inputs_change_the_output_once_strength_is_set():
    G = Generator(TINY).eval()
    with torch.no_grad():
        for p in G.parameters():
            if p.ndim == 0:
                p.fill_(0.5)
        z = torch.randn(1, TINY.z_dim)
        a, b = G(z), G(z)
        c, d = G(z, noise="const"), G(z, noise="const")
    assert not torch.allclose(a, b) and torch.equal(c, d)


def test_truncation_pulls_towards_the_average():
    G = Generator(TINY).eval()
    with torch.no_grad():
        G.mapping(torch.randn(256, TINY.z_dim), update_avg_beta=0.0)
        z = torch.randn(4, TINY.z_dim)
        ws = G.mapping(z)
        ws0 = G.mapping(z, psi=0.0)
    assert torch.allclose(ws0, G.mapping.w_avg.expand_as(ws0))
    assert not torch.allclose(ws, ws0)


# ---------------------------------------------------------------------------------------------
# ADA


def test_ada_p_rises_when_the_discriminator_overfits_and_falls_otherwise():
    ada = AdaController(p=0.0, target=0.6, interval=4, speed_kimg=1.0, batch=16)
    for _ in range(40):
        ada.observe(torch.full((16, 1), 3.0))  # sign(D(real)) all +1: overfitting
    high = ada.p
    assert high > 0.5 and ada.last_rt == 1.0
    for _ in range(20):
        ada.observe(torch.tensor([[1.0]] * 4 + [[-1.0]] * 12))  # r_t = -0.5 < target
    assert ada.p < high
    for _ in range(200):
        ada.observe(-torch.ones(16, 1))
    assert ada.p == 0.0  # clamped
    # The step is batch * interval / (speed_kimg * 1000) per adjustment.
    ada = AdaController(p=0.0, interval=2, speed_kimg=10.0, batch=8)
    ada.observe(torch.ones(8, 1))
    assert ada.p == 0.0  # not yet at the interval
    ada.observe(torch.ones(8, 1))
    assert ada.p == pytest.approx(16 / 10000)


def test_augment_keeps_shape_is_identity_at_p0_and_differentiable():
    x = torch.rand(6, 3, 16, 32) * 2 - 1
    assert augment(x, 0.0) is x
    g = torch.Generator().manual_seed(0)
    x.requires_grad_(True)
    y = augment(x, 1.0, g)
    assert y.shape == x.shape and not torch.allclose(y, x)
    y.square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_augment_never_mirrors_the_atlas():
    """No x-flip: a half-black atlas keeps its dark half on the left under heavy augmentation."""
    x = torch.ones(64, 3, 16, 32)
    x[..., :16] = -1.0
    y = augment(x, 1.0, torch.Generator().manual_seed(1))
    left, right = y[..., :12].mean((1, 2, 3)), y[..., 20:].mean((1, 2, 3))
    assert bool((left < right).all())


# ---------------------------------------------------------------------------------------------
# Sampling


def test_samples_depend_only_on_seed_and_index(tmp_path):
    G = load_texture_gan(save_tiny_gan(tmp_path / "gan"))
    with torch.no_grad():
        for p in G.parameters():
            if p.ndim == 0:
                p.fill_(0.3)  # make the noise inputs matter
    a = sample_albedo(G, 5, seed=7)
    b = sample_albedo(G, 2, seed=7, start=3, batch=1)
    c = sample_albedo(G, 5, seed=8)
    assert a.shape == (5, 16, 32, 3) and a.dtype == np.float32 and 0 <= a.min() and a.max() <= 1
    assert np.abs(a[3:] - b).max() < 1e-5
    assert np.abs(a - c).max() > 1e-3
    z1, _ = item_inputs(G, 7, [3])
    z2, _ = item_inputs(G, 7, [0, 1, 2, 3])
    assert torch.equal(z1[0], z2[3])


def test_loading_refuses_another_kind_and_damaged_weights(tmp_path):
    folder = save_tiny_gan(tmp_path / "gan")
    cfg = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**cfg, "kind": "texture-upscaler"}))
    with pytest.raises(BadInputError, match="kind"):
        load_texture_gan(folder)
    (folder / "config.json").write_text(json.dumps(cfg))
    data = (folder / "weights.safetensors").read_bytes()
    (folder / "weights.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match="weights.safetensors"):
        load_texture_gan(folder)


# ---------------------------------------------------------------------------------------------
# Training


def test_training_writes_checkpoints_and_resumes(tmp_path):
    data = fake_albedo_set(tmp_path / "set", count=4, tile_px=16, stack_px=16)
    cfg = GanTrainConfig(batch_size=4, kimg=0.016, log_every=1, grid_count=4, r1_interval=2, ada_interval=1,
                         ada_kimg=0.1)
    out = tmp_path / "run"
    first = train_texture_gan(data, out, TINY, cfg, progress=False)
    assert first["step"] == 4
    names = {p.name for p in out.iterdir()}
    assert {"config.json", "weights.safetensors", "train_state.json", "train_state.safetensors", "log.jsonl",
            "samples"} <= names
    assert not list(out.glob("*.pt")) and not list(out.glob("*.pkl"))
    grids = sorted((out / "samples").glob("step_*.png"))
    assert grids and grids[-1].name == "step_0000004.png"
    config = json.loads((out / "config.json").read_text())
    assert config["kind"] == "texture-gan" and config["gan"] == TINY.to_json()
    with pytest.raises(BadInputError, match="--resume"):
        train_texture_gan(data, out, TINY, cfg, progress=False)
    more = GanTrainConfig(**{**cfg.to_json(), "kimg": 0.032})
    second = train_texture_gan(data, out, TINY, more, resume=True, progress=False)
    assert second["step"] == 8
    state = json.loads((out / "train_state.json").read_text())
    assert state["nimg"] == 32 and 0.0 <= state["ada"]["p"] <= 1.0
    other = GanTrainConfig(**{**more.to_json(), "lr": 0.1})
    with pytest.raises(BadInputError, match="lr"):
        train_texture_gan(data, out, TINY, other, resume=True, progress=False)
    G = load_texture_gan(out)
    assert sample_albedo(G, 2, 0).shape == (2, 16, 32, 3)


def test_mean_base_starts_from_the_average_map_and_is_kept(tmp_path):
    """--mean-base: the output is the training maps' mean plus the synthesis; the mean is set
    when training starts, saved with the weights and kept on --resume."""
    cfg = GanConfig(**{**TINY.to_json(), "mean_base": True})
    G = Generator(cfg)
    z = torch.randn(2, cfg.z_dim)
    with torch.no_grad():
        plain = G(z, noise="const")
        assert not plain.any()  # an untrained generator gives the base itself (to-RGB weights start at 0)
        for p in G.parameters():
            p.add_(0.01)
        plain = G(z, noise="const")
        G.base.fill_(0.25)
        assert plain.abs().max() > 0 and torch.allclose(G(z, noise="const"), plain + 0.25)
    data = fake_albedo_set(tmp_path / "set", count=4, tile_px=16, stack_px=16)
    train = GanTrainConfig(batch_size=4, kimg=0.008, grid_count=4, r1_interval=2, ada_interval=1, ada_kimg=0.1)
    out = tmp_path / "run"
    train_texture_gan(data, out, cfg, train, progress=False)
    stack = np.load(data / "train_16.npy")
    mean = torch.from_numpy(stack).permute(0, 3, 1, 2).float().div(127.5).sub(1.0).mean(0, keepdim=True)
    G = load_texture_gan(out)
    assert torch.allclose(G.base, mean, atol=1e-6)
    with torch.no_grad():
        maps = G(torch.randn(8, cfg.z_dim), noise="const")
    assert (maps - mean).abs().mean() < (maps - mean.mean()).abs().mean()  # the layout, not a flat colour
    more = GanTrainConfig(**{**train.to_json(), "kimg": 0.016})
    train_texture_gan(data, out, cfg, more, resume=True, progress=False)
    assert torch.allclose(load_texture_gan(out).base, mean, atol=1e-6)
    assert "base" not in Generator(TINY).state_dict()  # earlier weights load as they were


def test_training_refuses_a_set_of_the_wrong_size(tmp_path):
    data = fake_albedo_set(tmp_path / "set", count=2, tile_px=8)
    with pytest.raises(BadInputError, match="8 px per tile"):
        train_texture_gan(data, tmp_path / "run", TINY, GanTrainConfig(batch_size=2, kimg=0.002), progress=False)
