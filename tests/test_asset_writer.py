"""facegen.assets: OBJ / GLB face assets, expression morph targets, the Khronos validator."""

from __future__ import annotations

import json
import os
import struct
import warnings
import zlib
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from synthetic import grid_mesh

from facegen.assets import (
    ALLOWED_WARNINGS,
    ensure_validator,
    expression_deltas,
    glb_bytes,
    gltf_validator,
    head_layout,
    obj_asset_bytes,
    skin_layout,
    split_seams,
    validate_glbs,
    write_asset,
)
from facegen.assets.preview import head_preview, preview_layout
from facegen.assets.writer import write_head_asset
from facegen.core.errors import BadInputError
from facegen.core.head import Component, Material
from facegen.io import kit
from facegen.io.images import png_bytes
from facegen.io.obj import read_obj, triangulate


def _png(width: int = 8, height: int = 4) -> bytes:
    """A real (tiny, RGB) PNG, so the validator can read the embedded image's header."""

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    rows = b"".join(b"\0" + bytes([200, 150, 120]) * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def _seam_template(n: int = 5):
    """An n x n grid whose right half maps into tile 1002: the middle column is a UV seam."""
    verts, polys, uvs = grid_mesh(n)
    half = n // 2
    right = (polys % n).min(1) >= half  # polygons right of the middle column
    uvs2 = np.concatenate([uvs * [0.5, 1.0], uvs * [0.5, 1.0] + [1.0, 0.0]])
    poly_uvs = np.where(right[:, None], polys + len(uvs), polys)
    used = np.unique(poly_uvs)
    remap = np.full(len(uvs2), -1)
    remap[used] = np.arange(len(used))
    polys = np.asarray(polys, dtype=np.int64)
    return SimpleNamespace(name="grid", verts=verts, n_verts=len(verts), polys=polys, tris=triangulate(polys),
                           uvs=uvs2[used], poly_uvs=remap[poly_uvs])


def _perturbed(template, seed: int = 0) -> np.ndarray:
    return template.verts + np.random.default_rng(seed).normal(scale=1.0, size=template.verts.shape)


def _read_glb(data: bytes):
    """(json document, accessor index -> numpy array) of a GLB written by glb_bytes."""
    magic, version, total = struct.unpack_from("<III", data)
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert (jtype, btype) == (0x4E4F534A, 0x004E4942) and jlen % 4 == 0 and blen % 4 == 0
    binary = data[28 + jlen:28 + jlen + blen]
    dtypes = {5126: "<f4", 5123: "<u2", 5125: "<u4"}
    widths = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}

    def accessor(i):
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        assert view["byteOffset"] % 4 == 0
        arr = np.frombuffer(binary, dtype=dtypes[acc["componentType"]], count=acc["count"] * widths[acc["type"]],
                            offset=view["byteOffset"] + acc.get("byteOffset", 0))
        return arr.reshape(acc["count"], -1)

    return doc, accessor


def _canonical(tris, corner_uvs):
    """Rotate each triangle to start at its smallest vertex (winding kept), then sort the rows."""
    shift = np.argmin(tris, axis=1)
    order = (np.arange(3)[None] + shift[:, None]) % 3
    tris = np.take_along_axis(tris, order, 1)
    corner_uvs = np.take_along_axis(corner_uvs, order[:, :, None], 1)
    rows = np.lexsort(tris.T[::-1])
    return tris[rows], corner_uvs[rows]


# --------------------------------------------------------------------------- seams


def test_split_seams_splits_only_seam_vertices():
    tp = _seam_template(5)
    vert_index, uv, tris = split_seams(tp)
    # The middle column (5 vertices) is on both tiles; every other vertex appears once.
    assert len(vert_index) == tp.n_verts + 5
    assert np.array_equal(np.bincount(vert_index) == 2, (np.arange(25) % 5) == 2)
    assert np.array_equal(vert_index[tris], tp.tris)
    assert np.allclose(uv[tris], tp.uvs[triangulate(tp.poly_uvs)])
    assert np.all(np.diff(vert_index) >= 0)  # sorted by template vertex
    assert len({(v, tuple(t)) for v, t in zip(vert_index, uv)}) == len(vert_index)  # one per (vertex, uv)


def test_glb_of_seam_mesh_shares_normals_and_maps_uv_to_image_space():
    tp = _seam_template(5)
    verts = _perturbed(tp)
    doc, accessor = _read_glb(glb_bytes(tp, verts, _png(), name="grid"))
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    vert_index, uv, tris = split_seams(tp)
    normals = accessor(attrs["NORMAL"])
    copies = np.nonzero(np.bincount(vert_index) == 2)[0]
    for v in copies:  # both copies of a seam vertex carry the same normal: no shading crease
        a, b = np.nonzero(vert_index == v)[0]
        assert np.array_equal(normals[a], normals[b])
    assert np.allclose(accessor(attrs["TEXCOORD_0"]), np.c_[uv[:, 0] / 2, 1 - uv[:, 1]], atol=1e-7)


