"""Hair cards (issue 22): growth on a tiny synthetic scalp, the skin-penetration check, the cards
following the scalp and its morph targets, the style draw, the strand map, the recipe keys, and
a complete head's .glb with hair and LODs through the Khronos validator."""

from __future__ import annotations

import json
import struct
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest
from synthetic import grid_mesh

from facegen.core.errors import BadInputError
from facegen.hair.cards import grow_cards, hair_region, hair_topology, skin_depths
from facegen.hair.dress import follow_matrix, hair_color, hair_material
from facegen.hair.strands import STRAND_PX, strand_map
from facegen.hair.styles import FREQUENCIES, STYLE_NAMES, STYLES, HairSetting, Style, draw_style
from facegen.io.obj import triangulate
from facegen.meshops.shapes import icosphere

# Hair everywhere (a hairline far below the grid), flowing down -y along the sheet.
FLAT = Style("flat", cards=40, length_mm=24.0, segments=3, width_mm=4.0, lift_mm=1.0, layer_mm=0.5, gravity=0.0,
             hairline=(-1e3,) * 5, origin=(0.0, 1e3, 0.0))


def _scalp(n=9, bump=0.0):
    """A tiny synthetic 'template': an n x n grid (10 mm spacing) facing +z, all scalp."""
    verts, polys, uvs = grid_mesh(n)
    verts = verts.copy()
    verts[:, 2] += bump * np.sin(verts[:, 0] / 15.0) * np.cos(verts[:, 1] / 15.0)
    tris = triangulate(polys)
    return SimpleNamespace(verts=verts, tris=tris, n_verts=len(verts), parts=SimpleNamespace(names=("scalp_neck",)),
                           part_ids=np.zeros(len(verts), np.int64))


def test_cards_grow_on_a_tiny_scalp():
    scalp = _scalp()
    topo = hair_topology(scalp, FLAT)
    again = hair_topology(scalp, FLAT)
    assert (topo.root_tris == again.root_tris).all() and (topo.root_bary == again.root_bary).all()  # a fixed draw
    s = FLAT.segments
    assert topo.n_verts == 40 * 2 * (s + 1) and topo.polys.shape == (40 * s, 4)
    assert topo.polys.max() == topo.n_verts - 1 and (topo.uvs >= 0).all() and (topo.uvs <= 1).all()
    cards = grow_cards(topo, scalp.verts, scalp.tris).reshape(40, s + 1, 2, 3)
    centre = cards.mean(2)
    # the root row sits lift_mm off the sheet at the root, each later row layer_mm higher
    np.testing.assert_allclose(centre[:, :, 2], np.tile(FLAT.lift_mm + FLAT.layer_mm * np.arange(s + 1), (40, 1)), atol=1e-6)
    steps = np.linalg.norm(np.diff(centre, axis=1), axis=2)
    assert np.allclose(steps[:, 1:], FLAT.length_mm / s, rtol=0.1)  # rows step the card's length along it
    assert (np.diff(centre[:, :, 1], axis=1) < 0).all()  # flowing down -y, away from the origin
    width = np.linalg.norm(cards[:, :, 1] - cards[:, :, 0], axis=2)
    np.testing.assert_allclose(width[:, 0], FLAT.width_mm, rtol=1e-6)
    np.testing.assert_allclose(width[:, -1], FLAT.width_mm / 2, rtol=1e-6)  # tapering to half at the tip
    # normals of the card quads point away from the skin (+z): counter-clockwise seen from outside
    q = cards.reshape(-1, 3)[topo.polys]
    n = np.cross(q[:, 1] - q[:, 0], q[:, 3] - q[:, 0])
    assert (n[:, 2] > 0).all()


