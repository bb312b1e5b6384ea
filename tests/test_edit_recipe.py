"""Edit recipes: the schema's checks (file:line, key path, exit code 2, nothing written) and a
full run on the tiny grid model (meshes, heat maps, report metrics)."""

import json
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner
from synthetic import tiny_trained_model

from facegen.commands import main
from facegen.core.errors import BadInputError, MissingInputError
from facegen.data import load_dataset
from facegen.io.obj import PolyMesh, read_obj, write_obj
from facegen.run.batch import run_batch
from facegen.run.heads import Models
from facegen.run.recipe import parse_recipe

GOOD = """\
version: 1
faces:
  - name: head
    base: {seed: 1}
    edits:
      - name: wider nose
        handles:
          - {vertex: nostril_left_outer, displacement: [3, 0, 0], symmetric: true}
"""


def _write(tmp_path, text, name="recipe.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_a_good_recipe_parses_with_defaults(tmp_path, template):
    r = parse_recipe(_write(tmp_path, GOOD), template)
    assert r.out == tmp_path / "out" / "recipe"
    (face,) = r.faces
    assert face.base.kind == "seed" and face.base.seed == 1 and face.base.index == 0
    (step,) = face.edits
    assert step.options.iterations == 50 and step.options.lr == 0.1 and step.options.w_reg == 3.0
    assert step.handles[0].symmetric and step.handles[0].displacement == (3.0, 0.0, 0.0)


def test_edit_options_override_the_recipe_defaults(tmp_path, template):
    text = GOOD.replace("faces:", "options: {iterations: 20, w_reg: 1}\nfaces:").replace(
        "      - name: wider nose\n", "      - name: wider nose\n        options: {lr: 0.05, scope: global}\n")
    step = parse_recipe(_write(tmp_path, text), template).faces[0].edits[0]
    assert (step.options.iterations, step.options.w_reg, step.options.lr, step.options.scope) == (20, 1.0, 0.05, "global")


BAD = [
    # (replace this, with this, expected line, key path fragment, message fragment)
    ("displacement: [3, 0, 0]", "displacment: [3, 0, 0]", 8, "faces[0].edits[0].handles[0].displacment", "unknown key"),
    ("nostril_left_outer", "nostril_middle", 8, "faces[0].edits[0].handles[0].vertex", "unknown landmark"),
    ("nostril_left_outer", "99999", 8, "faces[0].edits[0].handles[0].vertex", "does not exist"),
    ("[3, 0, 0]", "[3, .nan, 0]", 8, "faces[0].edits[0].handles[0].displacement[1]", "NaN"),
    ("[3, 0, 0]", "[3, 0]", 8, "faces[0].edits[0].handles[0].displacement", "three numbers"),
    ("symmetric: true", "symmetric: yes please", 8, "faces[0].edits[0].handles[0].symmetric", "true or false"),
    ("version: 1", "version: 2", 1, "version", "version 1"),
    ("{seed: 1}", "{seed: -1}", 4, "faces[0].base.seed", ">= 0"),
    ("{seed: 1}", "{seed: 1, obj: x.obj}", 4, "faces[0].base", "exactly one"),
    ("name: head", "name: head/../x", 3, "faces[0].name", "letters"),
]


@pytest.mark.parametrize("old,new,line,key,message", BAD)
def test_bad_recipes_name_the_line_and_key_and_write_nothing(tmp_path, template, kit_dir, old, new, line, key, message):
    p = _write(tmp_path, GOOD.replace(old, new, 1))
    result = CliRunner().invoke(main, ["edit", str(p), "--src", str(kit_dir)])
    assert result.exit_code == 2, result.output
    assert f"{p}:{line}" in result.output and key in result.output and message in result.output
    assert not (tmp_path / "out").exists()


def test_broken_yaml_names_its_line(tmp_path, template):
    p = _write(tmp_path, GOOD.replace("base: {seed: 1}", "base: {seed: 1"))
    with pytest.raises(BadInputError, match=r"recipe\.yaml:\d+: not valid YAML"):
        parse_recipe(p, template)


def test_duplicate_keys_and_names_are_refused(tmp_path, template):
    with pytest.raises(BadInputError, match=r"recipe\.yaml:6: key 'seed' appears twice"):
        parse_recipe(_write(tmp_path, GOOD.replace("{seed: 1}", "\n      seed: 1\n      seed: 2")), template)
    twice = GOOD + GOOD.split("faces:\n")[1]
    with pytest.raises(BadInputError, match="two faces are named 'head'"):
        parse_recipe(_write(tmp_path, twice), template)


def test_a_handle_and_its_mirror_on_the_same_vertex_are_refused(tmp_path, template):
    text = GOOD.replace("symmetric: true}", "symmetric: true}\n          - {vertex: nostril_right_outer, displacement: [1, 0, 0]}")
    with pytest.raises(BadInputError, match="same vertex"):
        parse_recipe(_write(tmp_path, text), template)


def test_missing_recipe_and_missing_base_mesh(tmp_path, template):
    with pytest.raises(MissingInputError, match="recipe not found"):
        parse_recipe(tmp_path / "nope.yaml", template)
    p = _write(tmp_path, GOOD.replace("{seed: 1}", "{obj: heads/missing.obj}"))
    with pytest.raises(MissingInputError, match=r"recipe\.yaml:4: key 'faces\[0\]\.base\.obj'.*missing\.obj"):
        parse_recipe(p, template)


def test_a_base_mesh_of_another_topology_is_refused(tmp_path, template):
    write_obj(tmp_path / "tri.obj", PolyMesh(verts=np.zeros((3, 3)), polys=np.array([[0, 1, 2, -1]])))
    p = _write(tmp_path, GOOD.replace("{seed: 1}", "{obj: tri.obj}"))
    with pytest.raises(BadInputError, match="not on the template's topology"):
        parse_recipe(p, template)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_trained_model(tmp_path_factory.mktemp("recipe"), epochs=3)


def _run(recipe, model, template, **kw):
    models = Models(model, template, hashes={"shape": "tiny", "template": template.hash})
    run_batch(recipe, models, progress=False, **kw)
    out = recipe.out
    return {json.loads(x)["id"]: json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()}


def test_running_a_recipe_writes_meshes_pictures_and_a_report(tmp_path, tiny):
    model, template, data = tiny
    top = np.nonzero(template.part_ids == template.parts.index("top"))[0]
    v = int(top[np.argmax(template.verts[top, 1])])
    write_obj(tmp_path / "base.obj", template.polymesh(load_dataset(data).vertices[2]))
    text = f"""\
    version: 1
    out: result
    textures: false
    options: {{iterations: 10}}
    faces:
      - name: from seed
        base: {{seed: 4}}
        edits:
          - name: pull top
            handles: [{{vertex: {v}, displacement: [0, 0, 4]}}]
          - name: pull again
            handles: [{{vertex: {v}, displacement: [0, 0, 2]}}]
      - name: from mesh
        base: {{obj: base.obj}}
        edits:
          - handles: [{{vertex: {v}, target: [0, 110, 5]}}]
      - name: from data
        base: {{dataset: {data}, index: 3}}
    """
    recipe = parse_recipe(_write(tmp_path, text), template)
    entries = _run(recipe, model, template)
    out = tmp_path / "result"
    report = json.loads((out / "report.json").read_text())
    assert report["written"] == 3 and report["edits"]["edits"] == 3
    assert "pull top" in (out / "report.html").read_text()
    seed_face = entries["from-seed"]["metrics"]
    assert seed_face["encoding_error_mm"] is None and entries["from-mesh"]["metrics"]["encoding_error_mm"] > 0
    assert [e["heat_map"] for e in seed_face["edits"]] == ["from-seed_edit01_heat.png", "from-seed_edit02_heat.png"]
    assert (out / "from-seed" / "from-seed_edit01_heat.png").stat().st_size > 0
    assert "edits" not in entries["from-data"]["metrics"] and not (out / "from-data" / "from-data_base.obj").exists()
    # Two edits in sequence: the asset is the result of both, and the metrics match the meshes.
    m0 = read_obj(out / "from-seed" / "from-seed_base.obj").verts
    m2 = read_obj(out / "from-seed" / "from-seed.obj").verts
    first, second = seed_face["edits"]
    assert first["parts"] == ["top"] and second["parts"] == ["top"]
    m1_handle = np.asarray(second["handles"][0]["target_mm"]) - [0, 0, 2]  # where the first edit left the handle
    assert first["residual_mm"] == pytest.approx(np.linalg.norm(m1_handle - (m0[v] + [0, 0, 4])), abs=1e-3)
    assert second["residual_mm"] == pytest.approx(np.linalg.norm(m2[v] - second["handles"][0]["target_mm"]), abs=1e-3)
    inside = template.part_ids == template.parts.index("top")
    moved = np.linalg.norm(m2 - m0, axis=1)
    assert moved[inside].mean() > moved[~inside].mean()
    assert all(e["peak_part"] in template.parts.names for e in seed_face["edits"])


def test_overwrite_redoes_every_item_of_an_earlier_run(tmp_path, tiny):
    model, template, _ = tiny
    p = _write(tmp_path, "version: 1\nout: result\ntextures: false\nfaces:\n  - {name: a, base: {seed: 0}}\n")
    recipe = parse_recipe(p, template)
    _run(recipe, model, template, pictures=False)
    obj = tmp_path / "result" / "a" / "a.obj"
    body = obj.read_bytes()
    obj.write_bytes(b"broken")
    with pytest.raises(BadInputError, match="--resume"):
        _run(recipe, model, template)
    assert obj.read_bytes() == b"broken"
    _run(recipe, model, template, overwrite=True, pictures=False)
    assert obj.read_bytes() == body