# --------------------------------------------------------------------------- OBJ


def test_obj_round_trip_trimesh_and_read_obj(template, tmp_path):
    verts = _perturbed(template)
    obj, mtl = obj_asset_bytes(template, verts, asset_id="face_7", header_lines=["seed 7"])
    text = obj.decode()
    assert "mtllib face_7.mtl\n" in text and "usemtl skin\n" in text and "# seed 7\n" in text
    assert "millimetres" in text.split("\nv ")[0] and "+y up" in text.split("\nv ")[0]
    assert b"map_Kd face_7_albedo.png" in mtl
    (tmp_path / "face_7.obj").write_bytes(obj)
    (tmp_path / "face_7.mtl").write_bytes(mtl)
    (tmp_path / "face_7_albedo.png").write_bytes(_png())
    atlas_uv = template.uvs * [0.5, 1.0]

    # Our reader: same positions, the quads themselves, atlas-image UVs.
    mesh = read_obj(tmp_path / "face_7.obj")
    assert np.abs(mesh.verts - verts).max() <= 1e-6
    assert np.array_equal(mesh.polys, template.polys)
    assert np.abs(mesh.uvs[mesh.poly_uvs] - atlas_uv[template.poly_uvs]).max() <= 1e-6

    # trimesh keeping the vertex order: same positions, same triangles (it orders them its own way).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # trimesh's UV unmerging with maintain_order
        kept = trimesh.load(tmp_path / "face_7.obj", process=False, maintain_order=True, force="mesh")
    assert np.abs(kept.vertices - verts).max() <= 1e-6
    ours_uv = atlas_uv[triangulate(template.poly_uvs)]
    assert np.array_equal(_canonical(kept.faces, np.zeros((len(kept.faces), 3, 2)))[0],
                          _canonical(template.tris, ours_uv)[0])

    # trimesh splitting at seams (its default) gives every corner its UV: map split vertices back.
    split = trimesh.load(tmp_path / "face_7.obj", process=False, force="mesh")
    dist, original = cKDTree(verts).query(split.vertices)
    assert dist.max() <= 1e-6
    t_tris, t_uv = _canonical(original[split.faces], split.visual.uv[split.faces])
    o_tris, o_uv = _canonical(template.tris, ours_uv)
    assert np.array_equal(t_tris, o_tris)
    assert np.abs(t_uv - o_uv).max() <= 1e-6


# --------------------------------------------------------------------------- GLB


def test_glb_content(template):
    verts = _perturbed(template)
    deltas = [(f"t{k}", np.random.default_rng(k).normal(size=verts.shape)) for k in range(3)]
    doc, accessor = _read_glb(glb_bytes(template, verts, _png(), name="face_0", morph_targets=deltas))
    vert_index, uv, tris = split_seams(template)
    assert doc["asset"] == {"version": "2.0", "generator": "facegen"}
    mesh = doc["meshes"][0]
    prim = mesh["primitives"][0]
    pos = accessor(prim["attributes"]["POSITION"])
    assert np.array_equal(pos, (verts[vert_index] / 1000.0).astype(np.float32))
    assert np.abs(pos.astype(np.float64) * 1000.0 - verts[vert_index]).max() < 1e-4  # float32 in metres
    normals = accessor(prim["attributes"]["NORMAL"]).astype(np.float64)
    assert np.abs(np.linalg.norm(normals, axis=1) - 1).max() < 1e-6
    nose = np.nonzero(vert_index == template.vertex("nose_tip"))[0]
    assert normals[nose, 2].min() > 0.5  # outward: the nose tip's normal faces +z
    assert np.array_equal(accessor(prim["indices"]).reshape(-1, 3), tris)
    assert doc["accessors"][prim["indices"]]["componentType"] == 5123  # 11,657 vertices fit uint16
    assert mesh["extras"]["targetNames"] == ["t0", "t1", "t2"] and mesh["weights"] == [0.0] * 3
    for (_, d), target in zip(deltas, prim["targets"]):
        assert np.array_equal(accessor(target["POSITION"]), (d[vert_index] / 1000.0).astype(np.float32))
    material = doc["materials"][0]["pbrMetallicRoughness"]
    assert material["metallicFactor"] == 0.0 and material["baseColorTexture"] == {"index": 0}
    image = doc["images"][0]
    assert image["mimeType"] == "image/png"
    view = doc["bufferViews"][image["bufferView"]]
    assert view["byteLength"] == len(_png())


