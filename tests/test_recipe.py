"""The one recipe schema: the shipped JSON Schema and the parser agree on the examples and on bad
recipes, `facegen validate`, part-wise control of the latent, and resume keys per item."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from facegen.commands import main
from facegen.core.errors import BadInputError
from facegen.run.recipe import item_spec, parse_recipe, spec_hash

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "facegen" / "schemas" / "recipe.schema.json").read_text())
EXAMPLES = sorted((ROOT / "recipes").glob("*.yaml"))


def _write(tmp_path, text, name="recipe.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_the_schema_is_valid_and_accepts_every_example(template):
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    assert len(EXAMPLES) >= 3
    for path in EXAMPLES:
        jsonschema.validate(yaml.safe_load(path.read_text()), SCHEMA)
        parse_recipe(path, template)


BAD = [
    ("version: 1\nrandom: {count: 2, colour: red}\n", "random.colour", "unknown key"),
    ("version: 2\nrandom: {count: 2}\n", "version", "version 1"),
    ("version: 1\nformats: [obj, fbx]\nrandom: {count: 2}\n", "formats[1]", "expected one of"),
    ("version: 1\nrandom: {count: 2, parts: {snout: {temperature: 2}}}\n", "random.parts.snout", "unknown key"),
    ("version: 1\nrandom: {count: 2, parts: {nose: {temperature: -1}}}\n", "random.parts.nose.temperature", ">= 0"),
    ("version: 1\ntextures: {resolution: 300}\nrandom: {count: 1}\n", "textures.resolution", "power of two"),
    ("version: 1\nseed: -3\nrandom: {count: 1}\n", "seed", ">= 0"),
    ("version: 1\nfaces:\n  - {name: a, base: {seed: 1}, parts: {nose: {from: b}}}\n", "faces[0].parts.nose.from",
     "no face named 'b'"),
    ("version: 1\nfaces:\n  - {name: a, base: {seed: 1}, parts: {nose: {resample: true, from: {seed: 2}}}}\n",
     "faces[0].parts.nose", "not both"),
    ("version: 1\nfaces:\n  - {name: head_0_00001, base: {seed: 1}}\n", "faces[0].name", "random heads"),
]


@pytest.mark.parametrize("text,key,message", BAD)
def test_bad_recipes_are_refused_by_the_parser_and_the_schema(tmp_path, template, text, key, message):
    p = _write(tmp_path, text)
    with pytest.raises(BadInputError) as e:
        parse_recipe(p, template)
    assert f"key '{key}'" in str(e.value) and message in str(e.value) and f"{p}:" in str(e.value)
    if "head_0" not in text and "from: b" not in text:  # names and references the schema cannot know
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(yaml.safe_load(text), SCHEMA)


def test_a_recipe_that_makes_nothing_is_refused(tmp_path, template):
    with pytest.raises(BadInputError, match="makes nothing"):
        parse_recipe(_write(tmp_path, "version: 1\n"), template)


def test_validate_command(tmp_path, kit_dir):
    good = ROOT / "recipes" / "part-mix.yaml"
    r = CliRunner().invoke(main, ["validate", str(good), "--src", str(kit_dir)])
    assert r.exit_code in (0, 3), r.output  # 3 only where the texture models are not installed
    if r.exit_code == 0:
        assert "ok — 5 assets" in r.output
    bad = _write(tmp_path, "version: 1\nrandom: {count: 2}\nfaces:\n  - {name: a, base: {seed: 1}, edits: "
                 "[{handles: [{vertex: nose_tipp, displacement: [1, 0, 0]}]}]}\n")
    r = CliRunner().invoke(main, ["validate", str(bad), "--src", str(kit_dir)])
    assert r.exit_code == 2 and "nose_tipp" in r.output and f"{bad}:" in r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["recipe.yaml"]  # validate writes nothing


@pytest.fixture(scope="module")
def models(template):
    from facegen.run.heads import Models
    from facegen.shape.load import load_shape_model

    return Models(load_shape_model(None, template), template)


def test_part_controls_move_only_their_sub_latent(tmp_path, template, models):
    from facegen.run.heads import item_latent

    p = _write(tmp_path, """\
    version: 1
    faces:
      - {name: donor, base: {seed: 11}}
      - {name: original, base: {seed: 3}}
      - {name: swapped, base: {seed: 3}, parts: {nose: {from: donor}}}
      - {name: fresh, base: {seed: 3}, parts: {mouth: {resample: true}}}
      - {name: calm, base: {seed: 3}, parts: {chin: {temperature: 0}}}
      - {name: other, base: {seed: 3}, parts: {nose: {from: {seed: 11}}}}
    random: {count: 2, parts: {eyes: {temperature: 0}}}
    """)
    recipe = parse_recipe(p, template)
    z = {i: item_latent(models, recipe, i)[0] for i in range(recipe.count)}
    sl = {n: models.shape.config.part_slices()[template.parts.index(n)] for n in template.parts.names}
    mean = models.shape.prior_mean.numpy()

    def same_outside(a, b, part):
        keep = np.ones(len(a), bool)
        keep[sl[part]] = False
        return np.array_equal(a[keep], b[keep]) and not np.array_equal(a[sl[part]], b[sl[part]])

    assert same_outside(z[2], z[1], "nose") and np.array_equal(z[2][sl["nose"]], z[0][sl["nose"]])
    assert np.array_equal(z[5], z[2])  # the face by name or by its base: the same nose
    assert same_outside(z[3], z[1], "mouth")
    assert same_outside(z[4], z[1], "chin") and np.allclose(z[4][sl["chin"]], mean[sl["chin"]])
    assert np.allclose(z[6][sl["eyes"]], mean[sl["eyes"]]) and not np.allclose(z[6], z[7])
    # A resampled part is the item's own draw: the same in another run, another for another item.
    assert np.array_equal(item_latent(models, recipe, 3)[0], z[3])


def test_resume_keys_change_only_for_the_items_that_change(tmp_path, template):
    a = parse_recipe(_write(tmp_path, "version: 1\nseed: 2\nrandom: {count: 3}\nfaces:\n  - {name: a, base: {seed: 1}}\n"),
                     template)
    b = parse_recipe(_write(tmp_path, "version: 1\nseed: 2\nrandom: {count: 5}\nfaces:\n  - {name: a, base: {seed: 1},"
                                      " parts: {nose: {temperature: 0.5}}}\n", "b.yaml"), template)
    keys_a = [spec_hash(item_spec(a, i)) for i in range(a.count)]
    keys_b = [spec_hash(item_spec(b, i)) for i in range(b.count)]
    assert keys_a[1:] == keys_b[1:4] and keys_a[0] != keys_b[0]
