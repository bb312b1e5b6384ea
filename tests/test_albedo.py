"""Procedural albedo, the UV atlas rasterizer, albedo sets and studio imports (small tiles)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import Delaunay

from facegen.core.errors import BadInputError, WriteError
from facegen.io.images import read_image, write_image
from facegen.texture import (
    AlbedoOptions,
    atlas,
    import_albedo,
    load_albedo_set,
    make_albedo,
    render_albedo,
    sample_albedo_params,
    to_srgb8,
    write_albedo_set,
)
from facegen.texture.skin import (
    SkinLUT,
    ita_degrees,
    linear_rgb_to_lab,
    linear_to_srgb,
    skin_rgb,
    spectrum_to_linear_rgb,
    srgb_to_linear,
)

# ---------------------------------------------------------------------------------------------
# Skin model (no template needed)


def test_white_reflector_is_white_and_srgb_round_trips():
    assert np.allclose(spectrum_to_linear_rgb(np.ones(31)), 1.0, atol=1e-9)
    x = np.linspace(0, 1, 101)
    assert np.allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    assert np.allclose(linear_rgb_to_lab(np.ones(3)), [100, 0, 0], atol=1e-3)


def test_more_melanin_is_darker_and_more_blood_is_redder():
    m = np.array([0.005, 0.02, 0.08, 0.2, 0.45])
    lab = linear_rgb_to_lab(skin_rgb(m, 0.03))
    assert np.all(np.diff(lab[:, 0]) < 0)  # L* falls with melanin
    assert lab[0, 0] > 75 and lab[-1, 0] < 30
    assert ita_degrees(lab[0]) > 55 and ita_degrees(lab[-1]) < -30  # very light ... dark
    a_star = linear_rgb_to_lab(skin_rgb(0.02, np.array([0.01, 0.05, 0.2])))[:, 1]
    assert np.all(np.diff(a_star) > 0)


def test_lut_matches_spectral_model():
    lut = SkinLUT(0.7, 0.75)
    rng = np.random.default_rng(0)
    m = np.exp(rng.uniform(np.log(0.003), np.log(0.7), 500))
    h = np.exp(rng.uniform(np.log(0.001), np.log(0.35), 500))
    err = np.abs(lut(m, h) - skin_rgb(m, h, 0.7, 0.75))
    assert err.max() < 2e-3, f"largest LUT error {err.max():.2e} at {np.unravel_index(err.argmax(), err.shape)}"


# ---------------------------------------------------------------------------------------------
# Rasterizer


def _grid_triangles(n: int, size: float, jitter: float, seed: int = 0) -> np.ndarray:
    """A jittered n x n grid of quads split into triangles, as (T, 3, 2) pixel coordinates."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(2, size - 2, n + 1)
    pts = np.stack(np.meshgrid(xs, xs, indexing="xy"), -1)
    pts[1:-1, 1:-1] += rng.uniform(-jitter, jitter, pts[1:-1, 1:-1].shape)
    tris = []
    for r in range(n):
        for c in range(n):
            a, b, d, e = pts[r, c], pts[r, c + 1], pts[r + 1, c + 1], pts[r + 1, c]
            tris += [[a, b, d], [a, d, e]]
    return np.array(tris)


def test_rasterizer_matches_brute_force():
    tris = _grid_triangles(5, 30.0, 2.0)
    h, w = 32, 40
    tri_img, bary = atlas.rasterize(tris, h, w)
    # Reference: every texel centre tested against every triangle.
    cy, cx = np.mgrid[0:h, 0:w] + 0.5
    centres = np.stack([cx.ravel(), cy.ravel()], 1)
    covered = np.zeros(h * w, dtype=bool)
    for t in tris:
        b = atlas.barycentric(centres, np.repeat(t[None], len(centres), 0))
        covered |= (b >= -1e-7).all(1)
    assert np.array_equal(tri_img.ravel() >= 0, covered)
    # Each covered texel's barycentrics rebuild its own centre.
    ids = tri_img.ravel()
    sel = np.nonzero(ids >= 0)[0]
    rebuilt = np.einsum("nk,nkc->nc", bary.reshape(-1, 3)[sel], tris[ids[sel]])
    err = np.abs(rebuilt - centres[sel]).max()
    assert err < 1e-4, f"largest rebuild error {err}"


