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
from facegen.core.errors import BadInputError, MissingInputError
from facegen.run import limits
from facegen.run.names import RESERVED
from facegen.run.recipe import implicit_recipe, item_id, item_spec, parse_recipe, spec_hash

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
    # Bounds (docs/recipes.md, Limits): the parser and the schema refuse them alike.
    ("version: 1\nrandom: {count: 1000000000000}\n", "random.count", "at most 1,000,000"),
    ("version: 1\nrandom: {count: 1000001}\n", "random.count", "at most 1,000,000"),
    ("version: 1\ntextures: {resolution: 16384}\nrandom: {count: 1}\n", "textures.resolution", "at most 8,192"),
    ("version: 1\nseed: 9223372036854775808\nrandom: {count: 1}\n", "seed", "at most"),
    ("version: 1\noptions: {iterations: 1000000000}\nrandom: {count: 1}\n", "options.iterations", "at most 10,000"),
    ("version: 1\nfaces:\n  - {name: a, base: {seed: 1, index: 99999999999999999999}}\n", "faces[0].base.index",
     "at most"),
    ("version: 1\nfaces:\n  - {name: a, base: {seed: 1}, texture: {seed: 100000000000000000000}}\n",
     "faces[0].texture.seed", "at most"),
    # Names whose folder would collide with the run's own files or a random head (any case).
    ("version: 1\nfaces:\n  - {name: HEAD_0_00001, base: {seed: 1}}\n", "faces[0].name", "random heads"),
    ("version: 1\nfaces:\n  - {name: manifest.jsonl, base: {seed: 1}}\n", "faces[0].name", "the run's own files"),
    ("version: 1\nfaces:\n  - {name: Logs, base: {seed: 1}}\n", "faces[0].name", "the run's own files"),
    ("version: 1\nfaces:\n  - {name: logs., base: {seed: 1}}\n", "faces[0].name", "end in '.'"),
    ('version: 1\nfaces:\n  - {name: "a\\n", base: {seed: 1}}\n', "faces[0].name", "letters, digits"),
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


# --- names, bounds, missing inputs, mirrored handles (issue 17) ---------------------------------

FOLDER_NAMES = [n for n in RESERVED if not n.startswith(".")]  # a name cannot start with '.'


@pytest.mark.parametrize("name", FOLDER_NAMES + [n.upper() for n in FOLDER_NAMES] + [n.title() for n in FOLDER_NAMES])
def test_a_face_may_not_take_a_name_the_run_folder_uses(tmp_path, template, name):
    text = f"version: 1\nfaces:\n  - {{name: {name}, base: {{seed: 1}}}}\n"
    p = _write(tmp_path, text)
    with pytest.raises(BadInputError, match=r"key 'faces\[0\]\.name': .*the run's own files") as e:
        parse_recipe(p, template)
    assert str(e.value).startswith(f"{p}:3:")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(yaml.safe_load(text), SCHEMA)


@pytest.mark.parametrize("first,second", [("Anna", "anna"), ("a b", "A-B"), ("x.y", "X.Y")])
def test_two_faces_may_not_share_a_folder_ignoring_case(tmp_path, template, first, second):
    p = _write(tmp_path, f"version: 1\nfaces:\n  - {{name: {first}, base: {{seed: 1}}}}\n"
                         f"  - {{name: {second}, base: {{seed: 2}}}}\n")
    with pytest.raises(BadInputError, match=rf"{p}:4: key 'faces\[1\]\.name': '{second}' and '{first}' are one folder"):
        parse_recipe(p, template)


def test_item_ids_are_distinct_ignoring_case_and_none_is_reserved(tmp_path, template):
    p = _write(tmp_path, "version: 1\nseed: 4\nrandom: {count: 3}\nfaces:\n  - {name: Head 4 0, base: {seed: 1}}\n"
                         "  - {name: head_4, base: {seed: 2}}\n  - {name: reports, base: {seed: 3}}\n")
    recipe = parse_recipe(p, template)
    ids = [item_id(recipe, i) for i in range(recipe.count)]
    assert len({i.casefold() for i in ids}) == len(ids) == 6
    assert not [i for i in ids if i.casefold() in {r.casefold() for r in RESERVED}]


def test_the_schema_states_the_parsers_limits_and_reserved_names():
    props = SCHEMA["properties"]
    assert props["random"]["properties"]["count"]["maximum"] == limits.MAX_RANDOM_COUNT
    assert props["seed"]["maximum"] == limits.MAX_SEED
    assert SCHEMA["$defs"]["options"]["properties"]["iterations"]["maximum"] == limits.MAX_ITERATIONS
    assert max(props["textures"]["oneOf"][1]["properties"]["resolution"]["enum"]) == limits.MAX_RESOLUTION
    for name in FOLDER_NAMES + [n.upper() for n in FOLDER_NAMES] + ["HEAD_1_00002", "a.", "a\n"]:
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({"version": 1, "faces": [{"name": name, "base": {"seed": 1}}]}, SCHEMA)


