import numpy as np
import pytest
import yaml

from facegen.core.errors import BadInputError
from facegen.template import DEFAULT_PARTS, load_template, mirror_map
from facegen.template.parts import format_ranges, load_parts, parse_ranges

REFLECT = np.array([-1.0, 1.0, 1.0])


def test_template_is_the_kit_skin_in_mm(template):
    assert template.n_verts == 11248
    assert template.polys.shape == (11144, 4) and (template.polys >= 0).all()
    assert template.tris.shape == (22288, 3)
    lo, hi = template.verts.min(0), template.verts.max(0)
    np.testing.assert_allclose(lo, [-124.2, -193.1, -92.3], atol=0.1)
    np.testing.assert_allclose(hi, [124.2, 145.0, 130.9], atol=0.1)
    # The nose tip is (within 0.5 mm) the most forward point (+z forward).
    assert template.landmarks["nose_tip"] == 4857
    assert template.verts[:, 2].max() - template.verts[4857, 2] < 0.5


def test_uvs_cover_two_udim_tiles(template):
    u = template.uvs[template.poly_uvs][:, :, 0]
    face, head = u[:9230], u[9230:]
    assert (face >= 0).all() and (face <= 1).all()
    assert (head >= 1).all() and (head <= 2).all()
    v = template.uvs[:, 1]
    assert v.min() >= 0 and v.max() <= 1


def test_every_vertex_in_exactly_one_part_of_the_file():
    doc = yaml.safe_load(DEFAULT_PARTS.read_text())
    counts = np.zeros(doc["vertex_count"], int)
    for entry in doc["parts"].values():
        np.add.at(counts, parse_ranges(entry["vertices"]), 1)
    assert (counts == 1).all()
    assert list(doc["parts"]) == ["forehead", "eyes", "ears", "nose", "cheeks", "mouth", "chin", "scalp_neck"]


def test_parts_are_connected_and_mirror_symmetric(template):
    assert template.problems() == []
    ids = template.part_ids
    assert np.array_equal(ids, ids[template.mirror])


def test_parts_follow_the_features(template):
    def part(name):
        return template.parts.names[template.part_ids[template.landmarks[name]]]

    for name in ["nose_tip", "nose_bridge_upper", "nose_base", "nostril_left"]:
        assert part(name) == "nose", name
    for name in ["mouth_corner_left", "mouth_corner_right", "lip_upper_middle", "lip_lower_middle"]:
        assert part(name) == "mouth", name
    for name in ["eye_left_outer_corner", "eye_right_inner_corner", "eye_left_upper_outer"]:
        assert part(name) == "eyes", name
    assert part("chin") == "chin"
    # Ears: the most lateral points of the head near ear height belong to the ears.
    lateral = np.argsort(np.abs(template.verts[:, 0]) * (np.abs(template.verts[:, 1]) < 40))[-20:]
    assert {template.parts.names[i] for i in template.part_ids[lateral]} == {"ears"}


def test_mirror_is_an_involution_and_positions_agree(template):
    m = template.mirror
    assert np.array_equal(m[m], np.arange(template.n_verts))
    err = np.abs(template.verts[m] * REFLECT - template.verts).max()
    assert err < 0.01, f"mirrored positions differ by up to {err:.4f} mm"
    assert (m == np.arange(template.n_verts)).sum() == 200  # the mid-plane vertices


def test_mirror_pairs_landmarks(template):
    lm = template.landmarks
    for right, left in [("mouth_corner_right", "mouth_corner_left"), ("eye_right_outer_corner", "eye_left_outer_corner"),
                        ("jaw_right_1", "jaw_left_1"), ("brow_right_inner", "brow_left_inner")]:
        assert template.mirror[lm[right]] == lm[left]
        assert template.verts[lm[right], 0] < 0 < template.verts[lm[left], 0]  # +x is the subject's left


def test_mirror_map_refuses_an_asymmetric_mesh():
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(50, 3))
    mirror, worst = mirror_map(verts)
    assert mirror is None and worst > 0.01


def test_hash_is_stable_and_depends_on_parts(template, kit_dir, tmp_path):
    again = load_template(kit_dir)
    assert again.hash == template.hash and len(template.hash) == 16
    doc = yaml.safe_load(DEFAULT_PARTS.read_text())
    chin = parse_ranges(doc["parts"]["chin"]["vertices"])
    mouth = parse_ranges(doc["parts"]["mouth"]["vertices"])
    moved_pair = [int(chin[0]), int(template.mirror[chin[0]])]
    doc["parts"]["chin"]["vertices"] = format_ranges(np.setdiff1d(chin, moved_pair))
    doc["parts"]["mouth"]["vertices"] = format_ranges(np.union1d(mouth, moved_pair))
    edited = tmp_path / "parts.yaml"
    edited.write_text(yaml.safe_dump(doc))
    assert load_template(kit_dir, parts=edited).hash != template.hash


