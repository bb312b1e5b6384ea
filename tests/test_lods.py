"""Levels of detail (issue 22): the vertex-subset decimation with UVs, one topology per level for
every head, the .glb with MSFT_lod through the Khronos validator, the LODs' distance to LOD 0, and
the recipe key / option."""

from __future__ import annotations

import json
import struct
import textwrap
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner
from synthetic import grid_mesh

from facegen.assets import gltf_validator
from facegen.assets.layout import LOD_RATIOS, MAX_LODS, lod_layouts
from facegen.assets.writer import head_glb_bytes, write_head_asset
from facegen.core.errors import BadInputError
from facegen.io.images import png_bytes
from facegen.io.obj import triangulate
from facegen.meshops.lodchain import decimation_chain, surface_distances

ROOT = Path(__file__).resolve().parents[1]


def _grid(n=24):
    verts, polys, uvs = grid_mesh(n)
    rng = np.random.default_rng(0)
    verts = verts + np.c_[np.zeros((len(verts), 2)), rng.normal(0, 0.3, len(verts))]  # a bumpy sheet
    tris = triangulate(polys)
    return verts, tris, tris.copy(), uvs


def test_levels_keep_the_boundary_and_reach_their_share():
    verts, tris, tri_uvs, uvs = _grid()
    levels = decimation_chain(verts, tris, tri_uvs, uvs, LOD_RATIOS)
    n = 24
    border = {r * n + c for r in range(n) for c in range(n) if r in (0, n - 1) or c in (0, n - 1)}
    previous = set(range(len(verts)))
    for ratio, lv in zip(LOD_RATIOS, levels):
        used = set(lv.tris.ravel().tolist())
        assert border <= used  # open-boundary vertices are never removed
        assert used <= previous  # each level is a subset of the one before
        previous = used
        assert len(lv.tris) <= round(ratio * len(tris)) + 1
        assert len(lv.tris) >= 0.8 * ratio * len(tris)
        assert (lv.tri_uvs == lv.tris).all()  # one UV per vertex here: each corner keeps its vertex's UV
        # same orientation as the fine triangles they came from (no flips)
        n_fine = np.cross(*(verts[tris[lv.source]][:, k] - verts[tris[lv.source]][:, 0] for k in (1, 2)))
        n_lod = np.cross(*(verts[lv.tris][:, k] - verts[lv.tris][:, 0] for k in (1, 2)))
        assert ((n_fine * n_lod).sum(1) > 0).all()
    again = decimation_chain(verts, tris, tri_uvs, uvs, LOD_RATIOS)
    assert all((a.tris == b.tris).all() and (a.tri_uvs == b.tri_uvs).all() for a, b in zip(levels, again))


def test_uv_seam_vertices_stay_and_keep_their_side():
    verts, tris, _, uvs = _grid()
    n = 24
    # A seam down column 12: the right half's triangles use a second copy of every UV.
    right = (verts[tris, 0] > verts[12, 0] + 1e-9).any(1)
    tri_uvs = np.where(right[:, None], tris + len(uvs), tris)
    uvs2 = np.concatenate([uvs, uvs + [1.0, 0.0]])
    levels = decimation_chain(verts, tris, tri_uvs, uvs2, LOD_RATIOS)
    seam = {r * n + 12 for r in range(n)}
    for lv in levels:
        assert seam <= set(lv.tris.ravel().tolist())
        side = (lv.tri_uvs >= len(uvs)).any(1)
        assert ((lv.tri_uvs >= len(uvs)) == side[:, None]).all()  # no triangle mixes the two sides' UVs
        assert (lv.tri_uvs % len(uvs) == lv.tris).all()


def test_fixed_vertices_and_bad_ratios():
    verts, tris, tri_uvs, uvs = _grid()
    fixed = np.zeros(len(verts), bool)
    fixed[[30, 60, 100]] = True
    for lv in decimation_chain(verts, tris, tri_uvs, uvs, (0.3,), fixed=fixed):
        assert {30, 60, 100} <= set(lv.tris.ravel().tolist())
    with pytest.raises(BadInputError):
        decimation_chain(verts, tris, tri_uvs, uvs, (0.25, 0.5))
    with pytest.raises(BadInputError):
        decimation_chain(verts, tris, tri_uvs[:, :2], uvs, (0.5,))


