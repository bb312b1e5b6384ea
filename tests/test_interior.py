"""facegen.interior: complete heads (the kit's interior on any skin), their maps, the
multi-component OBJ / GLB writer and the whole-head expression deltas."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from facegen.assets import gltf_validator
from facegen.assets.writer import head_glb_bytes, head_obj_bytes, write_head_asset
from facegen.core.errors import BadInputError
from facegen.core.head import Material
from facegen.interior import collisions, complete_head, contacts, fit_identity, kit_head, load_interior_model, textures
from facegen.interior.expressions import expression_deltas, head_expression_deltas
from facegen.interior.model import KIT_POLYS, KIT_VERTS, TWIN_MM
from facegen.interior.penetration import penetrations
from facegen.io import kit
from facegen.io.obj import read_obj
from facegen.meshops.geometry import kabsch


@pytest.fixture(scope="module")
def model(kit_dir):
    return load_interior_model(kit_dir)


@pytest.fixture(scope="module")
def kit_identity(model):
    """(w, the kit's own full head for w): w ~ N(0, 1) seeded, the kit's own sampling."""
    w = np.random.default_rng(0).standard_normal(kit.N_IDENTITIES)
    return w, kit_head(model, w)


@pytest.fixture(scope="module")
def skin(kit_identity):
    """A skin off the kit's span: a kit identity plus smooth 0.3 mm noise (like a decoded face)."""
    _, ref = kit_identity
    rng = np.random.default_rng(1)
    s = ref[: kit.SKIN_VERTS].copy()
    s += 0.3 * np.sin(s[:, [1, 2, 0]] / 9.0 + rng.uniform(0, 6, 3))
    return s


def _png(w=8, h=4) -> bytes:
    return textures.png_bytes(np.full((h, w, 3), 180, np.uint8))


def _pairwise(x):
    d = x[:, None, :] - x[None, :, :]
    return np.sqrt((d * d).sum(-1))


# --------------------------------------------------------------------------- the model


def test_model_structure(model):
    names = [c.name for c in model.components]
    assert names[0] == "skin" and len(names) == 17
    assert sum(len(c.poly_index) for c in model.components) == KIT_POLYS
    # Exactly the 158 socket polygons touch the skin, through 158 skin vertices, all in sockets.
    assert len(model.seam_polys) == 158 and len(model.seam_verts) == 158
    socket_polys = np.concatenate([model.component(n).poly_index
                                   for n in ("mouth_socket", "eye_socket_left", "eye_socket_right")])
    assert set(model.seam_polys) <= set(socket_polys)
    assert model.seam_verts.max() < kit.SKIN_VERTS
    for c in model.components[1:]:
        if c.name not in ("mouth_socket", "eye_socket_left", "eye_socket_right"):
            assert c.polys[c.polys >= 0].min() >= kit.SKIN_VERTS  # only the sockets share skin vertices
    assert len(model.twins) == 365 and np.allclose(model.neutral[model.twins], model.neutral[model.twin_skin],
                                                   atol=TWIN_MM)
    for c in model.components:  # every corner has a UV inside its material image
        assert c.uvs.min() >= 0 and c.uvs.max() <= 1 and (c.poly_uvs >= 0).sum() == (c.polys >= 0).sum()
    # The left eye is the subject's left (+x); gaze axes point forward.
    assert model.eye_centres["left"][0] > 20 and model.eye_centres["right"][0] < -20
    assert model.eye_axes["left"][2] > 0.95 and model.eye_axes["right"][2] > 0.95


def test_fit_on_kit_identity(model, kit_identity):
    w, ref = kit_identity
    fitted, residual = fit_identity(model, ref[: kit.SKIN_VERTS])
    assert np.abs(fitted - w).max() < 0.1  # ridge 1 mm^2 shrinks a little
    assert np.linalg.norm(residual, axis=1).mean() < 0.02
    head = complete_head(model, ref[: kit.SKIN_VERTS], resolve=False)
    err = np.linalg.norm(head.verts - ref, axis=1)
    interior = err[kit.SKIN_VERTS :].mean()
    deformable = err[model.def_index].mean()
    # Measured: 0.29 mm over the whole interior for this w (teeth 1.1-1.4, eyeballs ~0.6: the kit
    # scales them with identity, a rigid piece cannot); 0.01 mm over the deformable vertices.
    assert interior < 0.5, interior
    assert deformable < 0.05, deformable
    # Each rigid piece is where its best rigid fit to the kit's own piece puts it.
    for g in model.rigid:
        x0, x1 = model.neutral[g.index], ref[g.index]
        c0, c1 = x0.mean(0), x1.mean(0)
        r = kabsch((x0 - c0).T @ (x1 - c1))
        best = (x0 - c0) @ r.T + c1
        assert np.abs(head.verts[g.index] - best).max() < 0.05, g.name  # w differs slightly from the truth


def test_seam_is_shared_vertices(model, skin):
    head = complete_head(model, skin)
    assert head.verts.shape == (KIT_VERTS, 3)
    assert head.lip_push_mm == 0.0  # moving the teeth back was enough here
    assert np.array_equal(head.verts[: kit.SKIN_VERTS], skin)  # the skin is kept bit for bit
    seam_corners = 0
    for name in ("mouth_socket", "eye_socket_left", "eye_socket_right"):
        c = head.component(name)
        shared = c.polys[(c.polys >= 0) & (c.polys < kit.SKIN_VERTS)]
        seam_corners += len(shared)
        # Zero gap: the socket's seam corners ARE the skin's vertices.
        assert np.array_equal(head.verts[shared], skin[shared])
    assert seam_corners > 0
    assert np.array_equal(head.verts[model.twins], skin[model.twin_skin])
    assert 0.0 < head.skin_residual_mm < 0.5


def test_eyeballs_and_teeth_are_rigid(model, skin):
    head = complete_head(model, skin)
    for name in ("eyeball_left", "eyeball_right", "teeth_upper", "teeth_lower"):
        a, b = head.component(name).vertex_range
        idx = np.arange(a, b + 1)[::2]  # every other vertex: ~2.4M pairs for a set of teeth
        d0 = _pairwise(model.neutral[idx])
        d1 = _pairwise(head.verts[idx])
        assert np.abs(d1 - d0).max() < 1e-4, name
        r, t = head.rigid[name]
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.linalg.det(r) > 0
        assert np.abs(model.neutral[a : b + 1] @ r.T + t - head.verts[a : b + 1]).max() < 1e-9


def test_collisions_resolved(model, kit_identity):
    _, ref = kit_identity
    plain = complete_head(model, ref[: kit.SKIN_VERTS], resolve=False)
    fixed = complete_head(model, ref[: kit.SKIN_VERTS])
    before = penetrations(model, plain)
    after = penetrations(model, fixed)
    assert before["eyelids_left"] > 0.5  # the kit's own lid margins sit inside the sclera
    for key in ("eyelids_left", "eyelids_right", "lips_teeth"):
        assert after[key] <= collisions.RESOLVE_TARGET_MM + 0.1, (key, after[key])
    assert set(fixed.retreat_mm) == {"eyelids_left", "eyelids_right", "lips"}
    assert all(0 <= v <= collisions.MAX_RETREAT_MM + 1e-9 for v in fixed.retreat_mm.values())


def test_lips_drawn_behind_the_teeth_are_pushed_out(model, kit_identity):
    """A lower lip drawn 6 mm back, into the lower incisors:
    where moving the teeth back does not get them out, the lip vertices still inside are moved
    out, only near the lips, and the seam stays shared."""
    _, ref = kit_identity
    skin = ref[: kit.SKIN_VERTS].copy()
    rim = contacts.rim_vertices(model, 3)["lips"]
    lower = rim[skin[rim, 1] < np.median(skin[rim, 1])]
    skin[lower, 2] -= 6.0
    plain = complete_head(model, skin, resolve=False)
    assert penetrations(model, plain)["lips_teeth"] > 1.0
    head = complete_head(model, skin)
    assert head.retreat_mm["lips"] > 1.0
    assert 0.5 < head.lip_push_mm < 6.0
    assert penetrations(model, head)["lips_teeth"] <= collisions.RESOLVE_TARGET_MM + 0.1
    changed = np.nonzero(np.abs(head.verts[: kit.SKIN_VERTS] - skin).max(1) > 0)[0]
    near = np.zeros(kit.SKIN_VERTS, bool)
    near[rim] = True
    adj = contacts.skin_adjacency(model)
    for _ in range(2):
        near |= adj @ near > 0
    assert len(changed) and near[changed].all()  # the lips and two rings around them, nothing else
    assert np.array_equal(head.verts[model.twins], head.verts[model.twin_skin])


def test_lip_screen_changes_nothing(model, kit_identity, monkeypatch):
    """The exact lip test looks only at lips the shells put near a tooth: on lips drawn 1-3 mm
    back into the teeth (the teeth retreat, a few lip vertices stay near them) the result is
    the same as testing every lip vertex."""
    _, ref = kit_identity
    rim = contacts.rim_vertices(model, 3)["lips"]
    screened, full = [], []
    for back in (1.0, 2.0, 3.0):
        skin = ref[: kit.SKIN_VERTS].copy()
        skin[rim, 2] -= back
        screened.append(complete_head(model, skin))
    real = collisions.push_lips_out
    monkeypatch.setattr(collisions, "push_lips_out", lambda m, v, near=None: real(m, v, None))
    for back in (1.0, 2.0, 3.0):
        skin = ref[: kit.SKIN_VERTS].copy()
        skin[rim, 2] -= back
        full.append(complete_head(model, skin))
    assert any(h.retreat_mm["lips"] > 0.5 for h in full)
    for a, b in zip(screened, full):
        assert np.array_equal(a.verts, b.verts) and a.lip_push_mm == b.lip_push_mm


def test_resolve_bounds_skip_nothing_that_matters(model, kit_identity, monkeypatch):
    """The resolution re-measures only rim points whose depth bound (last depth + distance the
    piece moved since + BOUND_SLACK_MM) can still reach the target: on eyes and lips drawn into
    the pieces (several steps each), the heads equal those of re-measuring every point."""
    _, ref = kit_identity
    rims = contacts.rim_vertices(model, 3)
    skins = []
    for back in (1.5, 3.0):
        skin = ref[: kit.SKIN_VERTS].copy()
        skin[rims["lips"], 2] -= back
        skin[rims["eyelids_left"], 2] -= back / 2
        skins.append(skin)
    bounded = [complete_head(model, s) for s in skins]
    monkeypatch.setattr(collisions, "BOUND_SLACK_MM", 1e9)  # every bound reaches: every point re-measured
    full = [complete_head(model, s) for s in skins]
    assert any(h.retreat_mm["lips"] > 1.0 for h in full) and any(h.retreat_mm["eyelids_left"] > 0.5 for h in full)
    for a, b in zip(bounded, full):
        assert np.array_equal(a.verts, b.verts) and a.retreat_mm == b.retreat_mm and a.lip_push_mm == b.lip_push_mm


def test_refuses_other_topology(model, skin):
    with pytest.raises(BadInputError) as err:
        complete_head(model, skin[:-1])
    assert err.value.key == "skin_mm" and "11248" in str(err.value)
    bad = skin.copy()
    bad[77, 2] = np.nan
    with pytest.raises(BadInputError) as err:
        complete_head(model, bad)
    assert err.value.key == "skin_mm" and "77" in str(err.value)
    with pytest.raises(BadInputError) as err:
        fit_identity(model, np.zeros((kit.SKIN_VERTS, 2)))
    assert err.value.key == "skin_mm"
    with pytest.raises(BadInputError) as err:
        fit_identity(model, skin, ridge=-1.0)
    assert err.value.key == "ridge"


# --------------------------------------------------------------------------- writer


def test_multi_component_obj_round_trip(model, skin, tmp_path):
    head = complete_head(model, skin)
    mats = textures.interior_materials(model, 0, 1)
    obj, mtl = head_obj_bytes(head, asset_id="h_1", materials=mats, albedo_png=_png(), header_lines=["seed 0"])
    text = obj.decode()
    assert "mtllib h_1.mtl\n" in text and "# seed 0\n" in text
    for c in head.components:
        assert f"\ng {c.name}\nusemtl {c.material}\n" in text
    mtl_text = mtl.decode()
    for name in model.materials:
        assert f"newmtl {name}\n" in mtl_text
    assert "map_Kd h_1_albedo.png" in mtl_text and "map_Kd h_1_eyes.png" in mtl_text
    assert "map_d h_1_eyelashes.png" in mtl_text
    (tmp_path / "h_1.obj").write_bytes(obj)
    mesh = read_obj(tmp_path / "h_1.obj")
    assert np.abs(mesh.verts - head.verts).max() <= 1e-6
    assert [g for g, _ in mesh.groups] == [c.name for c in head.components]
    assert [f for _, f in mesh.groups] == [int(c.poly_index[0]) for c in head.components]
    kit_polys = kit.read_neutral(model.folder).polys
    assert np.array_equal(mesh.polys, kit_polys)  # the kit's polygons, quads and triangles kept
    for c in head.components:  # each component's UVs come back
        f0 = int(c.poly_index[0])
        got = mesh.uvs[mesh.poly_uvs[f0 : f0 + len(c.polys)][c.poly_uvs >= 0]]
        assert np.abs(got - c.uvs[c.poly_uvs[c.poly_uvs >= 0]]).max() <= 1e-6


def _read_glb(data: bytes):
    magic, version, total = struct.unpack_from("<III", data)
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    jlen, _ = struct.unpack_from("<II", data, 12)
    return json.loads(data[20 : 20 + jlen])


def test_head_glb_content(model, skin):
    head = complete_head(model, skin)
    deltas = dict(head_expression_deltas(model.folder))
    targets = head.morph_targets([(n, deltas[n]) for n in ("jawOpen", "eyeLookUpLeft", "eyeBlinkLeft")])
    doc = _read_glb(head_glb_bytes(head, name="h", materials=textures.interior_materials(model, 0, 2),
                                   albedo_png=_png(), morph_targets=targets))
    assert doc["nodes"][0]["name"] == "h" and len(doc["nodes"]) == 1 + len(head.components)
    meshes = {m["name"]: m for m in doc["meshes"]}
    assert list(meshes) == [c.name for c in head.components]
    names = lambda m: m.get("extras", {}).get("targetNames", [])  # noqa: E731
    assert "jawOpen" in names(meshes["teeth_lower"]) and "jawOpen" in names(meshes["gums_tongue"])
    assert names(meshes["teeth_upper"]) == []
    assert names(meshes["eyeball_left"]) == ["eyeLookUpLeft"] and names(meshes["eyeball_right"]) == []
    assert "eyeBlinkLeft" in names(meshes["eyelashes_left"])
    mats = {m["name"]: m for m in doc["materials"]}
    assert mats["eyelashes"]["alphaMode"] == "BLEND" and "baseColorTexture" in mats["eyelashes"]["pbrMetallicRoughness"]
    assert "alphaMode" not in mats["eyes"] and "baseColorTexture" not in mats["lacrimal_fluid"]["pbrMetallicRoughness"]
    assert len(doc["images"]) == sum(1 for m in mats.values() if "baseColorTexture" in m["pbrMetallicRoughness"])


def test_head_glb_passes_khronos_validator(model, skin, validator, tmp_path):
    head = complete_head(model, skin)
    mats = textures.interior_materials(model, 0, 3)
    targets = head.morph_targets(head_expression_deltas(model.folder))  # all 53
    (tmp_path / "plain").mkdir()
    (tmp_path / "morph").mkdir()
    files = write_head_asset(tmp_path / "plain", "h", head, _png(16, 8), materials=mats, formats=("glb",))
    write_head_asset(tmp_path / "morph", "h", head, _png(16, 8), materials=mats, morph_targets=targets)
    assert sorted(files) == sorted(["h.glb", "h_albedo.png", "h_eyes.png", "h_teeth_gums.png", "h_sockets.png",
                                    "h_eye_occlusion.png", "h_eyelashes.png"])
    reports = gltf_validator.validate_glbs([tmp_path / "plain" / "h.glb", tmp_path / "morph" / "h.glb"])
    for report in reports:
        assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"][:5]
        assert gltf_validator.problems(report) == []


def test_head_writer_refuses_bad_input_and_writes_nothing(model, skin, tmp_path):
    head = complete_head(model, skin)
    mats = textures.interior_materials(model, 0, 4)
    with pytest.raises(BadInputError) as err:
        write_head_asset(tmp_path, "h", head, _png(), materials=mats[:2])  # eyes etc. missing
    assert err.value.key == "materials"
    with pytest.raises(BadInputError) as err:
        write_head_asset(tmp_path, "h", head, _png(), materials=mats,
                         morph_targets=[("jawOpen", np.zeros((kit.SKIN_VERTS, 3)))])
    assert "morph_targets[0]" in err.value.key
    with pytest.raises(BadInputError) as err:
        write_head_asset(tmp_path, "h", head, _png(), materials=[Material("eyes", alpha_mode="ADD"), *mats[1:]])
    assert err.value.key == "materials[0]"
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- expressions


def test_head_expression_deltas(model):
    deltas = head_expression_deltas(model.folder)
    skin_only = expression_deltas(model.folder)
    assert [n for n, _ in deltas] == [n for n, _ in skin_only]
    by = dict(deltas)
    for (name, d), (_, s) in zip(deltas, skin_only):
        assert d.shape == (KIT_VERTS, 3) and d.dtype == np.float32
        assert np.array_equal(d[: kit.SKIN_VERTS], s), name
    n = model.neutral
    up = model.component("teeth_upper").vertex_range
    lo = model.component("teeth_lower").vertex_range
    jaw = by["jawOpen"]
    assert not jaw[up[0] : up[1] + 1].any()
    moved = n[lo[0] : lo[1] + 1] + jaw[lo[0] : lo[1] + 1]
    idx = np.arange(0, lo[1] - lo[0] + 1, 3)
    assert np.abs(_pairwise(moved[idx]) - _pairwise(n[lo[0] : lo[1] + 1][idx])).max() < 1e-3  # rigid
    assert jaw[lo[0] : lo[1] + 1, 1].mean() < -5  # the lower teeth drop
    g = model.component("gums_tongue").vertex_range
    assert np.abs(jaw[g[0] : g[1] + 1]).max() > 10  # the tongue and lower gums go with the jaw
    # Gaze: the left eyeball turns up by EYE_LOOK_DEGREES about its centre, the right stays.
    el, er = model.component("eyeball_left").vertex_range, model.component("eyeball_right").vertex_range
    look = by["eyeLookUpLeft"]
    assert not look[er[0] : er[1] + 1].any()
    x0 = n[el[0] : el[1] + 1] - model.eye_centres["left"]
    x1 = x0 + look[el[0] : el[1] + 1]
    assert np.abs(np.linalg.norm(x1, axis=1) - np.linalg.norm(x0, axis=1)).max() < 1e-3
    front = np.argmax(x0 @ model.eye_axes["left"])
    assert x1[front, 1] > x0[front, 1] + 5
    assert np.degrees(np.arccos(np.clip((x0[front] @ x1[front]) / (x0[front] @ x0[front]), -1, 1))) == \
        pytest.approx(25.0, abs=0.5)


def test_morph_targets_turn_with_rigid_pieces(model, skin):
    head = complete_head(model, skin)
    jaw = dict(head_expression_deltas(model.folder))["jawOpen"]
    (_, turned), = head.morph_targets([("jawOpen", jaw)])
    a, b = head.component("teeth_lower").vertex_range
    r, _ = head.rigid["teeth_lower"]
    assert np.allclose(turned[a : b + 1], jaw[a : b + 1] @ r.T.astype(np.float32), atol=1e-5)
    assert np.array_equal(turned[: kit.SKIN_VERTS], jaw[: kit.SKIN_VERTS])
    opened = head.verts[a : b + 1] + turned[a : b + 1]
    idx = np.arange(0, b - a + 1, 3)
    assert np.abs(_pairwise(opened[idx]) - _pairwise(head.verts[a : b + 1][idx])).max() < 1e-3


# --------------------------------------------------------------------------- maps


def test_maps_are_deterministic_and_vary_by_item(model):
    a = textures.interior_materials(model, 5, 7)
    b = textures.interior_materials(model, 5, 7)
    c = textures.interior_materials(model, 5, 8)
    assert [m.name for m in a] == ["sockets", "teeth_gums", "eyes", "lacrimal_fluid", "eye_blend", "eye_occlusion",
                                   "eyelashes"]
    assert a == b
    eyes = {m.name: m for m in a}["eyes"]
    assert eyes.texture_png != {m.name: m for m in c}["eyes"].texture_png
    img = textures.eyes_image(model, textures.sample_look(5, 7))
    assert img.shape == (textures.EYES_PX, 2 * textures.EYES_PX, 3) and img.dtype == np.uint8
    lashes = textures.eyelashes_image(model)
    assert lashes.shape[2] == 4 and 0.05 < (lashes[..., 3] > 128).mean() < 0.6  # strands with alpha
    families = {textures.sample_look(0, i).eye_color for i in range(300)}
    assert families == set(textures.IRIS_FAMILIES)


def _decode_png(data: bytes) -> np.ndarray:
    """A small PNG reader for 8-bit grey / RGB / RGBA with 'Up' or no filter (what png_bytes writes)."""
    import zlib

    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,), tag = struct.unpack(">I", data[pos : pos + 4]), data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + length
    w, h, depth, colour = header[:4]
    c = {0: 1, 2: 3, 6: 4}[colour]
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * c)
    rows = raw[:, 1:].copy()
    for r in range(h):
        assert raw[r, 0] in (0, 2)
        if raw[r, 0] == 2 and r:
            rows[r] = rows[r] + rows[r - 1]
    return rows.reshape(h, w, c)


