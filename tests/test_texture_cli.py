"""The texture commands through click's CliRunner: data albedo, import-albedo, texture sample,
train texture / upscaler, eval texture; exit codes, named files, nothing half-written."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from facegen.commands.texture import register
from facegen.io.checkpoint import save_checkpoint
from facegen.io.images import read_image, write_image
from facegen.texture.pixels import from_srgb8
from facegen.texture.upscaler import Upscaler, UpscalerConfig

sys.path.insert(0, str(Path(__file__).parent))
from test_texture_gan import fake_albedo_set, save_tiny_gan  # noqa: E402

TINY_UP = UpscalerConfig(scale=2, features=8, blocks=1, rdb_per_block=1, dense_layers=1, growth=4, up_features=8)




def make_cli() -> click.Group:
    """A fresh root with the three groups the real CLI has, so tests do not change facegen.commands.main.main."""

    @click.group()
    def root():
        """test root"""

    for name in ("data", "train", "eval"):
        root.add_command(click.Group(name))
    register(root)
    return root


def run(*args):
    return CliRunner().invoke(make_cli(), [str(a) for a in args], catch_exceptions=False)


def save_tiny_upscaler(folder):
    torch.manual_seed(0)
    save_checkpoint(folder, Upscaler(TINY_UP).state_dict(), {"kind": "texture-upscaler", "upscaler": TINY_UP.to_json()})
    return folder


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_register_adds_every_command_and_each_has_help():
    root = make_cli()
    assert {"albedo", "import-albedo"} <= set(root.commands["data"].commands)
    assert {"texture", "upscaler"} <= set(root.commands["train"].commands)
    assert "texture" in root.commands["eval"].commands
    assert "sample" in root.commands["texture"].commands
    for path in (["data", "albedo"], ["data", "import-albedo"], ["train", "texture"], ["train", "upscaler"],
                 ["eval", "texture"], ["texture", "sample"]):
        r = CliRunner().invoke(root, path + ["--help"])
        assert r.exit_code == 0 and "Examples:" in r.output, path


def test_register_on_the_real_cli():
    from facegen.commands import main

    register(main)
    assert "sample" in main.commands["texture"].commands


# ---------------------------------------------------------------------------------------------
# data albedo / import-albedo


def test_data_albedo_writes_a_set_with_a_training_stack(template, tmp_path):
    r = run("data", "albedo", "--count", 2, "--seed", 3, "--size", 16, "--train-size", 8, "--out", tmp_path / "a")
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "a" / "albedo.json").read_text())
    assert meta["tile_px"] == 16 and meta["stacks"] == {"8": "train_8.npy"}
    stack = np.load(tmp_path / "a" / "train_8.npy", allow_pickle=False)
    assert stack.shape == (2, 8, 16, 3) and stack.dtype == np.uint8
    assert read_image(tmp_path / "a" / "albedo_3_1.png").shape == (16, 32, 3)
    # Item i depends only on (seed, i); an existing folder is refused (exit 4) and kept.
    r = run("data", "albedo", "--count", 3, "--seed", 3, "--size", 16, "--train-size", 8, "--out", tmp_path / "b")
    assert r.exit_code == 0
    for i in range(2):
        assert (tmp_path / "a" / f"albedo_3_{i}.png").read_bytes() == (tmp_path / "b" / f"albedo_3_{i}.png").read_bytes()
    assert np.array_equal(np.load(tmp_path / "b" / "train_8.npy")[:2], stack)
    r = run("data", "albedo", "--count", 1, "--size", 16, "--train-size", 8, "--out", tmp_path / "a")
    assert r.exit_code == 4 and "already exists" in r.output
    assert json.loads((tmp_path / "a" / "albedo.json").read_text())["count"] == 2


def test_data_albedo_refuses_a_training_size_above_the_tile(template, tmp_path):
    r = run("data", "albedo", "--count", 1, "--size", 16, "--train-size", 32, "--out", tmp_path / "a")
    assert r.exit_code == 2 and "train_px" in r.output
    assert not (tmp_path / "a").exists() and leftovers(tmp_path) == []


def test_import_albedo_png_and_exr(template, tmp_path):
    src = tmp_path / "studio"
    src.mkdir()
    rng = np.random.default_rng(0)
    png = rng.integers(0, 256, (16, 32, 3), dtype=np.uint8)
    exr = rng.uniform(0, 1, (16, 32, 3)).astype(np.float16)
    write_image(src / "a.png", png)
    write_image(src / "b.exr", exr)
    r = run("data", "import-albedo", src, "--out", tmp_path / "set", "--train-size", 8)
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "set" / "albedo.json").read_text())
    assert meta["count"] == 2 and meta["tile_px"] == 16 and meta["stacks"] == {"8": "train_8.npy"}
    assert np.array_equal(read_image(tmp_path / "set" / "albedo_import_0.png"), png)


@pytest.mark.parametrize("case", ["wrong_size", "wrong_layout", "corrupt", "truncated", "missing_folder", "too_small"])
def test_import_albedo_refuses_bad_input_naming_the_file(template, tmp_path, case):
    src = tmp_path / "studio"
    src.mkdir()
    write_image(src / "a.png", np.zeros((16, 32, 3), np.uint8))
    bad, code = "b.png", 2
    args = ["--train-size", 8]
    if case == "wrong_size":
        write_image(src / "b.png", np.zeros((32, 64, 3), np.uint8))
    elif case == "wrong_layout":
        write_image(src / "b.png", np.zeros((32, 32, 3), np.uint8))
    elif case == "corrupt":
        (src / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    elif case == "truncated":
        write_image(src / "b.png", np.random.default_rng(0).integers(0, 256, (16, 32, 3), dtype=np.uint8))
        data = (src / "b.png").read_bytes()
        (src / "b.png").write_bytes(data[: len(data) // 2])
    elif case == "missing_folder":
        src, bad, code = tmp_path / "nowhere", "nowhere", 3
    elif case == "too_small":
        bad, args = "a.png", ["--train-size", 32]
    r = run("data", "import-albedo", src, "--out", tmp_path / "set", *args)
    assert r.exit_code == code, r.output
    errors = [line for line in r.output.replace("\r", "\n").splitlines() if line.startswith("facegen: error:")]
    assert len(errors) == 1 and bad in errors[0], r.output
    assert not (tmp_path / "set").exists() and leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# texture sample


def test_texture_sample_png_and_exr_round_trip_and_determinism(tmp_path):
    gan, up = save_tiny_gan(tmp_path / "gan"), save_tiny_upscaler(tmp_path / "up")
    r = run("texture", "sample", "--count", 2, "--seed", 5, "--out", tmp_path / "a", "--model", gan,
            "--upscaler", up, "--exr")
    assert r.exit_code == 0, r.output
    png = read_image(tmp_path / "a" / "albedo_5_00001.png")
    exr = read_image(tmp_path / "a" / "albedo_5_00001.exr")
    assert png.dtype == np.uint8 and png.shape == (32, 64, 3)
    assert exr.dtype == np.float32 and exr.shape == (32, 64, 3)
    assert np.abs(from_srgb8(png) - exr).max() < 0.01  # EXR is linear, PNG sRGB, same map
    manifest = json.loads((tmp_path / "a" / "samples.json").read_text())
    assert manifest["files"][-1] == "albedo_5_00001.exr" and manifest["width"] == 64
    r = run("texture", "sample", "--count", 3, "--seed", 5, "--out", tmp_path / "b", "--model", gan, "--upscaler", up)
    assert r.exit_code == 0
    assert np.abs(read_image(tmp_path / "b" / "albedo_5_00001.png").astype(int) - png.astype(int)).max() <= 1
    r = run("texture", "sample", "--count", 1, "--out", tmp_path / "c", "--model", gan, "--no-upscaler")
    assert r.exit_code == 0 and read_image(tmp_path / "c" / "albedo_0_00000.png").shape == (16, 32, 3)


def test_texture_sample_errors(tmp_path):
    gan, up = save_tiny_gan(tmp_path / "gan"), save_tiny_upscaler(tmp_path / "up")
    r = run("texture", "sample", "--count", 1, "--out", tmp_path / "o", "--model", tmp_path / "none", "--no-upscaler")
    assert r.exit_code == 3 and "none" in r.output
    r = run("texture", "sample", "--count", 1, "--out", tmp_path / "o", "--model", up, "--no-upscaler")
    assert r.exit_code == 2 and "config.json" in r.output and "kind" in r.output
    (tmp_path / "file").write_text("x")
    r = run("texture", "sample", "--count", 1, "--out", tmp_path / "file", "--model", gan, "--no-upscaler")
    assert r.exit_code == 2 and "file" in r.output  # click refuses a file for a folder
    r = run("texture", "sample", "--count", 1, "--out", tmp_path / "file" / "sub", "--model", gan, "--no-upscaler")
    assert r.exit_code == 4 and "file/sub" in r.output  # cannot be written: exit 4, the path named
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# train / eval


def test_train_commands_dry_run_and_tiny_runs(tmp_path):
    data = fake_albedo_set(tmp_path / "set", count=4, tile_px=16, stack_px=16)
    r = run("train", "texture", "--data", data, "--out", tmp_path / "g", "--dry-run")
    assert r.exit_code == 0 and json.loads(r.output)["gan"]["height"] == 128 and not (tmp_path / "g").exists()
    r = run("train", "texture", "--data", data, "--out", tmp_path / "g", "--height", 16, "--latent", 8,
            "--mapping-layers", 1, "--channel-base", 64, "--channel-max", 8, "--kimg", 0.008, "--batch-size", 4)
    assert r.exit_code == 0, r.output
    assert (tmp_path / "g" / "weights.safetensors").exists()
    r = run("train", "texture", "--data", data, "--out", tmp_path / "g", "--height", 16, "--kimg", 0.008)
    assert r.exit_code == 2 and "--resume" in r.output
    r = run("train", "upscaler", "--data", data, "--out", tmp_path / "u", "--scale", 2, "--features", 8, "--blocks", 1,
            "--steps", 2, "--batch-size", 2, "--crop", 16)
    assert r.exit_code == 0, r.output
    r = run("train", "upscaler", "--data", tmp_path / "none", "--out", tmp_path / "u2", "--steps", 1)
    assert r.exit_code == 3 and "none" in r.output


def test_eval_texture_reports_every_measure(template, tmp_path):
    r = run("data", "albedo", "--count", 4, "--seed", 0, "--size", 32, "--train-size", 16, "--out", tmp_path / "train")
    assert r.exit_code == 0
    r = run("data", "albedo", "--count", 3, "--seed", 1, "--size", 32, "--train-size", 16, "--out", tmp_path / "held")
    gan, up = save_tiny_gan(tmp_path / "gan"), save_tiny_upscaler(tmp_path / "up")
    r = run("eval", "texture", "--model", gan, "--upscaler", up, "--data", tmp_path / "train", "--heldout",
            tmp_path / "held", "--count", 4, "--upscaler-maps", 1, "--json", tmp_path / "e.json",
            "--picture", tmp_path / "e.png")
    assert r.exit_code == 0, r.output
    body = json.loads((tmp_path / "e.json").read_text())
    assert {"fid_features", "fid_region_lab", "tones", "nearest_train", "seams", "upscaler", "kid_features",
            "gamut"} <= set(body)
    assert "full_res" not in body  # 32-px tiles hold no 64-px patches: left out, not faked
    assert "KID (features)" in r.output and "out-of-gamut skin" in r.output
    assert read_image(tmp_path / "e.png").dtype == np.uint8