def test_closest_barycentric_is_on_the_triangle():
    tri = np.array([[[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]])
    points = np.array([[5.0, 5.0], [-1.0, 2.0], [2.0, -3.0], [1.0, 1.0]])
    b = atlas.closest_barycentric(points, np.repeat(tri, 4, 0))
    assert np.all(b >= -1e-12) and np.allclose(b.sum(1), 1)
    assert np.allclose(b @ tri[0], [[2, 2], [0, 2], [2, 0], [1, 1]])


# ---------------------------------------------------------------------------------------------
# The template's atlas


def test_texel_map_layout_and_orientation(template):
    tm = atlas.texel_map(template, 64)
    h, w = tm.shape
    assert (h, w) == (64, 128)
    rows, cols = np.divmod(tm.index, w)
    # Barycentrics of island texels rebuild the texel centre in UV (u = (c + .5) / tile, v = 1 - (r + .5) / tile).
    tri_uv = atlas.triangle_uvs(template)
    inside = tm.inside
    uv = np.einsum("nk,nkc->nc", tm.bary[inside], tri_uv[tm.tri[inside]])
    expected = np.stack([(cols[inside] + 0.5) / 64, 1 - (rows[inside] + 0.5) / 64], 1)
    assert np.abs(uv - expected).max() < 1e-4
    # Face polygons land in the left tile, head and neck in the right one.
    face_tri = tm.tri < 2 * 9230
    assert np.all(cols[face_tri & inside] < 64) and np.all(cols[~face_tri & inside] >= 64)
    # Row 0 is v = 1: the top of the face tile is forehead, its bottom is under the chin.
    left = cols < 64
    top = tm.positions[left & (rows < 16) & inside, 1].mean()
    bottom = tm.positions[left & (rows >= 48) & inside, 1].mean()
    assert top > bottom + 60
    # A gutter surrounds the islands, and gutter points lie on their triangles.
    assert (~tm.inside).sum() > 0 and np.all(tm.bary >= 0) and np.allclose(tm.bary.sum(1), 1, atol=1e-5)


def test_texel_map_is_cached(template):
    assert atlas.texel_map(template, 32) is atlas.texel_map(template, 32)


# ---------------------------------------------------------------------------------------------
# Procedural maps


def test_map_shape_dtype_and_range(template):
    img = make_albedo(template, 0, 0, tile_px=64)
    assert img.shape == (64, 128, 3) and img.dtype == np.float32
    assert np.isfinite(img).all() and img.min() >= 0.0 and img.max() <= 1.0
    s8 = to_srgb8(img)
    assert s8.dtype == np.uint8 and s8.shape == img.shape


def test_deterministic_per_seed_and_index(template):
    a = make_albedo(template, 5, 3, tile_px=64)
    b = make_albedo(template, 5, 3, tile_px=64)
    assert np.array_equal(a, b)
    assert sample_albedo_params(5, 3) == sample_albedo_params(5, 3)
    other_seed = make_albedo(template, 6, 3, tile_px=64)
    other_index = make_albedo(template, 5, 4, tile_px=64)
    assert np.abs(a - other_seed).mean() > 0.005
    assert np.abs(a - other_index).mean() > 0.005


def test_params_do_not_depend_on_tile_size(template):
    small = make_albedo(template, 2, 1, tile_px=32)
    large = make_albedo(template, 2, 1, tile_px=64)
    # Same person: the 64 map averaged 2 x 2 is close to the 32 map on island texels.
    pooled = large.reshape(32, 2, 64, 2, 3).mean((1, 3))
    tm = atlas.texel_map(template, 32)
    diff = np.abs(pooled.reshape(-1, 3)[tm.index[tm.inside]] - small.reshape(-1, 3)[tm.index[tm.inside]])
    assert np.median(diff) < 0.02


def _cheek_and_lip_texels(template, tm):
    """Island texels on the cheeks part, and inside the outer lip landmarks (frontal projection)."""
    near_vertex = template.tris[tm.tri, np.argmax(tm.bary, 1)]
    cheeks = (template.part_ids[near_vertex] == template.parts.names.index("cheeks")) & tm.inside
    names = ["mouth_corner_right", "lip_upper_middle", "mouth_corner_left", "lip_lower_middle",
             "lip_upper_right_outer", "lip_upper_left_outer", "lip_lower_left_outer", "lip_lower_right_outer"]
    lips_xyz = template.verts[[template.landmarks[n] for n in names]]
    hull = Delaunay(lips_xyz[:, :2])
    front = tm.positions[:, 2] > lips_xyz[:, 2].min() - 8.0
    lips = (hull.find_simplex(tm.positions[:, :2]) >= 0) & front & tm.inside
    return cheeks, lips


def test_skin_tone_spans_light_to_dark(template):
    """40 maps at tile 64: the cheeks' CIELAB L* must reach >= 65 (very light) and <= 35 (dark),
    their individual typology angle > 55° and < -30°."""
    tm = atlas.texel_map(template, 64)
    cheeks, _ = _cheek_and_lip_texels(template, tm)
    labs = []
    for i in range(40):
        rgb = make_albedo(template, 0, i, tile_px=64).reshape(-1, 3)[tm.index]
        labs.append(linear_rgb_to_lab(rgb[cheeks].mean(0)))
    labs = np.array(labs)
    lstar, ita = labs[:, 0], ita_degrees(labs)
    assert lstar.max() >= 65 and lstar.min() <= 35, f"L* spans {lstar.min():.1f}-{lstar.max():.1f}"
    assert ita.max() > 55 and ita.min() < -30, f"ITA spans {ita.min():.1f}-{ita.max():.1f}"


def test_lips_redder_and_darker_than_cheeks(template):
    """Per item the lips' CIELAB a* exceeds the cheeks' by > 2 and their L* is lower; over 8 items
    the a* difference averages > 6 (it shrinks for the darkest tones)."""
    tm = atlas.texel_map(template, 128)
    cheeks, lips = _cheek_and_lip_texels(template, tm)
    assert lips.sum() > 50
    gaps = []
    for i in range(8):
        rgb = make_albedo(template, 1, i, tile_px=128).reshape(-1, 3)[tm.index]
        lip = linear_rgb_to_lab(rgb[lips].mean(0))
        cheek = linear_rgb_to_lab(rgb[cheeks].mean(0))
        assert lip[1] > cheek[1] + 2 and lip[0] < cheek[0], f"item {i}: lips {lip.round(1)}, cheeks {cheek.round(1)}"
        gaps.append(lip[1] - cheek[1])
    assert np.mean(gaps) > 6, f"a* gaps {np.round(gaps, 1)}"


def test_scalp_hair_and_beard_follow_their_parameters(template):
    opts = AlbedoOptions(beard_probability=1.0, bald_probability=0.0)
    p = sample_albedo_params(0, 0, opts)
    assert p.beard and p.hair_style in ("stubble", "cropped")
    no_beard = AlbedoOptions(beard_probability=0.0, bald_probability=1.0)
    q = sample_albedo_params(0, 0, no_beard)
    assert not q.beard and q.hair_style == "bald" and q.scalp_coverage == 0
    # Changing a probability leaves the continuous draws alone.
    assert p.melanin == q.melanin and p.noise_seed == q.noise_seed
    # A bald, beardless, detail-free head is smoother on the scalp than a haired one.
    smooth = make_albedo(template, 0, 0, 64, AlbedoOptions(bald_probability=1.0, beard_probability=0.0))
    haired = make_albedo(template, 0, 0, 64, AlbedoOptions(bald_probability=0.0))
    assert np.abs(smooth - haired).max() > 0.05


def test_parameter_distributions():
    params = [sample_albedo_params(3, i) for i in range(400)]
    beard = np.mean([p.beard for p in params])
    bald = np.mean([p.hair_style == "bald" for p in params])
    assert 0.28 < beard < 0.42 and 0.07 < bald < 0.17
    tones = np.array([p.tone for p in params])
    assert tones.min() < 0.02 and tones.max() > 0.98
    assert all(0 <= p.moles <= 8 for p in params)
    json.dumps([p.to_json() for p in params])  # JSON-friendly


def test_options_are_validated():
    with pytest.raises(BadInputError, match="tone_range"):
        AlbedoOptions(tone_range=(0.6, 0.2))
    with pytest.raises(BadInputError, match="beard_probability"):
        AlbedoOptions(beard_probability=1.5)
    t = np.array([p.tone for p in (sample_albedo_params(0, i, AlbedoOptions(tone_range=(0.8, 1.0)))
                                   for i in range(20))])
    assert t.min() >= 0.8


def _seam_ratio(template, img):
    """Mean RGB L1 jump between the two sides of UV seams (bilinear at the same 3D point) over the
    mean jump between neighbouring island texels."""
    tp = img.shape[0]
    tm = atlas.texel_map(template, tp)
    uv_a, uv_b = atlas.seam_pairs(template)
    seam = np.abs(atlas.sample_bilinear(img, uv_a) - atlas.sample_bilinear(img, uv_b)).sum(1).mean()
    h, w = img.shape[:2]
    inside = np.zeros(h * w, dtype=bool)
    inside[tm.index[tm.inside]] = True
    inside = inside.reshape(h, w)
    dx = np.abs(img[:, 1:] - img[:, :-1]).sum(-1)[inside[:, 1:] & inside[:, :-1]]
    dy = np.abs(img[1:] - img[:-1]).sum(-1)[inside[1:] & inside[:-1]]
    return seam / np.concatenate([dx, dy]).mean()


def test_colour_is_continuous_across_uv_seams(template):
    uv_a, _ = atlas.seam_pairs(template)
    assert len(uv_a) > 500  # the ICT skin has ~200 seam edges (face/head tiles, scalp cap, ear backs)
    ratios = [_seam_ratio(template, make_albedo(template, 4, i, tile_px=128)) for i in range(3)]
    assert max(ratios) < 1.5, f"seam / neighbour jump ratios {np.round(ratios, 2)}"
    # The metric notices a discontinuity: brighten the face tile by 8 %.
    broken = make_albedo(template, 4, 0, tile_px=128).copy()
    broken[:, :128] *= 1.08
    assert _seam_ratio(template, np.clip(broken, 0, 1)) > 1.5


def test_vertex_colors_for_previews(template):
    img = make_albedo(template, 0, 1, tile_px=64)
    col = atlas.vertex_colors(template, img)
    assert col.shape == (template.n_verts, 3) and np.isfinite(col).all()
    assert col.min() >= 0 and col.max() <= 1


# ---------------------------------------------------------------------------------------------
# Albedo sets


def test_write_set_and_independence_from_count(template, tmp_path):
    small = write_albedo_set(template, 2, 9, tmp_path / "two", tile_px=32, progress=False)
    large = write_albedo_set(template, 3, 9, tmp_path / "three", tile_px=32, progress=False)
    assert len(small) == 2 and len(large) == 3
    meta = json.loads((tmp_path / "three" / "albedo.json").read_text())
    assert meta["format"] == "facegen-albedo" and meta["seed"] == 9 and meta["tile_px"] == 32
    assert meta["template"]["hash"] == template.hash
    assert [it["file"] for it in meta["items"]] == ["albedo_9_0.png", "albedo_9_1.png", "albedo_9_2.png"]
    assert {"melanin", "hemoglobin", "hair_rgb", "beard"} <= set(meta["items"][0]["params"])
    for i in range(2):
        assert (tmp_path / "two" / f"albedo_9_{i}.png").read_bytes() == \
            (tmp_path / "three" / f"albedo_9_{i}.png").read_bytes()
    stored = read_image(tmp_path / "three" / "albedo_9_2.png")
    assert stored.dtype == np.uint8 and stored.shape == (32, 64, 3)
    assert np.array_equal(stored, to_srgb8(make_albedo(template, 9, 2, tile_px=32)))
    assert large.image(2).dtype == np.float32


def test_write_set_refuses_an_existing_folder(template, tmp_path):
    write_albedo_set(template, 1, 0, tmp_path / "set", tile_px=16, progress=False)
    with pytest.raises(WriteError):
        write_albedo_set(template, 1, 0, tmp_path / "set", tile_px=16, progress=False)
    write_albedo_set(template, 1, 1, tmp_path / "set", tile_px=16, overwrite=True, progress=False)
    assert load_albedo_set(tmp_path / "set").meta["seed"] == 1


def _studio_folder(path, maps: dict[str, np.ndarray]):
    path.mkdir()
    for name, img in maps.items():
        write_image(path / name, img)
    return path


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_import_accepts_png_exr_and_tiff(template, tmp_path):
    rng = np.random.default_rng(0)
    png = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    exr = rng.uniform(0, 1, (32, 64, 3)).astype(np.float16)
    tif = rng.integers(0, 256, (32, 64, 4), dtype=np.uint8)  # RGBA: alpha is dropped
    src = _studio_folder(tmp_path / "studio", {"a.png": png, "b.exr": exr, "c.tif": tif})
    result = import_albedo(src, tmp_path / "out", template, progress=False)
    assert len(result) == 3 and result.meta["tile_px"] == 32 and result.meta["source"] == "import"
    items = result.meta["items"]
    assert [it["source_file"] for it in items] == ["a.png", "b.exr", "c.tif"]
    assert items[1]["source_encoding"].startswith("linear")
    assert np.array_equal(result.image(0, linear=False), png)
    assert np.abs(result.image(1, linear=False).astype(int) - to_srgb8(exr.astype(np.float32))).max() <= 1
    assert np.array_equal(result.image(2, linear=False), tif[..., :3])


@pytest.mark.parametrize("case", ["wrong_aspect", "mismatch", "not_an_image", "other_file", "grey", "tile_px"])
def test_import_refuses_bad_files_and_writes_nothing(template, tmp_path, case):
    good = np.zeros((32, 64, 3), np.uint8)
    maps = {"a.png": good}
    tile_px = None
    if case == "wrong_aspect":
        maps["b.png"] = np.zeros((32, 32, 3), np.uint8)
    elif case == "mismatch":
        maps["b.png"] = np.zeros((16, 32, 3), np.uint8)
    elif case == "grey":
        maps["b.png"] = np.zeros((32, 64, 1), np.uint8)
    elif case == "tile_px":
        tile_px = 64
    src = _studio_folder(tmp_path / "studio", maps)
    if case == "not_an_image":
        (src / "b.png").write_bytes(b"this is not a PNG")
    elif case == "other_file":
        (src / "b.txt").write_text("notes")
    with pytest.raises(BadInputError) as err:
        import_albedo(src, tmp_path / "out", template, tile_px=tile_px, progress=False)
    bad = "a.png" if case == "tile_px" else next(p.name for p in src.iterdir() if p.name.startswith("b"))
    assert bad in str(err.value)
    assert not (tmp_path / "out").exists() and _leftovers(tmp_path) == []


def test_procedural_needs_landmarks(template):
    import dataclasses

    bare = dataclasses.replace(template, landmarks={}, hash="no-landmarks")
    with pytest.raises(BadInputError, match="landmarks"):
        render_albedo(bare, sample_albedo_params(0, 0), 16)