def test_cards_follow_the_scalp_and_stay_outside_it():
    flat, bumpy = _scalp(), _scalp(bump=4.0)
    topo = hair_topology(flat, FLAT)  # decided once; grown on another shape of the same topology
    cards = grow_cards(topo, bumpy.verts, bumpy.tris)
    depth = skin_depths(cards, bumpy.verts, bumpy.tris)
    assert depth.max() <= -0.4  # every card point outside the skin (by MIN_CLEARANCE_MM, nearly)
    roots = np.einsum("ij,ijk->ik", topo.root_bary, bumpy.verts[topo.root_corners])
    first = cards.reshape(40, -1, 2, 3)[:, 0].mean(1)
    assert np.linalg.norm(first - roots, axis=1).max() < FLAT.lift_mm + 0.1  # rooted on the new scalp


def test_the_penetration_check_measures_depth_inside():
    verts, tris = icosphere(3, radius=50.0)
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    inside = skin_depths(dirs * 47.0, verts, tris)
    outside = skin_depths(dirs * 53.0, verts, tris)
    assert np.allclose(inside, 3.0, atol=0.3) and np.allclose(outside, -3.0, atol=0.3)


def test_cards_follow_the_morph_targets_of_the_scalp():
    scalp = _scalp()
    topo = hair_topology(scalp, FLAT)
    follow = follow_matrix(topo, scalp.n_verts)
    delta = np.zeros((scalp.n_verts, 3))
    delta[:, 2] = 2.0
    np.testing.assert_allclose(follow @ delta, np.tile([0.0, 0.0, 2.0], (topo.n_verts, 1)), atol=1e-12)


def test_styles_are_drawn_with_their_frequencies_from_seed_and_item():
    assert set(FREQUENCIES) == set(STYLE_NAMES) and abs(sum(FREQUENCIES.values()) - 1) < 1e-12
    draws = [draw_style(0, i) for i in range(4000)]
    for name, f in FREQUENCIES.items():
        assert abs(draws.count(name) / len(draws) - f) < 0.03, name
    assert draws == [draw_style(0, i) for i in range(4000)]  # item i depends only on (seed, i)
    assert HairSetting("short").style_for(0, 3) == "short"


def test_strand_map_is_masked_strands_in_the_hair_colour():
    dark, light = strand_map("short", hair_color(0, 0, grey=0.0) * 0 + 0.02), strand_map("short", [0.6, 0.45, 0.3])
    assert dark.shape == (STRAND_PX, STRAND_PX, 4) and dark.dtype == np.uint8
    assert (dark[..., 3] == light[..., 3]).all()  # the pattern is the style's, the colour the head's
    assert (dark[..., 3] > 127).mean() > 0.2 and (dark[..., 3] < 128).mean() > 0.1  # strands and gaps
    assert dark[..., :3].mean() < light[..., :3].mean()
    mat = hair_material("short", [0.2, 0.1, 0.05])
    assert mat.alpha_mode == "MASK" and mat.double_sided and mat.texture_png.startswith(b"\x89PNG")
    assert (strand_map("short", [0.2, 0.1, 0.05]) == strand_map("short", [0.2, 0.1, 0.05])).all()


def test_every_style_has_scalp_on_the_template(template):
    for name, st in STYLES.items():
        region = hair_region(template, st)
        assert 500 < region.sum() < template.n_verts / 2, name
    front = np.asarray(template.verts)[:, 2] > 60
    assert hair_region(template, STYLES["receding"])[front].sum() < hair_region(template, STYLES["short"])[front].sum()


def test_recipe_hair_keys(template, tmp_path):
    from facegen.commands.run import HAIR_CHOICES
    from facegen.run.recipe import hair_setting, implicit_recipe, item_spec, parse_recipe

    assert set(HAIR_CHOICES) == {*STYLE_NAMES, "random"}
    p = tmp_path / "r.yaml"
    p.write_text(textwrap.dedent("""\
        version: 1
        hair: {style: short, density: 0.5, grey: 0.4}
        random: {count: 1}
        """))
    recipe = parse_recipe(p, template)
    assert recipe.hair == HairSetting("short", 0.5, 0.4) and item_spec(recipe, 0)["hair"]["style"] == "short"
    for bad, key in (("{style: mohawk}", "hair.style"), ("{density: 3}", "hair.density"), ("{grey: 2}", "hair.grey")):
        p.write_text(f"version: 1\nhair: {bad}\n")
        with pytest.raises(BadInputError) as err:
            parse_recipe(p, template)
        assert err.value.key == key
    p.write_text("version: 1\nhair: false\nrandom: {count: 1}\n")
    off = parse_recipe(p, template)
    assert hair_setting(off) is None and "hair" not in item_spec(off, 0)
    assert hair_setting(implicit_recipe(count=1, seed=0, out=tmp_path)) == HairSetting()  # on by default
    assert hair_setting(implicit_recipe(count=1, seed=0, out=tmp_path, hair=HairSetting())) == HairSetting()


