"""Per-part latent sizes (issue 18): the greedy allocation, the config round trip, the block FC
and the fast editor on a block model, on the tiny grid template."""

import json
import re
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from synthetic import tiny_dataset

from facegen.core.errors import BadInputError
from facegen.data import load_dataset
from facegen.shape.allocation import allocate, error_curve, floors, greedy, part_pca
from facegen.shape.blockfc import BlockLinear, coarse_template_ids
from facegen.shape.edit import EditOptions, Handle, edit
from facegen.shape.fastedit import FastEditor
from facegen.shape.load import load_shape_model
from facegen.shape.partvae import ShapeModelConfig, build_model, fit_prior
from facegen.shape.train import TrainConfig, parse_part_dims, train_shape

RECIPE = dict(batch_size=4, warmup_steps=2, checkpoint_minutes=0.0, threads=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    ds = load_dataset(tiny_dataset(tmp_path_factory.mktemp("sizes")))
    return ds, ds.template()


@pytest.fixture(scope="module")
def block_run(tiny, tmp_path_factory):
    """A tiny block-FC model with uneven sizes, trained two epochs with part mixing."""
    ds, template = tiny
    out = tmp_path_factory.mktemp("block") / "model"
    cfg = ShapeModelConfig(part_names=template.parts.names, part_dims=(2, 5), decoder_fc="block", fc_band_mm=15.0)
    train_shape(ds.path, out, model_config=cfg, progress=False,
                config=TrainConfig(epochs=2, part_mix=0.5, mix_band_mm=20.0, **RECIPE))
    return out


def test_greedy_gives_each_number_to_the_largest_drop():
    # Part 0 drops 5, 1, 0.1; part 1 drops 3, 2, 1.5; weights 1 and 1.
    curves = [np.array([10.0, 5.0, 4.0, 3.9]), np.array([10.0, 7.0, 5.0, 3.5])]
    assert greedy(curves, np.array([1.0, 1.0]), 2, minimum=0) == [1, 1]  # 5, then 3
    assert greedy(curves, np.array([1.0, 1.0]), 4, minimum=0) == [1, 3]  # 5, 3, 2, 1.5 (> 1)
    assert greedy(curves, np.array([0.1, 1.0]), 2, minimum=0) == [0, 2]  # part 0's drops count 0.1x
    assert greedy(curves, np.array([1.0, 1.0]), 3, minimum=1) == [1, 2]
    with pytest.raises(ValueError):
        greedy(curves, np.array([1.0, 1.0]), 1, minimum=1)


def test_allocation_sums_to_the_budget_and_floors_fall_with_size(tiny):
    ds, template = tiny
    train_idx, val_idx = ds.split(0.2)
    train, val = np.asarray(ds.vertices[train_idx]), np.asarray(ds.vertices[val_idx])
    a = allocate(train, val, template.part_ids, template.parts.names, 5)
    assert sum(a.dims) == 5 and all(d >= 1 for d in a.dims)
    assert a.to_dict()["dims"] == dict(zip(template.parts.names, a.dims))
    # The floor is the part's own PCA error on the held-out faces, falling with the size.
    for p in range(2):
        idx = np.nonzero(template.part_ids == p)[0]
        mean, basis = part_pca(train[:, idx], 6)
        curve = error_curve(val[:, idx], basis, mean)
        assert np.all(np.diff(curve) <= 1e-9)
        assert a.floors_mm[p] == pytest.approx(curve[a.dims[p]], rel=1e-9)
    by_hand = [floors(train, val, template.part_ids, template.parts.names, (d, d)).floor_mm for d in (1, 2, 3)]
    assert by_hand[0] > by_hand[1] > by_hand[2]
    # The greedy pick is the largest weighted drop of the training error.
    weights = np.bincount(template.part_ids) / template.n_verts
    curves = [error_curve(train[:, template.part_ids == p], *part_pca(train[:, template.part_ids == p], 6)[::-1])
              for p in range(2)]
    first = int(np.argmax([w * (c[1] - c[2]) for c, w in zip(curves, weights)]))
    assert allocate(train, val, template.part_ids, template.parts.names, 3).dims[first] == 2


def test_config_round_trip_of_part_sizes(tiny):
    _, template = tiny
    cfg = ShapeModelConfig(part_names=template.parts.names, part_dims=(3, 6), decoder_fc="block", fc_band_mm=12.0)
    assert cfg.latent_size == 9 and cfg.part_slices() == [slice(0, 3), slice(3, 9)]
    again = ShapeModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    # The thesis's config writes exactly the keys it wrote before the new options existed.
    old = ShapeModelConfig(part_names=template.parts.names)
    assert set(old.to_dict()) == {"kind", "part_names", "latent_per_part", "encoder_channels", "decoder_channels",
                                  "K", "factors"}
    assert ShapeModelConfig.from_dict(old.to_dict()) == old and old.part_dims is None
    assert old.part_slices() == [slice(0, 8), slice(8, 16)]
    with pytest.raises(ValueError, match="part_dims"):
        ShapeModelConfig(part_names=template.parts.names, part_dims=(3,))
    with pytest.raises(ValueError, match="decoder_fc"):
        ShapeModelConfig(part_names=template.parts.names, decoder_fc="sparse")
    headed = replace(cfg, encoder_head_channels=4)
    assert ShapeModelConfig.from_dict(json.loads(json.dumps(headed.to_dict()))) == headed
    with pytest.raises(ValueError, match="encoder_head_channels"):
        replace(cfg, encoder_head_channels=0)
    assert parse_part_dims("top=5", template.parts.names, 8) == (8, 5)
    for bad in ("nose=3", "top=0", "top"):
        with pytest.raises(BadInputError, match="part-dims"):
            parse_part_dims(bad, template.parts.names, 8)


def test_old_config_json_loads_as_before(tiny, tmp_path):
    """A run written before per-part sizes (no new keys) loads, and re-exports unchanged."""
    ds, template = tiny
    out = tmp_path / "old"
    train_shape(ds.path, out, config=TrainConfig(epochs=1, **RECIPE), progress=False)
    config = json.loads((out / "config.json").read_text())
    assert "part_dims" not in config["architecture"] and "allocation" not in config
    assert "part_mix" not in config["training"]
    model = load_shape_model(out, template)
    assert model.config.dims == (8, 8) and model.config.decoder_fc == "dense"
    assert isinstance(model.decoder.fc, torch.nn.Linear)


def test_uneven_sizes_reach_every_slice(block_run, tiny):
    ds, template = tiny
    config = json.loads((block_run / "config.json").read_text())
    assert config["architecture"]["part_dims"] == [2, 5] and config["allocation"]["dims"] == {"bottom": 2, "top": 5}
    assert config["training"]["part_mix"] == 0.5
    model = load_shape_model(block_run, template)
    assert [e.fc_mu.out_features for e in model.encoders] == [2, 5]
    x = torch.from_numpy(np.array(ds.vertices[:3], np.float32))
    mu, logvar = model.encode(x)
    assert mu.shape == logvar.shape == (3, 7)
    # The prior's standardization folds into the block weights: decoded faces stay the same.
    with torch.no_grad():
        before = model.decode(mu)
        fit_prior(model, torch.from_numpy(np.array(ds.vertices, np.float32)))
        after = model.decode(model.encode(x)[0])
    torch.testing.assert_close(after, before, atol=1e-3, rtol=1e-4)


def test_block_fc_stores_only_its_blocks(block_run, tiny):
    _, template = tiny
    model = load_shape_model(block_run, template)
    fc = model.decoder.fc
    assert isinstance(fc, BlockLinear)
    n_coarse, channels = model.decoder.coarse
    shapes = {k: tuple(v.shape) for k, v in fc.state_dict().items()}
    rows = [len(fc.block(p)[0]) for p in range(2)]
    assert shapes == {"weight_0": (rows[0], 2), "weight_1": (rows[1], 5), "bias": (n_coarse * channels,)}
    assert all(r % channels == 0 and r < n_coarse * channels for r in rows)
    # Each block covers its own part's coarse vertices and a band, not the whole mesh.
    from facegen.meshops.hierarchy import hierarchy_for_template

    ids = coarse_template_ids(hierarchy_for_template(template, model.config.factors).down)
    for p in range(2):
        covered = np.unique(fc.block(p)[0].numpy() // channels)
        own = np.nonzero(template.part_ids[ids] == p)[0]
        assert set(own) <= set(covered) and len(covered) < n_coarse
    # Outside its block a sub-latent moves nothing at the first level.
    z = torch.zeros(1, 7)
    dense = model.decoder.fc_weight()
    torch.testing.assert_close(fc(z + torch.eye(7)[:1]) - fc(z), dense[:, :1].T)
    outside = np.setdiff1d(np.arange(n_coarse * channels), fc.block(0)[0].numpy())
    assert torch.all(dense[outside, :2] == 0)
    # A dense model of the same sizes has the whole (n_coarse * C, Z) matrix.
    dense_model = build_model(replace(model.config, decoder_fc="dense"), template, template.verts, 1.0)
    assert dense_model.decoder.fc.weight.numel() > sum(r * d for r, d in zip(rows, (2, 5)))


def test_fast_editor_matches_the_reference_on_a_block_model(block_run, tiny):
    _, template = tiny
    model = load_shape_model(block_run, template)
    editor = FastEditor(model)
    z = (np.random.default_rng(0).normal(size=7) * 0.5).astype(np.float32)
    with torch.no_grad():
        ref_face = model.decode(torch.as_tensor(z)[None])[0]
    torch.testing.assert_close(editor.decoder.decode(torch.as_tensor(z)), ref_face, atol=1e-4, rtol=1e-5)
    top = np.nonzero(template.part_ids == template.parts.index("top"))[0]
    v = int(top[np.argmax(template.verts[top, 1] - 0.01 * np.abs(template.verts[top, 0]))])
    handles = [Handle(v, displacement=(1.0, 2.0, 3.0))]
    options = EditOptions(iterations=30, solver="adam")
    ref = edit(model, template, z, handles, replace(options, solver="reference"))
    fast = editor.edit(template, z, handles, options)
    np.testing.assert_allclose(fast.z, ref.z, atol=2e-4)
    np.testing.assert_allclose(fast.losses, ref.losses, rtol=1e-4, atol=1e-5)
    assert np.array_equal(fast.z[:2], z[:2])  # only the top part's 5 numbers move


def test_latent_budget_allocates_and_records(tiny, tmp_path):
    ds, template = tiny
    out = tmp_path / "budget"
    train_shape(ds.path, out, latent_budget=5, config=TrainConfig(epochs=1, **RECIPE), progress=False)
    config = json.loads((out / "config.json").read_text())
    dims = config["architecture"]["part_dims"]
    assert sum(dims) == 5 and config["allocation"]["dims"] == dict(zip(template.parts.names, dims))
    assert set(config["allocation"]["floors_mm"]) == set(template.parts.names)
    # An exported model carries the allocation in its config (the card's source).
    from facegen.shape.export import export_shape_model

    export_shape_model(out, tmp_path / "shipped", prior=False)
    assert json.loads((tmp_path / "shipped" / "config.json").read_text())["allocation"] == config["allocation"]
    shutil.rmtree(tmp_path / "shipped")


def test_train_command_takes_the_new_options(tiny, tmp_path):
    from click.testing import CliRunner

    from facegen.commands import main

    ds, _ = tiny
    out = tmp_path / "cli"
    args = ["train", "shape", "--data", str(ds.path), "--out", str(out), "--epochs", "1", "--batch-size", "4",
            "--threads", "1", "--checkpoint-minutes", "0", "--part-dims", "top=5", "--decoder-fc", "block",
            "--fc-band-mm", "15", "--part-mix", "0.5", "--mix-band-mm", "20", "--encoder-head-channels", "4"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert re.search(r"top +5  floor", result.output)  # the sizes and floors are printed
    config = json.loads((out / "config.json").read_text())
    assert config["architecture"]["part_dims"] == [8, 5] and config["architecture"]["decoder_fc"] == "block"
    assert config["training"]["part_mix"] == 0.5
    # The heads read 4 projected channels per coarse vertex instead of the last convolution's 32.
    model = load_shape_model(out, ds.template())
    assert all(e.project is not None and e.fc_mu.in_features % 4 == 0 for e in model.encoders)
    assert config["architecture"]["encoder_head_channels"] == 4
    both = CliRunner().invoke(main, args[:5] + [str(tmp_path / "x"), "--part-dims", "top=5", "--latent-budget", "4"])
    assert both.exit_code != 0 and "not both" in both.output
    bad = CliRunner().invoke(main, args[:5] + [str(tmp_path / "y"), "--part-dims", "nose=5"])
    assert bad.exit_code == 2 and "part-dims" in bad.output


def test_leak_report_on_the_tiny_block_model(block_run, tiny):
    from facegen.shape.evaluate import leak_report, lowest_vertices

    ds, template = tiny
    model = load_shape_model(block_run, template)
    region = lowest_vertices(template, "bottom", 0.3)
    assert region.any() and not (region & ~template.parts.mask("bottom")).any()
    r = leak_report(model, template, np.asarray(ds.vertices[20:21]), region, options=EditOptions(iterations=3))
    assert set(r["perturb"]) == {"bottom", "top"}
    assert r["perturb"]["top"]["inside_mm"] > 0
    s = r["suite"]
    assert s["edits"] == 6 and s["other_part_edits"] == 3  # the top part's edits
    assert 0.0 <= s["argmax_inside_share"] <= 1.0 and s["region_mm"] >= 0.0
