"""`facegen sample` with the shipped default model on the ICT template."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from facegen.cli import main
from facegen.io.obj import read_obj
from facegen.model import resolve_model


@pytest.fixture(scope="module")
def shipped(template):
    return resolve_model(None)  # fails loudly if the default model is not installed


def test_sample_writes_faces_on_the_template(shipped, template, kit_dir, tmp_path):
    out = tmp_path / "faces"
    result = CliRunner().invoke(main, ["sample", "--count", "3", "--seed", "5", "--out", str(out), "--src", str(kit_dir),
                                       "--picture", str(tmp_path / "sheet.png")])
    assert result.exit_code == 0, result.output
    files = sorted(out.glob("*.obj"))
    assert [f.name for f in files] == ["face_5_00000.obj", "face_5_00001.obj", "face_5_00002.obj"]
    mesh = read_obj(files[0])
    np.testing.assert_array_equal(mesh.polys, template.polys)
    np.testing.assert_array_equal(mesh.poly_uvs, template.poly_uvs)
    # A plausible head in mm: near the template, but not the template itself.
    dist = np.linalg.norm(mesh.verts - template.verts, axis=1).mean()
    assert 0.5 < dist < 20.0, dist
    assert "units: millimetres" in files[0].read_text()[:400]
    assert json.loads((out / "samples.json").read_text())["count"] == 3
    assert (tmp_path / "sheet.png").stat().st_size > 10_000


def test_face_i_is_the_same_whatever_the_count(shipped, kit_dir, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out, n in ((a, 2), (b, 4)):
        assert CliRunner().invoke(main, ["sample", "--count", str(n), "--seed", "9", "--out", str(out),
                                         "--src", str(kit_dir)]).exit_code == 0
    for name in ("face_9_00000.obj", "face_9_00001.obj"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert (a / "face_9_00000.obj").read_bytes() != (b / "face_9_00002.obj").read_bytes()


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
                                       "--src", str(tmp_path / "no-kit-here")])
    assert result.exit_code == 0, result.output
    mesh = read_obj(out / "face_0_00001.obj")
    np.testing.assert_array_equal(mesh.polys, template.polys)