# --------------------------------------------------------------------------- a complete head


@pytest.fixture(scope="module")
def model(kit_dir):
    from facegen.interior import load_interior_model

    return load_interior_model(kit_dir)


def test_head_with_hair_and_lods_passes_the_validator(model, template, validator, tmp_path):
    from facegen.assets import gltf_validator
    from facegen.assets.hair import HairLayouts, dress_head
    from facegen.assets.layout import MAX_LODS, lod_layouts
    from facegen.assets.preview import thumbnail
    from facegen.assets.writer import head_normals, write_head_asset
    from facegen.interior import complete_head, interior_materials
    from facegen.io.images import png_bytes

    mats = interior_materials(model, 0, 0)
    shared = tuple(m.texture_png for m in mats if m.texture_png is not None and m.image is None)
    kit = HairLayouts(template, model.components, model.neutral, mats, shared,
                      lod_layouts(model.components, model.neutral, MAX_LODS))
    head = complete_head(model, model.neutral[: template.n_verts])
    morphs = [("up", np.tile(np.float32([0, 1, 0]), (len(model.neutral), 1)))]
    dressed, materials, dmorphs, sl, metrics = dress_head(kit, HairSetting("short"), head, mats, morphs, seed=0,
                                                          stream=0, color_source=(0, 0))
    assert metrics["style"] == "short" and dressed.components[-1].name == "hair"
    assert len(dressed.verts) == len(head.verts) + sl.topology.n_verts
    assert np.allclose(dmorphs[0][1][len(head.verts):], [0, 1, 0])  # the cards move with the scalp
    albedo = np.full((8, 16, 3), 150, np.uint8)
    files = write_head_asset(tmp_path, "h", dressed, png_bytes(albedo), materials=materials, morph_targets=dmorphs,
                             layout=sl.layout, lods=sl.lods)
    assert "h_hair.png" in files and "h_lod3.obj" in files
    assert b"\ng hair\nusemtl hair\n" in (tmp_path / "h.obj").read_bytes()
    assert b"map_d h_hair.png" in (tmp_path / "h.mtl").read_bytes()
    data = (tmp_path / "h.glb").read_bytes()
    doc = json.loads(data[20 : 20 + struct.unpack("<I", data[12:16])[0]])
    hair = next(m for m in doc["materials"] if m["name"] == "hair")
    assert hair["alphaMode"] == "MASK" and hair["doubleSided"] is True
    counts = [doc["accessors"][m["primitives"][0]["indices"]]["count"] for m in doc["meshes"]
              if m["name"].startswith("hair")]
    assert counts == sorted(counts, reverse=True) and len(counts) == MAX_LODS  # fewer cards per level
    report = gltf_validator.validate_glbs([tmp_path / "h.glb"])[0]
    assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"][:5]
    # the thumbnail shows the hair: the scalp is drawn in another colour than without it
    bald = thumbnail(template, head.verts[: template.n_verts], albedo, head, mats, rest=model.neutral)
    hairy = thumbnail(template, head.verts[: template.n_verts], albedo, dressed, materials, rest=sl.rest,
                      normals=head_normals(dressed, sl.layout), preview=sl.preview)
    top = (slice(0, 60), slice(60, 196))
    assert np.abs(bald[top].astype(int) - hairy[top].astype(int)).mean() > 10
