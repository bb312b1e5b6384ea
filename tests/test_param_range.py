"""The skin-parameter generator's output bounded to the training maps' range (issue 20: near-white
samples were maps whose melanin, haemoglobin and pigment blend together left the range the
training maps occupy). Tiny inputs only: no data/ folder, no shipped model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from facegen.core.errors import BadInputError
from facegen.texture import skinparams as sp
from facegen.texture.gan import GanConfig, Generator
from facegen.texture.sample import load_texture_gan, sample_encoded

TINY = dict(height=8, width=16, z_dim=8, w_dim=8, mapping_layers=1, channel_base=32, channel_max=8,
            output="skin-params", channels=10, decode_scale=2, mean_base=True)
LO = (-0.6, -1.0, -1.0, -0.7, -0.7, -0.6, -1.0, -1.0, -0.85, -1.0)
HI = (0.98, 1.0, 0.58, 0.77, 0.5, 0.62, 1.0, 1.0, 0.96, 0.0)


def tiny_range(knee: float = 0.02) -> sp.ParamRange:
    return sp.ParamRange(LO, HI, knee, conditions=(
        sp.RangeCondition("log_melanin", "eumelanin_fraction", (-1.0, 0.0, 1.0), (-0.2, -0.2, -0.6), (0.8, 0.9, 0.98)),
        sp.RangeCondition("log_hemoglobin", "log_melanin", (-0.6, -0.3, 0.5, 0.98), (0.27, -0.5, -0.6, -1.0),
                          (0.6, 0.99, 1.0, 1.0)),
    ))


def wild_generator(cfg: GanConfig, seed: int = 0) -> Generator:
    """A tiny generator whose outputs reach far outside [-1, 1] (a large base, live to-RGB layers)."""
    torch.manual_seed(seed)
    G = Generator(cfg).eval()
    with torch.no_grad():
        for b in G.blocks:
            b.torgb.conv.weight.normal_(0, 3.0)
        G.base.normal_(0, 3.0)
        G.inside[:, :2] = 0  # a few texels off the islands
    return G


def expected_bounds(x: torch.Tensor, rng: sp.ParamRange, inside: torch.Tensor):
    """Per texel the interval each channel of bound_params(x) must lie in (knee included)."""
    k = rng.knee
    lo = torch.tensor(rng.lo)[None, :, None, None].expand_as(x).clone()
    hi = torch.tensor(rng.hi)[None, :, None, None].expand_as(x).clone()
    for c in rng.conditions:
        ci, gi = sp.CHANNELS.index(c.channel), sp.CHANNELS.index(c.given)
        g = x[:, gi]
        if gi >= 6:
            m = inside.to(x.dtype)
            g = ((g * m).sum((1, 2)) / m.sum())[:, None, None].expand_as(g)
        gn = g.numpy()
        lo[:, ci] = torch.from_numpy(np.interp(gn, c.knots, c.lo).astype(np.float32))
        hi[:, ci] = torch.from_numpy(np.interp(gn, c.knots, c.hi).astype(np.float32))
    return (lo - k).clamp(min=-1), (hi + k).clamp(max=1)


def test_soft_clamp_is_identity_inside_and_never_leaves_the_range():
    x = torch.cat([torch.linspace(-50, 50, 20001), torch.tensor([-1e30, 1e30, -0.3, 0.4, 0.5])])
    for lo, hi, knee in ((-0.3, 0.4, 0.05), (-1.0, 0.0, 0.02), (0.5, 0.5, 0.1), (-0.9, 0.99, 0.2), (-0.3, 0.4, 0.0)):
        y = sp.soft_clamp(x, lo, hi, knee)
        k_top, k_bottom = min(knee, 1 - hi), min(knee, lo + 1)
        assert y.max() <= hi + k_top + 1e-7 and y.min() >= lo - k_bottom - 1e-7
        assert y.max() <= 1 and y.min() >= -1
        inside = (x >= lo) & (x <= hi)
        assert torch.equal(y[inside], x[inside])  # exactly unchanged
        order = torch.argsort(x)
        assert torch.all(torch.diff(y[order]) >= -1e-7)  # monotone
    # continuous, slope 1 at the bound (a knee, not a step)
    eps = 1e-3
    y = sp.soft_clamp(torch.tensor([0.4 - eps, 0.4, 0.4 + eps], dtype=torch.float64), -0.3, 0.4, 0.05)
    assert abs((y[2] - y[1]) / eps - 1) < 0.05 and abs((y[1] - y[0]) / eps - 1) < 1e-6


def test_bound_params_output_can_never_leave_the_recorded_range():
    rng = tiny_range()
    torch.manual_seed(1)
    inside = torch.ones(8, 16, dtype=torch.bool)
    inside[:, :3] = False
    for scale in (0.5, 3.0, 100.0):
        x = torch.randn(5, 10, 8, 16) * scale
        y = sp.bound_params(x, rng, inside)
        lo, hi = expected_bounds(y, rng, inside)
        assert torch.all(y >= lo - 1e-6) and torch.all(y <= hi + 1e-6)
        assert y.min() >= -1 and y.max() <= 1
    # values inside every range are returned unchanged
    x = torch.zeros(1, 10, 8, 16)
    x[:, 1] = 0.5
    x[:, 6] = 1.0
    x[:, 9] = -0.5
    assert torch.equal(sp.bound_params(x, rng, inside), x)


def test_light_skin_gets_its_blood_back():
    """The near-white failure: lowest melanin with almost no haemoglobin and a pigment blend the
    light training maps never had; bounded, it decodes to a darker, redder skin."""
    rng = tiny_range()
    x = torch.zeros(1, 10, 8, 16)
    x[:, 0], x[:, 1], x[:, 2], x[:, 6] = -2.0, -2.0, -1.0, -0.6
    y = sp.bound_params(x, rng)
    assert float(y[0, 0].min()) >= -0.2 - rng.knee - 1e-6  # melanin floor for this pigment blend
    raw, fixed = sp.decode(x)[0].mean((1, 2)), sp.decode(y)[0].mean((1, 2))
    assert float(fixed.mean()) < float(raw.mean()) - 0.05


def test_fit_param_range_keeps_the_training_maps_exactly():
    torch.manual_seed(2)
    base = torch.rand(6, 10, 8, 16) * 1.4 - 0.7
    base[:, 6:] = base[:, 6:].mean((2, 3), keepdim=True)  # per-map channels constant per map, as fitted
    base[:, 2, :4] = -1.0  # many texels exactly at a bound (no hair)
    stack = base.numpy()
    rng = sp.fit_param_range(stack, quantiles=(0.0, 1.0), knots=5, min_count=4)
    assert len(rng.conditions) == 2
    y = sp.bound_params(torch.from_numpy(stack), rng)
    assert np.abs(y.numpy() - stack).max() <= 1e-5  # the fitted range holds its own data (JSON-rounded)
    again = sp.ParamRange.from_json(json.loads(json.dumps(rng.to_json())))
    assert again == rng


def test_param_range_json_is_validated():
    good = tiny_range().to_json()
    assert sp.ParamRange.from_json(good) == tiny_range()
    for change, key in (({"lo": [0.0] * 9}, "gan.param_range.lo"), ({"color": 1}, "gan.param_range.color"),
                        ({"knee": -1}, "gan.param_range.knee"), ({"lo": [0.5] * 10, "hi": [0.0] * 10}, "gan.param_range.lo")):
        with pytest.raises(BadInputError) as e:
            sp.ParamRange.from_json({**good, **change})
        assert e.value.key == key
    bad = json.loads(json.dumps(good))
    bad["conditions"][0]["given"] = "freckles"
    with pytest.raises(BadInputError):
        sp.ParamRange.from_json(bad)
    with pytest.raises(BadInputError) as e:
        GanConfig(height=8, width=16, param_range=good)
    assert e.value.key == "param_range"


def test_configs_without_the_key_load_and_run_unchanged(tmp_path):
    from facegen.io.checkpoint import save_checkpoint

    cfg = GanConfig(**TINY)
    d = cfg.to_json()
    assert "param_range" not in d and GanConfig.from_json(d) == cfg  # old configs round-trip byte for byte
    G = wild_generator(cfg)
    z = torch.randn(3, 8)
    with torch.no_grad():
        noise = G.make_noise([torch.Generator().manual_seed(k) for k in range(3)])
        raw = G(z, noise=noise)
        ws = G.mapping(z)
        x = img = None
        layer = w = 0
        for b in G.blocks:  # the synthesis by hand, as it was before the bound existed
            x, img = b(x, img, ws[:, w: w + b.num_conv + 1], noise[layer: layer + b.num_conv])
            layer += b.num_conv
            w += b.num_conv
        assert torch.equal(raw, img + G.base)
        assert raw.abs().max() > 2  # unbounded: only the decoder clamps
    # the same weights under a config with the range: bounded, and loadable from config.json
    save_checkpoint(tmp_path / "old", G.state_dict(), {"kind": "texture-gan", "gan": d})
    save_checkpoint(tmp_path / "new", G.state_dict(),
                    {"kind": "texture-gan", "gan": {**d, "param_range": tiny_range().to_json()}})
    old, new = load_texture_gan(tmp_path / "old"), load_texture_gan(tmp_path / "new")
    assert old.cfg.param_range is None and new.cfg.param_range == tiny_range()
    with torch.no_grad():
        assert torch.equal(old(z, noise=noise), raw)
        bounded = new(z, noise=noise)
    lo, hi = expected_bounds(bounded, tiny_range(), new.inside > 0.5)
    assert torch.all(bounded >= lo - 1e-6) and torch.all(bounded <= hi + 1e-6)
    assert not torch.equal(bounded, raw)


def test_bounded_items_are_identical_across_counts_and_starts(tmp_path):
    from facegen.io.checkpoint import save_checkpoint

    cfg = GanConfig(**TINY, param_range=tiny_range())
    save_checkpoint(tmp_path / "g", wild_generator(cfg).state_dict(), {"kind": "texture-gan", "gan": cfg.to_json()})
    G = load_texture_gan(tmp_path / "g")
    three = sample_encoded(G, 3, seed=5, batch=3)
    one = sample_encoded(G, 1, seed=5, start=2, batch=1)
    assert np.array_equal(three[2], one[0])
    assert not np.array_equal(three[0], three[1])
