"""The shape model on a tiny grid template: losses, locality by construction, checkpoints,
sampling, training, resume after a kill, and a 2-process DDP run."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from synthetic import tiny_dataset

from facegen.core.errors import BadInputError
from facegen.data import load_dataset
from facegen.shape.load import load_shape_model
from facegen.shape.losses import contrastive_locality, kl_divergence, reconstruction_l1
from facegen.shape.partvae import ShapeModelConfig, build_model
from facegen.shape.sample import latents, sample_faces
from facegen.shape.train import TrainConfig, train_shape

TINY_RECIPE = dict(epochs=3, batch_size=4, warmup_steps=2, checkpoint_minutes=0.0, threads=1)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tiny_dataset(tmp_path_factory.mktemp("tiny"))
    ds = load_dataset(path)
    return ds, ds.template()


@pytest.fixture(scope="module")
def trained(tiny, tmp_path_factory):
    ds, _ = tiny
    out = tmp_path_factory.mktemp("run") / "model"
    train_shape(ds.path, out, config=TrainConfig(**TINY_RECIPE), progress=False)
    return out


def _model(template, kind="part", seed=0):
    torch.manual_seed(seed)
    cfg = ShapeModelConfig(kind=kind, part_names=template.parts.names, latent_per_part=3)
    return build_model(cfg, template, template.verts.astype(np.float32), 5.0)


def test_kl_and_reconstruction_terms():
    mu, logvar = torch.zeros(4, 6), torch.zeros(4, 6)
    assert float(kl_divergence(mu, logvar)) == 0.0
    assert float(kl_divergence(mu + 1, logvar)) == pytest.approx(3.0)  # 0.5 * 6 dims * 1^2
    a = torch.zeros(2, 5, 3)
    assert float(reconstruction_l1(a + 0.5, a)) == pytest.approx(0.5)


def _local_decoder(part_ids, d, leak=0.0):
    """A linear decoder in which sub-latent i moves only part i (plus ``leak`` everywhere)."""
    n = len(part_ids)
    g = torch.Generator().manual_seed(0)
    basis = torch.randn(len(set(part_ids.tolist())) * d, n * 3, generator=g)
    for i in range(basis.shape[0] // d):
        outside = torch.as_tensor(np.repeat(part_ids != i, 3))
        basis[i * d:(i + 1) * d, outside] *= leak
    return lambda z: (z @ basis).view(z.shape[0], n, 3)


@pytest.mark.parametrize("sampled", [False, True])
def test_contrastive_term_is_zero_when_each_sub_latent_stays_in_its_part(tiny, sampled):
    _, template = tiny
    d, pid = 3, template.part_ids
    slices = [slice(i * d, (i + 1) * d) for i in range(2)]
    outside = torch.stack([torch.as_tensor(pid != i, dtype=torch.float32) for i in range(2)])
    z = torch.randn(5, 2 * d)
    parts = torch.tensor([0, 1, 1, 0, 1]) if sampled else None
    local = _local_decoder(pid, d)
    assert float(contrastive_locality(local, z, local(z), slices, outside, parts)) == pytest.approx(0.0, abs=1e-6)
    leaky = _local_decoder(pid, d, leak=0.1)
    assert float(contrastive_locality(leaky, z, leaky(z), slices, outside, parts)) > 0.01


def test_sampled_contrastive_term_estimates_the_full_sum(tiny):
    _, template = tiny
    d, pid = 3, template.part_ids
    slices = [slice(i * d, (i + 1) * d) for i in range(2)]
    outside = torch.stack([torch.as_tensor(pid != i, dtype=torch.float32) for i in range(2)])
    dec = _local_decoder(pid, d, leak=0.3)
    z = torch.randn(400, 2 * d)
    full = float(contrastive_locality(dec, z, dec(z), slices, outside, None, generator=torch.Generator().manual_seed(1)))
    parts = torch.randint(2, (400,), generator=torch.Generator().manual_seed(2))
    est = float(contrastive_locality(dec, z, dec(z), slices, outside, parts, generator=torch.Generator().manual_seed(1)))
    assert est == pytest.approx(full, rel=0.1)


def test_part_encoder_sees_only_its_part(tiny):
    _, template = tiny
    model = _model(template)
    x = torch.zeros(1, template.n_verts, 3, requires_grad=True)
    mu, _ = model.encode_normalized(x)
    assert mu.shape == (1, 6)
    mu[0, :3].sum().backward()  # the 'bottom' sub-latent
    moved = x.grad.abs().sum(2)[0] > 0
    assert moved.any() and not moved[torch.as_tensor(template.part_ids == 1)].any()


def test_global_variant_has_the_same_latent_size(tiny):
    _, template = tiny
    model = _model(template, kind="global")
    mu, logvar = model.encode(torch.as_tensor(template.verts, dtype=torch.float32)[None])
    assert mu.shape == logvar.shape == (1, 6)
    assert model.decode(mu).shape == (1, template.n_verts, 3)


def test_training_learns_and_records_its_run(trained):
    config = json.loads((trained / "config.json").read_text())
    lines = [json.loads(ln) for ln in (trained / "metrics.jsonl").read_text().splitlines()]
    assert [ln["epoch"] for ln in lines] == [1, 2, 3]
    assert lines[-1]["val_mm"] < lines[0]["val_mm"]
    for key in ("architecture", "template", "normalization", "data", "training", "metrics", "torch_version"):
        assert key in config, key
    assert config["metrics"]["final"]["val"]["mean_mm"] == pytest.approx(lines[-1]["val_mm"], rel=1e-5)
    assert set(config["metrics"]["final"]["val"]["parts"]) == {"bottom", "top"}


def test_checkpoint_round_trip(trained, tiny):
    ds, template = tiny
    model = load_shape_model(trained, template)
    z = torch.from_numpy(latents(3, range(4), model.config.latent_size))
    again = load_shape_model(trained, template)
    with torch.no_grad():
        np.testing.assert_array_equal(model.decode(z).numpy(), again.decode(z).numpy())
    assert float(model.std) > 0 and model.mean_face.shape == (template.n_verts, 3)


def test_checkpoint_refusals(trained, tiny, tmp_path):
    _, template = tiny
    bad = tmp_path / "bad"
    shutil.copytree(trained, bad)
    config = json.loads((bad / "config.json").read_text())

    def write(cfg):
        (bad / "config.json").write_text(json.dumps(cfg))

    write({**config, "template": {"hash": "0123456789abcdef"}})
    with pytest.raises(BadInputError, match="trained on template 0123456789abcdef"):
        load_shape_model(bad, template)
    write({**config, "architecture": {**config["architecture"], "latent_per_part": 4}})
    with pytest.raises(BadInputError, match="weights do not match config.json"):
        load_shape_model(bad, template)
    write(config)
    data = (bad / "weights.safetensors").read_bytes()
    (bad / "weights.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInputError, match="damaged or truncated"):
        load_shape_model(bad, template)
    (bad / "weights.safetensors").write_bytes(b"\x80\x04pickle")
    with pytest.raises(BadInputError, match="damaged or truncated"):
        load_shape_model(bad, template)


def test_sampling_is_per_item(trained, tiny):
    _, template = tiny
    model = load_shape_model(trained, template)
    five = sample_faces(model, 5, seed=11)
    tail = sample_faces(model, 2, seed=11, start=3)
    np.testing.assert_allclose(five[3:], tail, atol=1e-5)
    other = sample_faces(model, 1, seed=12)
    assert np.abs(other[0] - five[0]).max() > 1e-3
    np.testing.assert_array_equal(latents(11, [4], 6), latents(11, range(5), 6)[4:])


def _train_cmd(data, out, *extra):
    return [sys.executable, "-m", "facegen", "train", "shape", "--data", str(data), "--out", str(out),
            "--batch-size", "4", "--checkpoint-minutes", "0", *extra]


def test_resume_after_a_kill(tiny, tmp_path):
    ds, _ = tiny
    out = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_train_cmd(ds.path, out, "--epochs", "20"), env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "train_state.json").exists():
        time.sleep(0.2)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (out / "train_state.json").exists(), "no checkpoint within two minutes"
    done = json.loads((out / "train_state.json").read_text())["run"]["epoch"]
    assert 1 <= done < 20
    # A run of 20 epochs resumed with --resume finishes from where it stopped.
    result = subprocess.run(_train_cmd(ds.path, out, "--epochs", "20", "--resume"), env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [ln["epoch"] for ln in lines] == list(range(1, 21))
    assert json.loads((out / "config.json").read_text())["metrics"]["epochs_done"] == 20
    # Without --resume an existing run is not overwritten.
    again = subprocess.run(_train_cmd(ds.path, out, "--epochs", "20"), env=env, capture_output=True, text=True)
    assert again.returncode == 2 and "--resume" in again.stderr


def test_two_process_ddp_run(tiny, tmp_path):
    ds, template = tiny
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29517",
           "-m", "facegen", "train", "shape", "--data", str(ds.path), "--out", str(out),
           "--epochs", "3", "--batch-size", "4", "--checkpoint-minutes", "0"]
    result = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    lines = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [ln["epoch"] for ln in lines] == [1, 2, 3]  # written once, by rank 0
    assert lines[-1]["val_mm"] < lines[0]["val_mm"]
    model = load_shape_model(out, template)
    assert model.decode(torch.zeros(1, model.config.latent_size)).shape == (1, template.n_verts, 3)


def test_eval_recon_reproduces_the_recorded_figures(trained, tiny, tmp_path):
    from click.testing import CliRunner

    from facegen.commands import main

    ds, _ = tiny
    out = tmp_path / "recon.json"
    result = CliRunner().invoke(main, ["eval", "recon", "--model", str(trained), "--data", str(ds.path), "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    recorded = json.loads((trained / "config.json").read_text())["metrics"]["final"]
    assert report["val"]["mean_mm"] == pytest.approx(recorded["val"]["mean_mm"], rel=1e-4)
    assert report["train"]["parts"]["top"] == pytest.approx(recorded["train"]["parts"]["top"], rel=1e-4)
    assert "val" in result.output and "bottom" in result.output


def test_exported_half_model_decodes_like_the_full_one(trained, tiny, tmp_path):
    from facegen.io.checkpoint import export_model

    _, template = tiny
    export_model(trained, tmp_path / "half", half=True)
    full, half = load_shape_model(trained, template), load_shape_model(tmp_path / "half", template)
    z = torch.from_numpy(latents(0, range(3), full.config.latent_size))
    with torch.no_grad():
        diff = (full.decode(z) - half.decode(z)).norm(dim=2).max()
    assert float(diff) < 0.05  # mm
    assert not (tmp_path / "half" / "train_state.json").exists()
    def size(p):
        return (p / "weights.safetensors").stat().st_size

    assert size(tmp_path / "half") < 0.6 * size(trained)


def test_train_refuses_bad_input(tiny, tmp_path):
    from click.testing import CliRunner

    from facegen.commands import main

    ds, _ = tiny
    missing = CliRunner().invoke(main, ["train", "shape", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
    assert missing.exit_code == 3 and "dataset folder not found" in missing.output
    coma = CliRunner().invoke(main, ["train", "shape", "--data", str(ds.path), "--out", str(tmp_path / "o"),
                                     "--kind", "global", "--contrastive", "all"])
    assert coma.exit_code == 2 and "contrastive" in coma.output
    assert not (tmp_path / "o").exists()


def test_standardizing_the_latent_keeps_reconstructions(trained, tiny):
    from facegen.shape.partvae import standardize_latent

    ds, template = tiny
    model = load_shape_model(trained, template)
    x = torch.from_numpy(np.asarray(ds.vertices[:16], dtype=np.float32))
    with torch.no_grad():
        before = model.decode(model.encode(x)[0])
    stats = standardize_latent(model, x)
    with torch.no_grad():
        mu, _ = model.encode(x)
        after = model.decode(mu)
    assert float((after - before).abs().max()) < 1e-3
    np.testing.assert_allclose(mu.mean(0).numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(mu.std(0).numpy(), 1.0, atol=1e-3)
    assert len(stats["std"]) == model.config.latent_size


def test_the_fitted_prior_matches_the_training_latents_and_export_keeps_it(trained, tiny, tmp_path):
    from click.testing import CliRunner

    from facegen.commands import main
    from facegen.io.checkpoint import read_config
    from facegen.shape.partvae import fit_prior
    from facegen.shape.sample import sample_latents

    ds, template = tiny
    model = load_shape_model(trained, template)
    np.testing.assert_array_equal(model.prior_scale.numpy(), np.eye(model.config.latent_size))  # old run: identity
    x = torch.from_numpy(np.asarray(ds.vertices, dtype=np.float32))
    with torch.no_grad():
        before = model.decode(model.encode(x)[0])
    stats = fit_prior(model, x)
    with torch.no_grad():
        mu, _ = model.encode(x)
        assert float((model.decode(mu) - before).abs().max()) < 1e-3
    z = sample_latents(model, 0, range(4000))
    np.testing.assert_allclose(np.cov(z.T), np.cov(mu.numpy().T), atol=0.15)
    np.testing.assert_allclose(z.mean(0), mu.numpy().mean(0), atol=0.1)
    assert 0 <= stats["mean_abs_correlation"] <= stats["max_abs_correlation"] <= 1
    # Face i of a seed is the same whatever else is drawn.
    np.testing.assert_array_equal(sample_latents(model, 5, [3]), sample_latents(model, 5, range(6))[3:4])

    result = CliRunner().invoke(main, ["train", "export", str(trained), str(tmp_path / "m"), "--data", str(ds.path)])
    assert result.exit_code == 0, result.output
    shipped = load_shape_model(tmp_path / "m", template)
    refit = load_shape_model(trained, template)
    fit_prior(refit, x[: len(ds.split(0.2)[0])])  # the export fits on the training split
    np.testing.assert_allclose(shipped.prior_scale.numpy(), refit.prior_scale.numpy(), atol=1e-6)  # kept float32
    assert read_config(tmp_path / "m")["prior"]["faces"] == len(ds.split(0.2)[0])


def test_rotation_mix_keeps_a_gaussian_distribution():
    from facegen.shape.train import rotation_mix

    rng = np.random.default_rng(0)
    n, v = 400, 5
    cov_factor = rng.normal(size=(3 * v, 3 * v))
    mean = rng.normal(size=(v, 3)).astype(np.float32)
    faces = torch.from_numpy((rng.normal(size=(n, 3 * v)) @ cov_factor.T).reshape(n, v, 3).astype(np.float32) + mean)
    batch = np.arange(n)
    mixed = rotation_mix(faces, torch.from_numpy(mean), batch, np.random.default_rng([0, 1]))
    again = rotation_mix(faces, torch.from_numpy(mean), batch, np.random.default_rng([0, 1]))
    assert torch.equal(mixed, again)  # from the generator alone
    assert not torch.isclose(mixed, faces).all(dim=(1, 2)).any()  # every face is a new one
    # Each mixed face lies in the plane of its face and one other around the mean, and two
    # independent Gaussian draws mixed by (cos t, sin t) keep the covariance: compare it with
    # the source faces' over many draws.
    flat = lambda x: (x - torch.from_numpy(mean)).reshape(len(x), -1).double()  # noqa: E731
    many = torch.cat([rotation_mix(faces, torch.from_numpy(mean), batch, np.random.default_rng([0, k]))
                      for k in range(20)])
    c_src, c_mix = torch.cov(flat(faces).T), torch.cov(flat(many).T)
    assert float((c_mix - c_src).norm() / c_src.norm()) < 0.1
    shrunk = 0.5 * (flat(faces[:-1]) + flat(faces[1:]))  # a plain average would shrink it by half
    assert float(torch.cov(shrunk.T).norm() / c_src.norm()) < 0.7


def test_training_with_rotation_augment_records_it(tiny, tmp_path):
    from facegen.core.errors import BadInputError as Bad

    ds, _ = tiny
    out = tmp_path / "rot"
    final = train_shape(ds.path, out, config=TrainConfig(**TINY_RECIPE, augment="rotate"), progress=False)
    plain = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert final["val_mm"] < plain["val_mm"]  # it learns from the mixed faces
    assert json.loads((out / "config.json").read_text())["training"]["augment"] == "rotate"
    with pytest.raises(Bad, match="augment"):
        TrainConfig(augment="mirror")
