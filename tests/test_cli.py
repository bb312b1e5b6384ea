import json
import re
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from facegen.commands import main


def _commands(group, prefix=()):
    for name, cmd in group.commands.items():
        yield prefix + (name,), cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, prefix + (name,))


def test_every_command_has_help_with_text():
    runner = CliRunner()
    for path, cmd in _commands(main):
        result = runner.invoke(main, [*path, "--help"])
        assert result.exit_code == 0, path
        assert cmd.help and len(cmd.help.strip()) > 20, f"{' '.join(path)} has no help text"
        if not isinstance(cmd, click.Group):
            assert "Examples:" in cmd.help, f"{' '.join(path)} help has no examples"


def test_every_doc_a_help_text_names_exists_and_the_top_level_shows_sample_and_edit():
    """Issue 17, item 9: `train --help` pointed to docs/training.md, which never existed."""
    runner = CliRunner()
    root = Path(__file__).resolve().parents[1]
    named = set()
    for path, _ in [((), main), *_commands(main)]:
        named |= set(re.findall(r"docs/[\w.-]+\.md", runner.invoke(main, [*path, "--help"]).output))
    assert named, "no help text names a doc"
    assert sorted(d for d in named if not (root / d).is_file()) == []
    top = runner.invoke(main, ["--help"]).output
    assert "facegen sample --count" in top and "facegen edit recipes/" in top


def test_info_prints_template_parts_landmarks_and_models(template, kit_dir):
    result = CliRunner().invoke(main, ["info", "--src", str(kit_dir)])
    assert result.exit_code == 0, result.output
    out = result.output
    assert template.hash in out and "11248 vertices, 11144 polygons" in out
    for name in template.parts.names:
        assert name in out
    for lm in ["nose_tip", "mouth_corner_left", "chin", "eye_right_outer_corner"]:
        assert lm in out
    assert "models" in out


def test_info_json_adds_up(template, kit_dir):
    result = CliRunner().invoke(main, ["info", "--src", str(kit_dir), "--json"])
    s = json.loads(result.output)
    assert s["hash"] == template.hash
    assert sum(p["vertices"] for p in s["parts"]) == 11248
    assert sum(p["polygons"] for p in s["parts"]) == 11144
    assert len(s["landmarks"]) == 68 and s["uv_tiles"] == [1001, 1002]


def test_info_without_the_kit_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.setenv("FACEGEN_ICT_DIR", str(tmp_path / "nowhere"))
    result = CliRunner().invoke(main, ["info"])
    assert result.exit_code == 3
    assert "ICT-FaceKit not found" in result.output and "nowhere" in result.output


def test_data_ict_writes_a_dataset_and_refuses_to_overwrite(kit_dir, tmp_path):
    out = tmp_path / "ict"
    args = ["data", "ict", "--src", str(kit_dir), "--count", "3", "--seed", "1", "--out", str(out)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "wrote 3 faces" in result.output
    assert (out / "vertices.npy").exists()
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 4 and "already exists" in again.output
    assert CliRunner().invoke(main, args + ["--overwrite"]).exit_code == 0


@pytest.mark.parametrize("count", ["0", "-3", "many"])
def test_data_ict_bad_count_is_bad_input(count, tmp_path):
    result = CliRunner().invoke(main, ["data", "ict", "--count", count, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "--count" in result.output
    assert not (tmp_path / "x").exists()


def test_data_import_missing_folder(tmp_path):
    result = CliRunner().invoke(main, ["data", "import", str(tmp_path / "none"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 3 and "scan folder not found" in result.output


def test_a_model_name_too_long_for_a_file_name_is_bad_input(tmp_path):
    """`--model` with a 300-character name ended in an OSError traceback (exit 1)."""
    out = tmp_path / "heads"
    result = CliRunner().invoke(main, ["sample", "--count", "1", "--out", str(out), "--model", "a" * 300])
    assert result.exit_code == 2, result.output
    assert "key 'model'" in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_a_resolution_the_texture_models_cannot_make_names_the_recipe(tmp_path, kit_dir):
    recipe = tmp_path / "big.yaml"
    recipe.write_text("version: 1\nout: o\ntextures: {source: gan, resolution: 4096}\nrandom: {count: 1}\n")
    result = CliRunner().invoke(main, ["validate", str(recipe), "--src", str(kit_dir)])
    assert result.exit_code == 2, result.output
    assert f"{recipe}: key 'textures.resolution'" in result.output