def test_same_inputs_same_bytes(template, tmp_path):
    verts = _perturbed(template)
    targets = [("a", np.ones_like(verts)), ("b", -np.ones_like(verts))]
    assert glb_bytes(template, verts, _png(), name="x", morph_targets=targets) == \
        glb_bytes(template, verts.copy(), _png(), name="x", morph_targets=[(n, d.copy()) for n, d in targets])
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = write_asset(tmp_path / "a", "f", template, verts, _png(), header_lines=["h"], morph_targets=targets)
    second = write_asset(tmp_path / "b", "f", template, verts, _png(), header_lines=["h"], morph_targets=targets)
    assert first == second
    assert sorted(first) == ["f.glb", "f.mtl", "f.obj", "f_albedo.png"]
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(first)


def test_skin_obj_is_the_whole_mesh_written_by_obj_bytes(template):
    """The skin OBJ takes its topology lines from the template's layout; they are what obj_bytes
    writes for the whole mesh (two faces on one layout, as a run writes them)."""
    from facegen.assets.writer import _header
    from facegen.io.obj import PolyMesh, obj_bytes

    layout = skin_layout(template)
    uv = np.asarray(template.uvs, dtype=np.float64) * np.array([0.5, 1.0])
    for seed in (0, 1):
        verts = _perturbed(template, seed)
        mesh = PolyMesh(verts=verts, polys=template.polys, uvs=uv, poly_uvs=template.poly_uvs)
        want = obj_bytes(mesh, header=_header("f", ["h"]), mtl_name="f.mtl", material="skin")
        assert obj_asset_bytes(template, verts, asset_id="f", header_lines=["h"], layout=layout)[0] == want


def test_bad_input_is_refused_and_nothing_written(template, tmp_path):
    verts = _perturbed(template)
    bad = verts.copy()
    bad[123, 1] = np.nan
    with pytest.raises(BadInputError, match="vertex|vertices") as err:
        write_asset(tmp_path, "f", template, bad, _png())
    assert err.value.key == "verts_mm" and "123" in str(err.value)
    with pytest.raises(BadInputError) as err:
        write_asset(tmp_path, "f", template, verts[:-1], _png())
    assert err.value.key == "verts_mm"
    inf_target = np.zeros_like(verts)
    inf_target[5, 0] = np.inf
    with pytest.raises(BadInputError) as err:
        write_asset(tmp_path, "f", template, verts, _png(), morph_targets=[("jawOpen", inf_target)])
    assert "morph_targets[0]" in err.value.key
    with pytest.raises(BadInputError) as err:
        write_asset(tmp_path, "f", template, verts, b"not a png")
    assert err.value.key == "albedo_png"
    with pytest.raises(BadInputError) as err:
        write_asset(tmp_path, "../f", template, verts, _png())
    assert err.value.key == "asset_id"
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- layouts


def test_a_kept_skin_layout_gives_the_same_bytes_and_fits_only_its_template(template, tmp_path):
    """load_models keeps one skin_layout per model: the writer's bytes are those it builds for
    itself without one, and a layout of another template is refused before anything is written."""
    layout = skin_layout(template)
    verts = _perturbed(template)
    for name in "abc":
        (tmp_path / name).mkdir()
    kept = write_asset(tmp_path / "a", "f", template, verts, _png(), header_lines=["h"], layout=layout)
    assert kept == write_asset(tmp_path / "b", "f", template, verts, _png(), header_lines=["h"])
    with pytest.raises(BadInputError) as err:
        write_asset(tmp_path / "c", "f", template, verts, _png(), layout=skin_layout(_seam_template()))
    assert err.value.key == "layout" and list((tmp_path / "c").iterdir()) == []


def _grid_head(seed: int = 0):
    """(head, materials): a seam grid as a two-component head, the lower rows 'skin', the upper
    ones 'patch' (sharing the middle row, as the sockets share the skin's seam vertices) in an
    opaque material whose map comes as PNG and as its array."""
    tp = _seam_template(6)
    n = len(tp.verts)
    upper = tp.polys.min(1) >= n // 2 - 6

    def component(name, material, rows):
        return Component(name, material, np.flatnonzero(rows), tp.polys[rows], tp.uvs, tp.poly_uvs[rows],
                         (0, n - 1), rigid=False)

    comps = (component("skin", "skin", ~upper), component("patch", "patch", upper))
    img = np.random.default_rng(seed).integers(0, 256, (8, 16, 3), dtype=np.uint8)
    materials = [Material("skin", texture_png=_png()), Material("patch", texture_png=png_bytes(img), image=img)]
    verts = _perturbed(tp, seed)
    return SimpleNamespace(verts=verts, components=comps, rigid={}), materials