# --------------------------------------------------------------------------- complete heads


@pytest.fixture(scope="module")
def model(kit_dir):
    from facegen.interior import load_interior_model

    return load_interior_model(kit_dir)


@pytest.fixture(scope="module")
def lods(model):
    return lod_layouts(model.components, model.neutral, MAX_LODS)


@pytest.fixture(scope="module")
def heads(model, kit_dir):
    from facegen.interior import complete_head
    from facegen.io import kit

    basis = kit.read_identity_basis(Path(kit_dir))
    w = np.random.default_rng(1).standard_normal(len(basis.modes))
    return [complete_head(model, model.neutral[: kit.SKIN_VERTS]),
            complete_head(model, basis.neutral + np.tensordot(w, basis.modes, 1))]


def _materials(model):
    from facegen.interior import interior_materials

    return interior_materials(model, 0, 0)


def _png():
    return png_bytes(np.full((8, 16, 3), 180, np.uint8))


def test_lod_layouts_are_cached_by_content_and_rebuilt_alike(model, lods, tmp_path, monkeypatch):
    again = lod_layouts(model.components, model.neutral, 3)  # from the cache
    assert len(again) == 2 and [x.level for x in again] == [1, 2]
    for a, b in zip(lods, again):
        assert (a.used == b.used).all()
        for ca, cb in zip(a.components, b.components):
            assert (ca.polys == cb.polys).all() and (ca.poly_uvs == cb.poly_uvs).all() and (ca.uvs == cb.uvs).all()
    assert lod_layouts(model.components, model.neutral, 1) == ()
    with pytest.raises(ValueError):
        lod_layouts(model.components, model.neutral, MAX_LODS + 1)


def _obj_parts(path: Path) -> tuple[np.ndarray, bytes]:
    """(v rows, everything after the v lines) of an OBJ."""
    lines = path.read_bytes().splitlines(keepends=True)
    v = [ln for ln in lines if ln.startswith(b"v ")]
    last = max(i for i, ln in enumerate(lines) if ln.startswith(b"v "))
    return np.array([[float(x) for x in ln.split()[1:]] for ln in v]), b"".join(lines[last + 1 :])


def test_every_head_shares_each_levels_topology(model, lods, heads, tmp_path):
    mats = _materials(model)
    tails = []
    for i, head in enumerate(heads):
        folder = tmp_path / f"h{i}"
        folder.mkdir()
        files = write_head_asset(folder, "h", head, _png(), materials=mats, lods=lods)
        assert {f"h_lod{k}.obj" for k in (1, 2, 3)} <= set(files)
        per_level = []
        for lod in lods:
            v, tail = _obj_parts(folder / f"h_lod{lod.level}.obj")
            assert len(v) == len(lod.used)
            np.testing.assert_allclose(v, np.asarray(head.verts)[lod.used], atol=1e-6)  # a subset of the head's
            assert b"mtllib h.mtl" in (folder / f"h_lod{lod.level}.obj").read_bytes()
            per_level.append(tail)
        tails.append(per_level)
    assert tails[0] == tails[1]  # the same faces, UVs, groups for both heads at every level
    # components stay joined: every vertex a socket shares with the skin at LOD 0 is kept
    for lod in lods:
        skin, socket = lod.used[lod.components[0].polys[:, :3]], lod.used[lod.components[1].polys[:, :3]]
        full_skin = np.unique(model.components[0].polys)
        full_socket = np.unique(model.components[1].polys)
        shared = np.intersect1d(full_skin, full_socket)
        assert np.isin(shared, skin).all() and np.isin(shared, socket).all()


def _glb_json(data: bytes) -> dict:
    length = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20 : 20 + length])


def test_without_lods_the_glb_has_no_extension(model, heads):
    plain = head_glb_bytes(heads[0], name="h", materials=_materials(model), albedo_png=_png())
    assert plain == head_glb_bytes(heads[0], name="h", materials=_materials(model), albedo_png=_png(), lods=())
    assert "extensionsUsed" not in _glb_json(plain) and b"MSFT_lod" not in plain
    with pytest.raises(BadInputError) as err:
        head_glb_bytes(heads[0], name="h", materials=_materials(model), albedo_png=_png(), lods=["not a level"])
    assert err.value.key == "lods[0]"


