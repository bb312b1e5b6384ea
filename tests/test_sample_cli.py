"""`facegen sample` with the shipped default model on the ICT template."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from facegen.commands import main
from facegen.io.modelstore import resolve_model
from facegen.io.obj import read_obj
from facegen.shape.load import DEFAULT_SHAPE_MODEL


@pytest.fixture(scope="module")
def shipped(template):
    return resolve_model(None, DEFAULT_SHAPE_MODEL)  # fails loudly if the default model is not installed


def test_sample_writes_heads_on_the_template(shipped, template, kit_dir, tmp_path):
    out = tmp_path / "heads"
    result = CliRunner().invoke(main, ["sample", "--count", "3", "--seed", "5", "--out", str(out), "--src", str(kit_dir),
                                       "--no-textures", "--no-interior", "--picture", str(tmp_path / "sheet.png")])
    assert result.exit_code == 0, result.output
    folders = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name.startswith("head_"))
    assert folders == ["head_5_00000", "head_5_00001", "head_5_00002"]
    obj = out / "head_5_00000" / "head_5_00000.obj"
    mesh = read_obj(obj)
    np.testing.assert_array_equal(mesh.polys, template.polys)
    np.testing.assert_array_equal(mesh.poly_uvs, template.poly_uvs)
    np.testing.assert_allclose(mesh.uvs, template.uvs * [0.5, 1.0], atol=1e-6)  # both UDIM tiles in one atlas
    # A plausible head in mm: near the template, but not the template itself.
    dist = np.linalg.norm(mesh.verts - template.verts, axis=1).mean()
    assert 0.5 < dist < 20.0, dist
    assert "millimetres" in obj.read_text()[:600]
    assert json.loads((out / "report.json").read_text())["written"] == 3
    assert (tmp_path / "sheet.png").stat().st_size > 10_000


def test_head_i_is_the_same_whatever_the_count(shipped, kit_dir, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out, n in ((a, 2), (b, 4)):
        assert CliRunner().invoke(main, ["sample", "--count", str(n), "--seed", "9", "--out", str(out), "--no-textures",
                                         "--no-pictures", "--src", str(kit_dir)]).exit_code == 0
    for name in ("head_9_00000/head_9_00000.obj", "head_9_00001/head_9_00001.glb"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    skin = 11248  # heads differ in their hair styles (card counts), so compare the skins
    assert not np.allclose(read_obj(a / "head_9_00000/head_9_00000.obj").verts[:skin],
                           read_obj(b / "head_9_00002/head_9_00002.obj").verts[:skin])


def test_sample_with_a_missing_model_exits_3(kit_dir, tmp_path):
    result = CliRunner().invoke(main, ["sample", "--count", "1", "--out", str(tmp_path / "o"), "--model",
                                       str(tmp_path / "nope"), "--src", str(kit_dir)])
    assert result.exit_code == 3 and "nope" in result.output
    assert not (tmp_path / "o").exists()


def test_a_studio_model_samples_on_its_own_template(tmp_path):
    """A model trained on a studio template carries it: `facegen sample` needs no ICT kit."""
    from synthetic import tiny_trained_model

    model, template, _ = tiny_trained_model(tmp_path / "run", epochs=1)
    shipped = tmp_path / "shipped"
    assert CliRunner().invoke(main, ["train", "export", str(tmp_path / "run" / "model"), str(shipped)]).exit_code == 0
    out = tmp_path / "faces"
    result = CliRunner().invoke(main, ["sample", "--count", "2", "--model", str(shipped), "--out", str(out),
                                       "--no-textures", "--src", str(tmp_path / "no-kit-here")])
    assert result.exit_code == 0, result.output
    mesh = read_obj(out / "head_0_00001" / "head_0_00001.obj")
    np.testing.assert_array_equal(mesh.polys, template.polys)
