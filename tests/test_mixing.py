"""Part-mixed training faces (issue 18): blend weights from the template, mixed faces, donors."""

import numpy as np
import pytest
import torch
from synthetic import grid_mesh

from facegen.shape.mixing import blend_weights, mixed_faces, part_mix

BAND = 25.0  # mm; the grid's spacing is 10 mm


@pytest.fixture(scope="module")
def grid():
    verts, _, _ = grid_mesh(12)
    # three parts: bottom rows, top rows split into left and right
    ids = np.where(verts[:, 1] < 55.0, 0, np.where(verts[:, 0] < 0, 1, 2))
    return verts, ids


def test_blend_weights_sum_to_one_and_are_one_deep_inside(grid):
    verts, ids = grid
    w = blend_weights(verts, ids, 3, BAND)
    assert w.shape == (3, len(verts)) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-12)
    for p in range(3):
        inside = ids == p
        others = ~inside
        # distance of each of the part's vertices to the other parts
        d = np.linalg.norm(verts[inside][:, None] - verts[others][None], axis=2).min(1)
        deep = np.nonzero(inside)[0][d > BAND / 2]
        assert deep.size and np.all(w[p, deep] == 1.0)
        far = np.linalg.norm(verts[others][:, None] - verts[inside][None], axis=2).min(1) > BAND / 2
        assert np.all(w[p, np.nonzero(others)[0][far]] == 0.0)
    # every vertex weighs its own part most (its raw weight is >= 1/2, any other's < 1/2)
    assert np.array_equal(w.argmax(0), ids)
    # smooth across a boundary: in the band, both sides share the vertex
    band = (w > 0).sum(0) > 1
    assert band.any() and not band.all()


def test_a_mixed_face_equals_its_donor_inside_each_part(grid):
    verts, ids = grid
    w = blend_weights(verts, ids, 3, BAND)
    rng = np.random.default_rng(0)
    faces = torch.from_numpy(verts[None] + rng.normal(size=(4, len(verts), 3)) * 3.0)
    donors = torch.tensor([[0, 1, 2], [3, 3, 3]])
    mixed = mixed_faces(faces, torch.from_numpy(w), donors)
    for p in range(3):
        away = w[p] == 1.0
        torch.testing.assert_close(mixed[0, away], faces[p, away])
    torch.testing.assert_close(mixed[1], faces[3])  # one donor for every part: that face
    # in the band a mixed vertex is a convex combination of its donors' vertices
    band = (w > 0).sum(0) > 1
    expected = sum(w[p, band, None] * faces[p, band].numpy() for p in range(3))
    np.testing.assert_allclose(mixed[0, band].numpy(), expected, atol=1e-9)


def test_part_mix_replaces_a_share_of_the_batch_from_the_generator_alone(grid):
    verts, ids = grid
    w = torch.from_numpy(blend_weights(verts, ids, 3, BAND)).float()
    faces = torch.from_numpy(verts[None] + np.random.default_rng(1).normal(size=(8, len(verts), 3))).float()
    out = part_mix(faces, w, 0.5, np.random.default_rng([0, 3]))
    again = part_mix(faces, w, 0.5, np.random.default_rng([0, 3]))
    assert torch.equal(out, again)
    changed = (out != faces).any(dim=(1, 2))
    assert int(changed.sum()) <= 4 and int(changed.sum()) >= 3  # a donor set may repeat the face itself
    assert torch.equal(part_mix(faces, w, 0.0, np.random.default_rng(0)), faces)
    with pytest.raises(ValueError):
        blend_weights(verts, ids, 3, 0.0)