def test_a_kept_head_layout_gives_the_same_bytes_and_fits_only_its_components(tmp_path):
    head, mats = _grid_head()
    layout = head_layout(head.components, len(head.verts), shared_maps=[mats[1].texture_png])
    for name in "abc":
        (tmp_path / name).mkdir()
    kept = write_head_asset(tmp_path / "a", "h", head, _png(), materials=mats, layout=layout)
    assert kept == write_head_asset(tmp_path / "b", "h", head, _png(), materials=mats)
    assert kept["h_patch.png"] == layout.map_digests[0][1]
    other, _ = _grid_head()  # the same polygons in other Component objects: another model's
    with pytest.raises(BadInputError) as err:
        write_head_asset(tmp_path / "c", "h", head, _png(), materials=mats,
                         layout=head_layout(other.components, len(head.verts)))
    assert err.value.key == "layout" and list((tmp_path / "c").iterdir()) == []


def test_a_kept_preview_layout_gives_the_same_preview():
    """head_preview from the model's PreviewLayout (map colours sampled once, weights kept per
    map size) is head_preview without one, for a map given as its array and as PNG only."""
    head, mats = _grid_head()
    skin_colors = np.random.default_rng(1).random((len(head.verts), 3))
    normals = np.random.default_rng(2).normal(size=head.verts.shape)
    for materials in (mats, [replace(m, image=None) for m in mats]):
        kept = preview_layout(head.components, materials)
        assert len(kept.weights) + len(kept.map_colors) == 1
        got = head_preview(head, skin_colors, materials, normals=normals, preview=kept)
        for a, b in zip(got, head_preview(head, skin_colors, materials, normals=normals)):
            np.testing.assert_array_equal(a, b)
    other, _ = _grid_head()
    with pytest.raises(BadInputError) as err:
        head_preview(head, skin_colors, mats, preview=preview_layout(other.components, mats))
    assert err.value.key == "preview"


# --------------------------------------------------------------------------- validator


@pytest.fixture(scope="module")
def validator():
    try:
        return ensure_validator()
    except gltf_validator.ValidatorUnavailable as e:
        if os.environ.get("CI"):
            pytest.fail(f"the glTF validator is required in CI: {e}")
        pytest.skip(f"glTF validator unavailable: {e}")


def test_glb_passes_khronos_validator(template, validator, tmp_path):
    verts = _perturbed(template)
    (tmp_path / "plain").mkdir()
    (tmp_path / "morph").mkdir()
    write_asset(tmp_path / "plain", "f", template, verts, _png(16, 8), formats=("glb",))
    targets = [(f"t{k}", np.random.default_rng(k).normal(size=verts.shape)) for k in range(3)]
    write_asset(tmp_path / "morph", "f", template, verts, _png(16, 8), morph_targets=targets, formats=("glb",))
    reports = validate_glbs([tmp_path / "plain" / "f.glb", tmp_path / "morph" / "f.glb"])
    for report in reports:
        assert report["numErrors"] == 0, report["messages"][:5]
        assert gltf_validator.problems(report) == []
        assert {m["code"] for m in report["messages"] if m["severity"] == 1} <= set(ALLOWED_WARNINGS)


def test_validator_without_node_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setenv(gltf_validator.ENV_VAR, str(tmp_path / "cache"))
    with pytest.raises(gltf_validator.ValidatorUnavailable, match="not found on PATH"):
        ensure_validator()


# --------------------------------------------------------------------------- expressions


def test_expression_deltas(kit_dir, template):
    deltas = expression_deltas(kit_dir)
    names = [n for n, _ in deltas]
    assert len(names) == 53 and len(set(names)) == 53
    assert not any(n.endswith(("_L", "_R")) for n in names)
    assert {"jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "browInnerUpLeft"} <= set(names)
    for _, d in deltas:
        assert d.shape == (kit.SKIN_VERTS, 3) and d.dtype == np.float32 and np.isfinite(d).all()
    by_name = dict(deltas)
    assert by_name["jawOpen"][template.vertex("chin"), 1] < -10.0  # the chin drops by centimetres
    blink = np.linalg.norm(by_name["eyeBlinkLeft"], axis=1)
    assert template.verts[blink.argmax(), 0] > 0  # "Left" is the subject's left, +x
    assert expression_deltas(kit_dir)[0][1] is deltas[0][1]  # cached