def test_glb_with_lods_and_morph_targets_passes_the_validator(model, lods, heads, validator, tmp_path):
    head = heads[1]
    rng = np.random.default_rng(3)
    targets = [(f"t{k}", rng.normal(0, 0.5, np.asarray(head.verts).shape).astype(np.float32)) for k in range(2)]
    write_head_asset(tmp_path, "h", head, _png(), materials=_materials(model), lods=lods, morph_targets=targets,
                     formats=("glb",))
    data = (tmp_path / "h.glb").read_bytes()
    doc = _glb_json(data)
    assert doc["extensionsUsed"] == ["MSFT_lod"]
    ids = doc["nodes"][0]["extensions"]["MSFT_lod"]["ids"]
    assert [doc["nodes"][i]["name"] for i in ids] == ["h_lod1", "h_lod2", "h_lod3"]
    assert len(doc["nodes"][0]["extras"]["MSFT_screencoverage"]) == len(ids) + 1
    assert len(doc["meshes"]) == 4 * len(model.components)
    assert doc["meshes"][len(model.components)]["extras"]["targetNames"] == ["t0", "t1"]  # skin LOD 1 morphs too
    report = gltf_validator.validate_glbs([tmp_path / "h.glb"])[0]
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"][:5]
    assert gltf_validator.problems(report) == []
    # what is left are infos: the validator does not know MSFT_lod, and the levels are in no scene
    assert {m["code"] for m in report["messages"]} <= {"UNSUPPORTED_EXTENSION", "UNUSED_OBJECT"}


def test_lods_stay_within_their_distance_of_lod0(lods, heads):
    limits = {1: 0.5, 2: 1.0, 3: 2.0}  # mm, issue 22
    full_t = np.concatenate([triangulate(np.asarray(c.polys)) for c in heads[1].components])
    v = np.asarray(heads[1].verts)
    rng = np.random.default_rng(0)
    probe = rng.choice(np.unique(full_t), 4000, replace=False)
    for lod in lods:
        t = np.concatenate([triangulate(np.asarray(c.polys)) for c in lod.components])
        d = surface_distances(v[probe], v[lod.used], t)
        assert d.mean() <= limits[lod.level] / 2, (lod.level, d.mean())  # measured: 0.04 / 0.17 / 0.44 mm
    shares = [sum(len(c.polys) for c in lod.components) / len(full_t) for lod in lods]
    assert shares[0] == pytest.approx(0.5, abs=0.02) and shares[1] == pytest.approx(0.25, abs=0.02)
    assert shares[2] < 0.16  # the eyelashes, teeth and lacrimal strips stop short of 12.5 %


# --------------------------------------------------------------------------- recipe and option


def test_recipe_key_and_option(template, tmp_path):
    from facegen.commands import main
    from facegen.commands.run import MAX_LODS as CLI_MAX
    from facegen.run.recipe import MAX_LODS as RECIPE_MAX
    from facegen.run.recipe import implicit_recipe, item_spec, parse_recipe

    assert CLI_MAX == RECIPE_MAX == MAX_LODS
    schema = json.loads((ROOT / "facegen" / "schemas" / "recipe.schema.json").read_text())
    p = tmp_path / "r.yaml"
    p.write_text(textwrap.dedent("""\
        version: 1
        lods: 4
        random: {count: 2}
        """))
    recipe = parse_recipe(p, template)
    assert recipe.lods == 4 and item_spec(recipe, 0)["lods"] == 4
    jsonschema.validate({"version": 1, "lods": 4}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"version": 1, "lods": 5}, schema)
    p.write_text("version: 1\nlods: 5\n")
    with pytest.raises(BadInputError) as err:
        parse_recipe(p, template)
    assert err.value.key == "lods"
    plain = implicit_recipe(count=1, seed=0, out=tmp_path)
    assert plain.lods == 0 and "lods" not in item_spec(plain, 0)  # runs without LODs hash as before
    res = CliRunner().invoke(main, ["sample", "--count", "1", "--out", str(tmp_path / "o"), "--lods", "9"])
    assert res.exit_code == 2 and "--lods" in res.output
    assert not (tmp_path / "o").exists()
