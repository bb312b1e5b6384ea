"""Mesh hierarchy: Laplacians, decimation, down/up matrices, sub-meshes, the on-disk cache.

Synthetic meshes (an icosphere, an open grid) run everywhere; the ICT template tests skip
when the kit is not installed.
"""

from __future__ import annotations

import math
import os
import types

import numpy as np
import pytest
import scipy.sparse as sp

from facegen.core.errors import BadInputError, MissingInputError
from facegen.meshops import (
    adjacency_from_tris,
    build_hierarchy,
    cache_key,
    decimate,
    edges_from_tris,
    hierarchy_for_template,
    normalized_laplacian,
    part_hierarchies,
    scaled_laplacian,
    submesh,
)
from facegen.meshops import hierarchy as hierarchy_module
from facegen.meshops.geometry import closest_point_barycentric
from facegen.meshops.shapes import grid, icosphere
from facegen.template.parts import Parts

# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def sphere():
    return icosphere(3)  # 642 vertices, 1280 triangles, closed


@pytest.fixture(scope="module")
def sphere_h(sphere):
    return build_hierarchy(*sphere)


@pytest.fixture(scope="module")
def grid_h():
    return build_hierarchy(*grid(24, 20))  # 480 vertices, open, with a border


@pytest.fixture(scope="module")
def template():
    from facegen.io import kit
    from facegen.template import load_template

    try:
        kit.find_kit()
    except MissingInputError as e:
        pytest.skip(f"ICT-FaceKit not installed, template tests skipped: {e}")
    return load_template()


@pytest.fixture(scope="module")
def template_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("facegen-cache")


@pytest.fixture(scope="module")
def template_h(template, template_cache):
    return hierarchy_for_template(template, (2, 2), cache=template_cache)


def fake_template(name_hash: str = "0123456789abcdef"):
    """A stand-in for facegen.template.Template on a 24 x 20 grid: three parts, one of them
    two disconnected pieces (left and right strips), like the template's paired parts."""
    verts, tris = grid(24, 20)
    x = verts[:, 0]
    part_ids = np.where((x < 5) | (x > 18), 1, np.where(verts[:, 1] < 10, 0, 2))
    parts = Parts(names=("middle_low", "sides", "middle_high"), paired=(False, True, False), part_ids=part_ids)
    return types.SimpleNamespace(verts=verts, tris=tris, adjacency=adjacency_from_tris(tris, len(verts)),
                                 parts=parts, hash=name_hash)


def assert_hierarchy_sound(h, factors=(2, 2)):
    """Shapes, D selecting vertices, U barycentric, Laplacian symmetric: the invariants."""
    assert len(h.levels) == len(factors) + 1 and len(h.down) == len(h.up) == len(factors)
    for i, f in enumerate(factors):
        n_fine, n_coarse = h.sizes[i], h.sizes[i + 1]
        assert n_coarse == int(np.ceil(n_fine / f))
        d, u = h.down[i], h.up[i]
        assert d.shape == (n_coarse, n_fine) and u.shape == (n_fine, n_coarse)
        # D: each row a single 1, distinct columns, coarse positions = selected fine positions.
        assert np.array_equal(np.diff(d.indptr), np.ones(n_coarse)) and np.all(d.data == 1.0)
        assert len(np.unique(d.indices)) == n_coarse
        np.testing.assert_array_equal(d @ h.levels[i].verts, h.levels[i + 1].verts)
        # U: non-negative rows summing to 1, at most 3 entries, exact identity on kept vertices.
        assert u.data.min() >= 0.0
        np.testing.assert_allclose(np.asarray(u.sum(axis=1)).ravel(), 1.0, atol=1e-12)
        assert np.diff(u.indptr).max() <= 3
        assert (d @ u - sp.identity(n_coarse, format="csr")).count_nonzero() == 0
        tris = h.levels[i + 1].tris
        assert tris.min() >= 0 and tris.max() < n_coarse
    for level in h.levels:
        lap = level.laplacian
        assert lap.shape == (level.n_verts, level.n_verts)
        assert (lap != lap.T).nnz == 0, "scaled Laplacian must be exactly symmetric"
        assert 0.0 < level.lambda_max <= 2.0


# ---------------------------------------------------------------- Laplacian

