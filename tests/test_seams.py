"""Seam blending (atlas.blend_seams): a network's atlas made continuous across UV seams, while a
map that is already continuous barely changes."""

import numpy as np
import pytest

from facegen.texture import atlas
from facegen.texture.evaluate import seam_report


@pytest.fixture(scope="module")
def islands(template):
    """A 128 px atlas with a different flat colour on every island (seams as bad as they get)."""
    px = 128
    tm = atlas.texel_map(template, px, 0)
    # One colour per UV-connected island: label the islands by flood fill over the texel map.
    from scipy import ndimage

    covered = np.zeros(px * 2 * px, bool)
    covered[tm.index] = True
    labels, n = ndimage.label(covered.reshape(px, 2 * px))
    colours = np.random.default_rng(1).random((n + 1, 3)).astype(np.float32)
    labels = ndimage.grey_dilation(labels, size=3)  # a little gutter in each island's colour
    assert n >= 2  # the face and head tiles at least
    return colours[labels]


def test_blending_closes_the_seams_of_a_patchwork(template, islands):
    before = seam_report(template, islands[None])["seam_jump"]
    out = atlas.blend_seams(islands, template)
    after = seam_report(template, np.clip(out, 0, 1)[None])["seam_jump"]
    assert before > 10 and after < 0.05 * before, (before, after)
    assert out.shape == islands.shape and out.dtype == np.float32
    np.testing.assert_array_equal(out, atlas.blend_seams(islands, template))  # deterministic
    # Far from every seam nothing moves.
    moved = np.abs(out - islands).max(-1)
    assert (moved == 0).mean() > 0.5


def test_a_continuous_map_barely_changes(template):
    px = 128
    tm = atlas.texel_map(template, px, 2)
    # Colour from the 3D position: continuous across every seam by construction.
    pos = (tm.positions - tm.positions.min(0)) / np.ptp(tm.positions, 0)
    img = np.full((px * 2 * px, 3), 0.5, np.float32)
    img[tm.index] = pos
    img = img.reshape(px, 2 * px, 3)
    out = atlas.blend_seams(img, template)
    assert np.abs(out - img).max() < 0.05
