"""Issue 20's real-real floors (texture/evaluate.py): a source that is the training distribution
scores at its floor.

The benchmark's procedural source (the painter that made the sets) scored 7.7x its floor on the
atlas Fréchet distance: not a processing difference (its maps are byte-identical to the sets'
stacks, checked here) but a floor of one draw of 48 training maps, in a measure whose mean term
swings 10x between such draws. The floor is now a distribution over many draws.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from facegen.texture import from_srgb8, write_albedo_set
from facegen.texture.evaluate import floor_subsets, frechet_distance, frechet_report, texture_report

ROOT = Path(__file__).resolve().parents[1]
TILE, LOW = 32, 16


def _texture_sources():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("texture_sources", ROOT / "benchmarks" / "texture_sources.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def small_sets(template, tmp_path_factory):
    """80 training maps (seed 0) and 30 held-out maps (seed 1), 32 px tiles, 16 px stacks."""
    root = tmp_path_factory.mktemp("floor")
    train = write_albedo_set(template, 80, 0, root / "train", tile_px=TILE, train_px=LOW, progress=False)
    held = write_albedo_set(template, 30, 1, root / "held", tile_px=TILE, train_px=LOW, progress=False)
    return train, held


def test_the_procedural_source_is_made_as_the_stacks_are(template, small_sets):
    train, _ = small_sets
    low8, full, _ = _texture_sources().procedural_maps(template, 0, 4, 2, tile_px=TILE, low_px=LOW)
    assert low8.dtype == np.uint8
    assert np.array_equal(low8, np.asarray(train.stack(LOW))[:4])  # the very bytes of the stack
    for i, img in enumerate(full):
        assert np.array_equal(img, train.image(i))  # and of the stored PNGs


def _features(rng, n, d_tone=40, d_other=20):
    """Atlas-like features: one tone copied (with noise) into d_tone dimensions, plus others."""
    tone = rng.random(n)[:, None]
    return np.concatenate([-47.0 * tone + rng.normal(0, 3.0, (n, d_tone)), rng.normal(0, 1.0, (n, d_other))], 1)


def test_the_floor_is_a_distribution_not_one_draw():
    rng = np.random.default_rng(0)
    train, held = _features(rng, 160), _features(rng, 50)
    n = 16
    one_draw = [frechet_distance(train[floor_subsets(len(train), n, 1, s)[0]], held) for s in range(20)]
    assert max(one_draw) > 3 * min(one_draw)  # why one draw is no floor
    floors = [frechet_report(_features(rng, n), train, held, floor_subsets(len(train), n, 128, s))
              ["floor_train_vs_heldout"] for s in range(5)]
    assert max(floors) < 1.3 * min(floors)
    # fresh sets of the same distribution: at the floor, typically mid-distribution
    reps = [frechet_report(_features(rng, n), train, held, floor_subsets(len(train), n, 128, 0)) for _ in range(24)]
    ratios = [r["generated_vs_heldout"] / r["floor_train_vs_heldout"] for r in reps]
    assert 1 / 1.5 < np.median(ratios) < 1.5
    assert 0.3 < np.mean([r["generated_percentile"] for r in reps]) < 0.7
    r = reps[0]
    assert r["floor_p5"] <= r["floor_train_vs_heldout"] <= r["floor_p95"] and r["floor_draws"] == 128
    assert r["floor_n"] == n and set(r["mean_term"]) == {"generated", "floor"}


def test_training_maps_through_the_source_path_score_at_the_floor(template, small_sets):
    train_set, held_set = small_sets
    train = from_srgb8(np.asarray(train_set.stack(LOW)))
    held = from_srgb8(np.asarray(held_set.stack(LOW)))
    low8, _, _ = _texture_sources().procedural_maps(template, 0, 80, 0, tile_px=TILE, low_px=LOW)
    ratios, region_ratios, pct = [], [], []
    for k in range(8):  # eight disjoint groups of 10 training maps, repainted by the source path
        q = texture_report(template, from_srgb8(low8[10 * k: 10 * k + 10]), train, held, seed=0, floor_draws=64)
        for key, out in (("fid_features", ratios), ("fid_region_lab", region_ratios)):
            f = q[key]
            assert f["floor_draws"] == 64 and f["floor_n"] == 10
            out.append(f["generated_vs_heldout"] / f["floor_train_vs_heldout"])
            pct.append(f["generated_percentile"])
        assert "floor_p95" in q["kid_features"] and "heldout_mean_deg" in q["tones"]
    # one group alone may sit at 3x its floor's median (so may 48 maps at 128 px): the groups together do not
    assert 1 / 1.5 < np.median(ratios) < 1.5
    assert 1 / 1.5 < np.median(region_ratios) < 1.5
    assert 0.3 < np.mean(pct) < 0.7