def test_normalized_laplacian_of_a_path_by_hand():
    # Path 0 - 1 - 2: degrees 1, 2, 1; off-diagonals -1/sqrt(2); bipartite, so lambda_max = 2.
    adj = sp.csr_matrix(np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=float))
    s = 1 / np.sqrt(2)
    expected = np.array([[1, -s, 0], [-s, 1, -s], [0, -s, 1]])
    np.testing.assert_allclose(normalized_laplacian(adj).toarray(), expected, atol=1e-15)
    scaled, lam = scaled_laplacian(adj)
    assert lam == 2.0
    np.testing.assert_allclose(scaled.toarray(), expected - np.eye(3), atol=1e-15)


def test_isolated_vertex_gets_unit_laplacian_row():
    adj = sp.csr_matrix(np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=float))
    lap = normalized_laplacian(adj).toarray()
    np.testing.assert_array_equal(lap[2], [0, 0, 1])


@pytest.mark.parametrize("mesh", ["sphere", "grid"])
def test_scaled_laplacian_spectrum_in_unit_interval(mesh):
    verts, tris = icosphere(2) if mesh == "sphere" else grid(12, 9)
    scaled, lam = scaled_laplacian(adjacency_from_tris(tris, len(verts)))
    dense = scaled.toarray()
    assert np.array_equal(dense, dense.T)
    eig = np.linalg.eigvalsh(dense)
    assert eig.min() >= -1 - 1e-12 and eig.max() <= 1 + 1e-12, (eig.min(), eig.max())
    # lambda_max is the true largest eigenvalue rounded up by < 1e-6: the top reaches ~1.
    assert eig.max() > 1 - 1e-5
    assert scaled.indices.dtype == np.int32


def test_edges_from_tris_are_unique_and_ordered():
    edges = edges_from_tris(np.array([[0, 1, 2], [2, 1, 3]]))
    np.testing.assert_array_equal(edges, [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]])


# ---------------------------------------------------------------- geometry

def test_closest_point_barycentric_regions():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    points = np.array([
        [0.25, 0.25, 5.0],   # above the interior: projects straight down
        [-1.0, -1.0, 0.0],   # beyond corner a
        [3.0, -0.5, 0.0],    # beyond corner b
        [0.5, -2.0, 1.0],    # beyond edge ab, at its middle
        [1.0, 1.0, 0.0],     # beyond edge bc, at its middle
    ])
    n = len(points)
    w = closest_point_barycentric(points, np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.tile(c, (n, 1)))
    expected = [[0.5, 0.25, 0.25], [1, 0, 0], [0, 1, 0], [0.5, 0.5, 0], [0, 0.5, 0.5]]
    np.testing.assert_allclose(w, expected, atol=1e-12)


# ---------------------------------------------------------------- decimation and matrices

def test_decimate_hits_the_vertex_count_exactly(sphere):
    verts, tris = sphere
    dec = decimate(verts, tris, 321)
    assert len(dec.kept) == 321 and np.all(np.diff(dec.kept) > 0)
    np.testing.assert_array_equal(dec.owner[dec.kept], np.arange(321))
    assert dec.owner.min() >= 0 and dec.owner.max() < 321
    # Closed sphere stays closed: Euler characteristic V - E + F = 2.
    n_edges = len(edges_from_tris(dec.tris))
    assert 321 - n_edges + len(dec.tris) == 2


def test_sphere_hierarchy_invariants(sphere_h):
    assert sphere_h.sizes == (642, 321, 161)
    assert_hierarchy_sound(sphere_h)


def test_grid_hierarchy_invariants(grid_h):
    assert grid_h.sizes == (480, 240, 120)
    assert_hierarchy_sound(grid_h)


def test_other_factors():
    h = build_hierarchy(*icosphere(2), factors=(4,))
    assert h.sizes == (162, 41)
    assert_hierarchy_sound(h, factors=(4,))


def test_down_up_of_smooth_fields_on_the_sphere(sphere_h):
    # Measured: positions rms 0.0053, max 0.023 (unit sphere; only chord sag is lost);
    # sin(2 x) rms 0.012, max 0.057 (field range 2).
    fine = sphere_h.levels[0].verts
    for field, rms_bound, max_bound in [(fine, 0.01, 0.05), (np.sin(2.0 * fine), 0.025, 0.1)]:
        err = sphere_h.up[0] @ (sphere_h.down[0] @ field) - field
        rms, worst = np.sqrt((err ** 2).mean()), np.abs(err).max()
        assert rms < rms_bound and worst < max_bound, (rms, worst)