def test_ranges_round_trip():
    idx = np.array([0, 1, 2, 5, 7, 8, 9, 100])
    text = format_ranges(idx)
    assert text == "0-2 5 7-9 100"
    np.testing.assert_array_equal(parse_ranges(text), idx)


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"version": 1, "parts": {"a": {"vertices": "0-3"}, "b": {"vertices": "3-9"}}}, "vertex 3 is already in part 'a'"),
        ({"version": 1, "parts": {"a": {"vertices": "0-8"}}}, "1 vertices are in no part"),
        ({"version": 1, "parts": {"a": {"vertices": "0-12"}}}, "vertex 12 does not exist"),
        ({"version": 1, "parts": {"a": {"vertices": "0-9", "colour": "red"}}}, "key 'parts.a.colour'"),
        ({"version": 1, "parts": {"a": {"vertices": "0-x"}}}, "'0-x' is not an index"),
        ({"version": 2, "parts": {"a": {"vertices": "0-9"}}}, "key 'version'"),
        ({"version": 1, "vertex_count": 11, "parts": {"a": {"vertices": "0-9"}}}, "written for 11 vertices"),
    ],
)
def test_parts_file_errors_name_the_file_and_key(tmp_path, doc, message):
    path = tmp_path / "bad_parts.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(BadInputError, match="bad_parts.yaml") as info:
        load_parts(path, 10)
    assert message in str(info.value)


def test_broken_yaml_is_refused(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("version: 1\nparts: {a: [\n")
    with pytest.raises(BadInputError, match=r"broken.yaml:\d+: not valid YAML"):
        load_parts(path, 10)


def test_studio_template_from_obj(tmp_path):
    from synthetic import grid_mesh

    from facegen.io.obj import PolyMesh, write_obj
    from facegen.template.parts import Parts, save_parts

    verts, polys, uvs = grid_mesh(6)
    write_obj(tmp_path / "head.obj", PolyMesh(verts=verts / 10, polys=polys, uvs=uvs, poly_uvs=polys))
    ids = (np.abs(verts[:, 0]) > 10).astype(int)  # outer columns vs the middle two
    save_parts(tmp_path / "parts.yaml", Parts(names=("middle", "sides"), paired=(False, True), part_ids=ids))
    (tmp_path / "landmarks.yaml").write_text("tip: 14\n")
    t = load_template(mesh=tmp_path / "head.obj", parts=tmp_path / "parts.yaml",
                      landmarks=tmp_path / "landmarks.yaml", units="cm")
    np.testing.assert_allclose(t.verts, verts, atol=1e-5)  # cm -> mm
    assert t.mirror is not None and t.problems() == []
    assert t.vertex("tip") == 14 and t.parts.names == ("middle", "sides")
    with pytest.raises(BadInputError, match="unknown landmark 'nose'"):
        t.vertex("nose")


def test_parts_picture_shows_the_parts_where_they_are(template):
    from facegen.render import Camera, render
    from facegen.template.picture import PART_COLORS, parts_picture

    img = parts_picture(template, size=300)
    assert img.shape[0] == 300 and img.dtype == np.uint8
    # Front view alone: the pixel where the nose tip projects is nose-coloured (hue, not shade).
    front = render(template.verts, template.tris, PART_COLORS[template.part_ids], Camera(width=300, height=300))
    lo, hi = template.verts.min(0), template.verts.max(0)
    half = max(hi[0] - lo[0], hi[1] - lo[1]) / 2 / (1 - 2 * 0.06)
    cx, cy = (lo[:2] + hi[:2]) / 2
    tip = template.verts[template.landmarks["nose_tip"]]
    col = int(round((tip[0] - cx) / half * 150 + 150))
    row = int(round(150 - (tip[1] - cy) / half * 150))
    pixel = front[row, col].astype(float)
    ratios = {name: np.abs(pixel / pixel.sum() - c / c.sum()).sum() for name, c in zip(template.parts.names, PART_COLORS)}
    assert min(ratios, key=ratios.get) == "nose"


def test_render_downsample_is_the_rounded_block_mean():
    from facegen.render.scene import _downsample

    rng = np.random.default_rng(3)
    for s in (2, 3):
        img = rng.integers(0, 256, (4 * s, 5 * s, 3), dtype=np.uint8)
        want = np.floor(img.reshape(4, s, 5, s, 3).astype(float).mean((1, 3)) + 0.5).astype(np.uint8)
        assert np.array_equal(_downsample(img, s), want)


def test_normal_sums_with_incidence_equal_bincount(template):
    from facegen.meshops.normals import incidence, normal_sums

    v = template.verts + np.random.default_rng(5).normal(0, 0.2, template.verts.shape)
    tris = np.asarray(template.tris)
    a = normal_sums(v, tris)
    b = normal_sums(v, tris, incidence(tris, len(v)))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    unused = normal_sums(np.vstack([v, [[0.0, 0.0, 0.0]]]), tris, incidence(tris, len(v) + 1))
    assert np.array_equal(unused[-1], [0.0, 0.0, 0.0])  # a vertex no triangle uses