def test_command_line_overrides_have_the_recipes_bounds(tmp_path, template):
    p = _write(tmp_path, "version: 1\nrandom: {count: 1}\n")
    with pytest.raises(BadInputError, match=r"key '--count': must be between 0 and 1,000,000"):
        parse_recipe(p, template, count=limits.MAX_RANDOM_COUNT + 1)
    with pytest.raises(BadInputError, match="key '--seed'"):
        parse_recipe(p, template, seed=limits.MAX_SEED + 1)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(BadInputError, match="key '--temperature': must be a finite number"):
            implicit_recipe(count=1, seed=0, out=tmp_path / "o", temperature=bad)


@pytest.mark.parametrize("args", [
    ["--count", "1", "--temperature", "nan"],
    ["--count", "1", "--temperature", "inf"],
    ["--count", str(limits.MAX_RANDOM_COUNT + 1)],
    ["--count", "1", "--resolution", "16384"],
    ["--count", "1", "--seed", str(limits.MAX_SEED + 1)],
])
def test_sample_refuses_bad_options_before_any_folder_exists(tmp_path, kit_dir, args):
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["sample", *args, "--out", str(out), "--no-textures", "--no-interior",
                                  "--no-pictures", "--src", str(kit_dir)])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and (r.exception is None or isinstance(r.exception, SystemExit))
    assert not out.exists()


def test_a_recipe_count_override_past_the_limit_writes_nothing(tmp_path, kit_dir):
    p = _write(tmp_path, "version: 1\ntextures: false\nrandom: {count: 1}\n")
    r = CliRunner().invoke(main, ["sample", str(p), "--count", "1000000000000", "--out", str(tmp_path / "out"),
                                  "--src", str(kit_dir)])
    assert r.exit_code == 2 and "--count" in r.output
    assert sorted(x.name for x in tmp_path.iterdir()) == ["recipe.yaml"]


def test_a_missing_base_exits_3_and_a_bad_one_2(tmp_path, template, kit_dir):
    (tmp_path / "bad.obj").write_text("v 1 2\n")
    (tmp_path / "not-a-dataset").mkdir()
    cases = [("{obj: nothere.obj}", 3, "base.obj", "not found"), ("{dataset: nothere, index: 0}", 3, "base.dataset",
             "not found"), ("{obj: bad.obj}", 2, "base.obj", "'v' line"), ("{dataset: not-a-dataset, index: 0}", 2,
             "base.dataset", "no dataset.json")]
    for base, code, key, message in cases:
        p = _write(tmp_path, f"version: 1\ntextures: false\nfaces:\n  - name: a\n    base: {base}\n")
        error = MissingInputError if code == 3 else BadInputError
        with pytest.raises(error) as e:
            parse_recipe(p, template)
        assert type(e.value) is error and str(e.value).startswith(f"{p}:5: key 'faces[0].{key}'") and message in str(e.value)
        for cmd in (["validate", str(p)], ["sample", str(p), "--no-pictures"]):
            r = CliRunner().invoke(main, [*cmd, "--src", str(kit_dir)])
            assert r.exit_code == code and f"{p}:5: key 'faces[0].{key}'" in r.output, (cmd, r.output)
        assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.obj", "not-a-dataset", "recipe.yaml"]


@pytest.mark.parametrize("vertex", ["nose_tip", "chin", "lip_upper_middle"])
def test_a_mirrored_handle_on_the_mid_plane_is_refused(tmp_path, template, kit_dir, vertex):
    i = template.vertex(vertex)
    assert template.mirror[i] == i  # these landmarks lie on x = 0
    for v in (vertex, i):  # by name and by index
        p = _write(tmp_path, f"version: 1\ntextures: false\nfaces:\n  - name: a\n    base: {{seed: 1}}\n    edits:\n"
                             f"      - handles:\n          - {{vertex: {v}, displacement: [0, 0, 2], symmetric: true}}\n")
        with pytest.raises(BadInputError, match=rf"{p}:8: key 'faces\[0\]\.edits\[0\]\.handles\[0\]\.symmetric': "
                                                rf"vertex {i} lies on the mid-plane"):
            parse_recipe(p, template)
    r = CliRunner().invoke(main, ["edit", str(p), "--no-pictures", "--src", str(kit_dir)])
    assert r.exit_code == 2 and "mid-plane" in r.output
    assert sorted(x.name for x in tmp_path.iterdir()) == ["recipe.yaml"]
    # Without 'symmetric' the same handle is fine.
    parse_recipe(_write(tmp_path, p.read_text().replace(", symmetric: true", "")), template)