def test_down_up_keeps_a_flat_patch_flat(grid_h):
    fine = grid_h.levels[0].verts
    back = grid_h.up[0] @ (grid_h.down[0] @ fine)
    assert np.abs(back[:, 2]).max() == 0.0
    # Interior vertices land where they were up to round-off; only the border (where the
    # coarse outline cuts corners) moves. Measured rms 0.031 at spacing 1.
    assert np.sqrt(((back - fine) ** 2).mean()) < 0.06


def test_build_is_reproducible(sphere):
    one, two = build_hierarchy(*sphere).to_arrays(), build_hierarchy(*sphere).to_arrays()
    assert one.keys() == two.keys()
    for key in one:
        assert np.array_equal(one[key], two[key]), key


@pytest.mark.parametrize("factors", [(1,), (0.5, 2), ("x",), (float("nan"),)])
def test_bad_factors_are_refused(sphere, factors):
    with pytest.raises(BadInputError):
        build_hierarchy(*sphere, factors=factors)


def test_too_many_levels_are_refused():
    with pytest.raises(BadInputError, match="cannot be down-sampled"):
        build_hierarchy(*icosphere(0), factors=(2, 2, 2))


def test_bad_mesh_is_refused():
    verts, tris = icosphere(1)
    with pytest.raises(BadInputError):
        build_hierarchy(verts, tris + len(verts))
    with pytest.raises(BadInputError):
        build_hierarchy(verts[:, :2], tris)


# ---------------------------------------------------------------- sub-meshes

def test_submesh_keeps_inside_triangles_only():
    verts, tris = grid(4, 3)  # vertex i + 4 j
    sub = submesh(verts, tris, [5, 1, 0, 4])  # the square of vertices 0 1 4 5, unsorted
    np.testing.assert_array_equal(sub.vertex_ids, [0, 1, 4, 5])
    np.testing.assert_array_equal(sub.verts, verts[[0, 1, 4, 5]])
    assert len(sub.tris) == 2
    assert set(sub.vertex_ids[sub.tris].ravel()) == {0, 1, 4, 5}
    local = sub.local_index(len(verts))
    assert local[5] == 3 and local[2] == -1
    with pytest.raises(BadInputError):
        submesh(verts, tris, [0, 99])


def test_two_piece_part_hierarchy():
    fake = fake_template()
    h = build_hierarchy(*_sub(fake, "sides"), factors=(2, 2))
    assert_hierarchy_sound(h)
    # No up-sampling weight crosses between the two pieces (left x < 5, right x > 18).
    fine_left = h.levels[0].verts[:, 0] < 12
    coarse_left = h.levels[1].verts[:, 0] < 12
    u = h.up[0].tocoo()
    assert np.array_equal(fine_left[u.row], coarse_left[u.col])


def _sub(fake, name):
    sub = submesh(fake.verts, fake.tris, fake.parts.vertices(name))
    return sub.verts, sub.tris


# ---------------------------------------------------------------- cache

def test_cache_key_depends_on_every_input():
    base = cache_key("0123456789abcdef", (2, 2))
    assert base == cache_key("0123456789abcdef", [2.0, 2.0])
    others = {cache_key("0123456789abcdef", (2, 3)), cache_key("0123456789abcdef", (2,)),
              cache_key("fedcba9876543210", (2, 2)), cache_key("0123456789abcdef", (2, 2), "nose")}
    assert base not in others and len(others) == 4


def test_cache_writes_once_and_reuses(tmp_path, monkeypatch):
    fake = fake_template()
    first = hierarchy_for_template(fake, (2, 2), cache=tmp_path)
    files = list((tmp_path / "hierarchy").glob("*.npz"))
    assert len(files) == 1 and not list((tmp_path / "hierarchy").glob("*.tmp"))
    with np.load(files[0], allow_pickle=False) as npz:  # plain arrays, no pickles
        assert str(npz["key"]) == cache_key(fake.hash, (2, 2))

    def refuse(*args, **kwargs):
        raise AssertionError("the cache should have been used")

    monkeypatch.setattr(hierarchy_module, "build_hierarchy", refuse)
    second = hierarchy_for_template(fake, (2, 2), cache=tmp_path)
    a, b = first.to_arrays(), second.to_arrays()
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    with pytest.raises(AssertionError, match="cache"):
        hierarchy_for_template(fake, (2, 3), cache=tmp_path)  # another factor: another key