def test_png_bytes_round_trip(tmp_path):
    from facegen.io.images import read_image

    rng = np.random.default_rng(0)
    for shape in ((5, 7, 3), (4, 9, 4), (64, 48, 3)):
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        img[: shape[0] // 2] //= 16  # some runs to compress
        for level in (0, 1, 2, 3, 6, 9):  # 0-3 through igzip, 4-9 zlib
            data = textures.png_bytes(img, level)
            assert np.array_equal(_decode_png(data), img), level
            (tmp_path / "x.png").write_bytes(data)
            back = read_image(tmp_path / "x.png")  # a real PNG for OpenImageIO too (RGBA comes back premultiplied)
            assert back.shape == shape and (shape[2] == 4 or np.array_equal(back, img))
            assert data == textures.png_bytes(img, level)
    for level in (-1, 10):
        with pytest.raises(BadInputError) as err:
            textures.png_bytes(img, level)
        assert err.value.key == "level"


def test_own_pngs_decode_as_openimageio_reads_them(tmp_path):
    from facegen.io.images import _own_png, png_bytes, read_image, read_image_bytes

    rng = np.random.default_rng(4)
    for shape in [(7, 5), (9, 6, 3), (40, 33, 4)]:
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        data = png_bytes(img, 1)
        (tmp_path / "x.png").write_bytes(data)
        assert np.array_equal(read_image_bytes(data), read_image(tmp_path / "x.png"))
        assert (_own_png(data) is None) == (len(shape) == 3 and shape[2] == 4)  # RGBA: OpenImageIO's way
    assert _own_png(b"not a png") is None


def test_preview_colours_are_the_corner_mean_of_bilinear_samples(model, skin):
    """head_preview's map colours: the eyes' own array (Material.image) and its PNG give the
    same colours, each vertex the mean of its corners' bilinear samples."""
    from dataclasses import replace

    from facegen.assets import preview
    from facegen.texture.atlas import sample_bilinear

    head = complete_head(model, skin)
    eyes = next(m for m in textures.interior_materials(model, 0, 3) if m.name == "eyes")
    assert eyes.image is not None and np.array_equal(_decode_png(eyes.texture_png), eyes.image)
    comp = model.component("eyeball_right")
    own, colours = preview.map_colors(comp, eyes)
    own_png, colours_png = preview.map_colors(comp, replace(eyes, image=None))
    assert np.array_equal(own, own_png) and np.allclose(colours, colours_png, atol=1e-12)
    corners = comp.polys >= 0
    v_idx, uv = comp.polys[corners], comp.uvs[comp.poly_uvs[corners]]
    img = eyes.image.astype(np.float64) / 255.0
    samples = sample_bilinear(img, np.stack([uv[:, 0] * img.shape[1] / img.shape[0], uv[:, 1]], 1))
    want = np.stack([np.bincount(v_idx, weights=samples[:, c], minlength=len(head.verts)) for c in range(3)], 1)
    want = want[own] / np.bincount(v_idx, minlength=len(head.verts))[own, None]
    np.testing.assert_allclose(colours, want, atol=1e-12)


def test_static_maps_and_eye_geometry_kept_on_disk(model, tmp_path, monkeypatch):
    """A new process reads the painted maps and the eyes' geometry back bit for bit, repaints
    after a code change or from a broken file, and refuses nothing."""
    monkeypatch.setenv("FACEGEN_CACHE", str(tmp_path))

    def fresh_caches():
        textures._static_png.cache_clear()
        textures._eye_geometry.cache_clear()

    fresh_caches()
    first = textures.interior_materials(model, 0, 3)
    files = sorted((tmp_path / "interior").glob("*.npz"))
    assert len(files) == 5  # four static maps and the eyes' geometry
    painted = []
    real = textures.teeth_gums_image
    monkeypatch.setattr(textures, "teeth_gums_image", lambda *a: painted.append(a) or real(*a))
    fresh_caches()
    again = textures.interior_materials(model, 0, 3)
    assert not painted  # read from disk
    assert [m.texture_png for m in again] == [m.texture_png for m in first]
    assert np.array_equal(again[2].image, first[2].image)  # the eyes map, from the stored geometry
    # A change to facegen's code: repainted, into the same files.
    monkeypatch.setattr(textures, "_code_digest", lambda: "another version")
    fresh_caches()
    assert [m.texture_png for m in textures.interior_materials(model, 0, 3)] == [m.texture_png for m in first]
    assert len(painted) == 1 and sorted((tmp_path / "interior").glob("*.npz")) == files
    # A broken file is painted again.
    for f in files:
        f.write_bytes(b"not a zip")
    fresh_caches()
    assert [m.texture_png for m in textures.interior_materials(model, 0, 3)] == [m.texture_png for m in first]
    assert len(painted) == 2
