"""Byte identity: item i of a texture sample depends only on (seed, i), whatever the batch size,
the start index or torch's thread count (issue 20: `texture sample --count 1` and `--count 2`
gave different bytes for item 0)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from facegen.texture.sample import load_texture_gan, sample_encoded

sys.path.insert(0, str(Path(__file__).parent))
from test_texture_cli import run, save_tiny_upscaler  # noqa: E402
from test_texture_gan import save_tiny_gan  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "texture-gan"


def test_texture_sample_item_bytes_do_not_depend_on_count(tmp_path):
    gan, up = save_tiny_gan(tmp_path / "gan"), save_tiny_upscaler(tmp_path / "up")
    for count in (1, 2, 5):
        r = run("texture", "sample", "--count", count, "--seed", 3, "--out", tmp_path / f"n{count}", "--model", gan,
                "--upscaler", up)
        assert r.exit_code == 0, r.output
    first = (tmp_path / "n1" / "albedo_3_00000.png").read_bytes()
    assert (tmp_path / "n2" / "albedo_3_00000.png").read_bytes() == first
    assert (tmp_path / "n5" / "albedo_3_00000.png").read_bytes() == first
    assert (tmp_path / "n5" / "albedo_3_00001.png").read_bytes() == (tmp_path / "n2" / "albedo_3_00001.png").read_bytes()


def test_shipped_generator_items_are_identical_across_batches_starts_and_threads():
    G = load_texture_gan(SHIPPED)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        a = sample_encoded(G, 4, seed=11, batch=4)
        torch.set_num_threads(1)
        b = sample_encoded(G, 1, seed=11, start=2, batch=1)
        c = sample_encoded(G, 3, seed=11, batch=2)
    finally:
        torch.set_num_threads(before)
    assert torch.get_num_threads() == before
    assert np.array_equal(a[2], b[0])  # exactly, not to rounding
    assert np.array_equal(a[:3], c)
    assert not np.array_equal(a[0], a[1])


def test_skin_parameter_pipeline_items_are_identical_across_counts():
    from facegen.texture.sample import load_upscaler

    models = Path(__file__).resolve().parents[1] / "models"
    G = load_texture_gan(models / "texture-param-gan")
    stage = load_upscaler(models / "texture-detail-x8")
    two = sample_encoded(G, 2, seed=4, upscaler=stage)
    one = sample_encoded(G, 1, seed=4, start=1, upscaler=stage)
    assert two.shape == (2, 1024, 2048, 3)
    assert np.array_equal(two[1], one[0])