def test_cache_env_variable_and_default(tmp_path, monkeypatch):
    monkeypatch.setenv("FACEGEN_CACHE", str(tmp_path / "env-cache"))
    assert hierarchy_module.cache_dir() == tmp_path / "env-cache"
    hierarchy_for_template(fake_template(), (2,))
    assert len(list((tmp_path / "env-cache" / "hierarchy").glob("*.npz"))) == 1
    monkeypatch.delenv("FACEGEN_CACHE")
    assert hierarchy_module.cache_dir() == hierarchy_module.Path.home() / ".cache" / "facegen"


def test_corrupt_cache_file_is_rebuilt(tmp_path):
    fake = fake_template()
    good = hierarchy_for_template(fake, (2,), cache=tmp_path)
    (path,) = (tmp_path / "hierarchy").glob("*.npz")
    path.write_bytes(b"not a zip file")
    again = hierarchy_for_template(fake, (2,), cache=tmp_path)
    assert np.array_equal(again.up[0].toarray(), good.up[0].toarray())
    with np.load(path, allow_pickle=False) as npz:
        assert "up0.data" in npz.files


def test_unwritable_cache_only_warns(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would go")
    with pytest.warns(UserWarning, match="not cached"):
        h = hierarchy_for_template(fake_template(), (2,), cache=blocker)
    assert h.sizes == (480, 240)


def test_part_hierarchies_of_a_fake_template(tmp_path):
    fake = fake_template()
    parts = part_hierarchies(fake, (2, 2), cache=tmp_path)
    assert list(parts) == list(fake.parts.names)
    for name, h in parts.items():
        np.testing.assert_array_equal(h.vertex_ids, fake.parts.vertices(name))
        np.testing.assert_array_equal(h.levels[0].verts, fake.verts[h.vertex_ids])
        assert_hierarchy_sound(h)
    assert len(list((tmp_path / "hierarchy").glob("*.npz"))) == 3


# ---------------------------------------------------------------- the ICT template

def test_template_hierarchy(template, template_h):
    n = template.n_verts
    assert template_h.sizes == (n, math.ceil(n / 2), math.ceil(math.ceil(n / 2) / 2))  # 11248, 5624, 2812
    assert_hierarchy_sound(template_h)
    np.testing.assert_array_equal(template_h.vertex_ids, np.arange(n))
    # Level 0 filters on the quad edges (mirror symmetric), which form a bipartite graph.
    lap0 = template_h.levels[0].laplacian
    assert template_h.levels[0].lambda_max == 2.0
    assert lap0.nnz == template.adjacency.nnz


def test_template_down_up_error(template_h):
    # Measured on the ICT skin (mean edge 3.9 mm): mean 0.049 mm, rms 0.096, 99th percentile
    # 0.33 mm, max 2.0 mm (at the open border, where the coarse outline cuts corners).
    fine = template_h.levels[0].verts
    err = np.linalg.norm(template_h.up[0] @ (template_h.down[0] @ fine) - fine, axis=1)
    assert err.mean() < 0.1 and np.percentile(err, 99) < 0.6 and err.max() < 4.0, (err.mean(), err.max())
    # sin of the coordinates at a 20 mm scale: measured rms 0.0084, max 0.18 (range 2).
    field = np.sin(fine / 20.0)
    err = template_h.up[0] @ (template_h.down[0] @ field) - field
    assert np.sqrt((err ** 2).mean()) < 0.02 and np.abs(err).max() < 0.4


def test_template_cache_round_trip(template, template_h, template_cache):
    again = hierarchy_for_template(template, (2, 2), cache=template_cache)
    a, b = template_h.to_arrays(), again.to_arrays()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    path = hierarchy_module.cache_path(cache_key(template.hash, (2, 2)), template_cache)
    assert path.is_file() and os.path.getsize(path) > 0


@pytest.mark.parametrize("name", ["chin", "eyes"])
def test_template_part_hierarchy(template, template_cache, name):
    h = hierarchy_for_template(template, (2, 2), part=name, cache=template_cache)
    ids = template.parts.vertices(name)
    np.testing.assert_array_equal(h.vertex_ids, ids)
    assert h.sizes[0] == len(ids) and h.sizes[1] == math.ceil(len(ids) / 2)
    assert_hierarchy_sound(h)
    fine = h.levels[0].verts
    err = np.linalg.norm(h.up[0] @ (h.down[0] @ fine) - fine, axis=1)
    assert err.mean() < 0.3, err.mean()  # measured: chin 0.20 mm, eyes 0.06 mm
