"""Batch runs (`facegen sample` / `facegen edit` over a recipe): assets, shards, resume after a
kill, worker processes, the Ray backend, exit codes and what is left on disk after a failure.

The shipped shape model on the ICT template, with tiny texture networks so each asset is cheap.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from facegen.commands import main

sys.path.insert(0, str(Path(__file__).parent))
from test_texture_cli import save_tiny_upscaler  # noqa: E402
from test_texture_gan import save_tiny_gan  # noqa: E402


@pytest.fixture(scope="module")
def tex(tmp_path_factory):
    d = tmp_path_factory.mktemp("texmodels")
    return save_tiny_gan(d / "gan"), save_tiny_upscaler(d / "up")


def write_recipe(folder: Path, tex, body: str, name: str = "recipe.yaml") -> Path:
    gan, up = tex
    path = folder / name
    path.write_text(f"version: 1\ntextures: {{model: {gan}, upscaler: {up}}}\n" + body)
    return path


CROWD = "seed: 4\nrandom: {count: 4}\n"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def tree_bytes(out: Path) -> dict[str, bytes]:
    """Every asset file and the merged manifest, by relative path."""
    files = {}
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if p.is_file() and (rel == "manifest.jsonl" or (p.parent != out and rel.split("/")[0] not in ("manifest", "logs"))):
            files[rel] = p.read_bytes()
    return files


def test_sample_writes_textured_assets_and_a_report(kit_dir, template, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    r = run("sample", recipe, "--out", out, "--count", 2, "--src", kit_dir, "--picture", tmp_path / "sheet.png")
    assert r.exit_code == 0, r.output
    folder = out / "head_4_00001"
    names = sorted(p.name for p in folder.iterdir())
    assert set(names) >= {"head_4_00001.glb", "head_4_00001.mtl", "head_4_00001.obj", "head_4_00001_albedo.png",
                          "head_4_00001_eyes.png", "head_4_00001_teeth_gums.png", "head_4_00001_thumb.png"}
    # trimesh (process=False) gives back the same positions, triangles and UVs: one geometry per
    # material, whose triangle corners (position, UV) are exactly ours.
    from facegen.io.obj import read_obj, triangulate

    ours = read_obj(folder / "head_4_00001.obj")
    corners = np.hstack([ours.verts[triangulate(ours.polys)].reshape(-1, 3),
                         ours.uvs[triangulate(ours.poly_uvs)].reshape(-1, 2)])
    scene = trimesh.load(folder / "head_4_00001.obj", process=False)
    assert len(scene.geometry) >= 5  # skin, eyes, teeth and gums, sockets, lashes: one per material
    theirs = np.concatenate([np.hstack([g.vertices[g.faces].reshape(-1, 3), g.visual.uv[g.faces].reshape(-1, 2)])
                             for g in scene.geometry.values()])

    def ordered(a):
        return a[np.lexsort(np.round(a, 4).T[::-1])]

    assert corners.shape == theirs.shape and np.abs(ordered(corners) - ordered(theirs)).max() < 1e-6
    report = json.loads((out / "report.json").read_text())
    assert report["written"] == 2 and not report["missing"] and not report["failed"]
    assert set(report["timing"]["breakdown_mean_seconds"]) >= {"decode", "texture", "write"}
    assert "head_4_00001_thumb.png" in (out / "report.html").read_text()
    manifest = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert [m["id"] for m in manifest] == ["head_4_00000", "head_4_00001"]
    assert (tmp_path / "sheet.png").stat().st_size > 5_000
    from facegen.assets.gltf_validator import problems, validate_glbs

    glbs = sorted(out.glob("*/*.glb"))
    assert len(glbs) == 2
    for report in validate_glbs(glbs):
        assert problems(report) == []
    # The random head's shape is face 1 of `seed 4`: the sampling stream of `facegen sample`.
    from facegen.shape.load import load_shape_model
    from facegen.shape.sample import decode, sample_latents

    model = load_shape_model(None, template)
    expected = decode(model, sample_latents(model, 4, [1]))[0]
    from facegen.io.obj import read_obj

    got = read_obj(folder / "head_4_00001.obj").verts[: template.n_verts]  # the skin; the interior follows
    assert np.abs(got - expected).max() < 1e-4  # mm; 6 decimals in the file, batch-1 vs batch-16 rounding


def test_three_shards_equal_one_run_byte_for_byte(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD + "faces:\n  - {name: named, base: {seed: 2}}\n")
    one, three = tmp_path / "one", tmp_path / "three"
    assert run("sample", recipe, "--out", one, "--src", kit_dir).exit_code == 0
    for k in (1, 2, 3):
        r = run("sample", recipe, "--out", three, "--shard", f"{k}/3", "--resume", "--src", kit_dir)
        assert r.exit_code == 0, r.output
    a, b = tree_bytes(one), tree_bytes(three)
    hairy = sum(k.endswith("_hair.png") for k in a)  # heads whose drawn style has cards get its strand map
    assert len(a) == 5 * 10 + hairy + 1 and a.keys() == b.keys()  # 5 heads of 10 files, and the manifest
    assert all(a[k] == b[k] for k in a), [k for k in a if a[k] != b[k]]
    # Shards run elsewhere and copied together: `facegen report` merges them.
    (three / "manifest.jsonl").unlink()
    assert run("report", three).exit_code == 0
    assert (three / "manifest.jsonl").read_bytes() == a["manifest.jsonl"]


def test_bad_shards_and_output_folders(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    r = run("sample", recipe, "--out", tmp_path / "o", "--shard", "4/3", "--src", kit_dir)
    assert r.exit_code == 2 and "--shard" in r.output and not (tmp_path / "o").exists()
    afile = tmp_path / "afile"
    afile.write_text("x")
    r = run("sample", recipe, "--out", afile, "--src", kit_dir)
    assert r.exit_code == 2 and "is a file" in r.output and afile.read_text() == "x"
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    r = run("sample", recipe, "--out", other, "--src", kit_dir)
    assert r.exit_code == 2 and "holds no facegen run" in r.output
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    out = tmp_path / "run"
    assert run("sample", recipe, "--out", out, "--count", 1, "--src", kit_dir).exit_code == 0
    r = run("sample", recipe, "--out", out, "--count", 1, "--src", kit_dir)
    assert r.exit_code == 2 and "--resume" in r.output


def test_resume_skips_verified_items_and_redoes_tampered_ones(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    assert run("sample", recipe, "--out", out, "--count", 3, "--src", kit_dir).exit_code == 0
    before = tree_bytes(out)
    obj = out / "head_4_00001" / "head_4_00001.obj"
    obj.write_bytes(obj.read_bytes() + b"# edited by hand\n")
    mtime0 = (out / "head_4_00000" / "head_4_00000.glb").stat().st_mtime_ns
    r = run("sample", recipe, "--out", out, "--count", 4, "--resume", "--src", kit_dir)
    assert r.exit_code == 0 and "2 already done" in r.output, r.output
    assert (out / "head_4_00000" / "head_4_00000.glb").stat().st_mtime_ns == mtime0  # untouched
    after = tree_bytes(out)
    assert all(after[k] == v for k, v in before.items() if k != "manifest.jsonl")  # the tampered file is restored
    assert "head_4_00003/head_4_00003.glb" in after


def _facegen(*args, **kw):
    code = "import sys; from facegen.commands import main; sys.exit(main())"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", code, *[str(a) for a in args]], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)


def test_a_run_killed_mid_way_resumes_to_the_same_bytes(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, "seed: 4\nrandom: {count: 6}\n")
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = _facegen("sample", recipe, "--out", killed, "--src", kit_dir)
    manifest = killed / "manifest" / "shard-1-of-1.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if manifest.exists() and manifest.read_text().count("\n") >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, proc.stdout.read().decode()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # Whatever the kill interrupted: every listed asset is complete, no asset folder is half written.
    listed = {json.loads(x)["id"] for x in manifest.read_text().splitlines() if x.endswith("}")}
    folders = {p.name for p in killed.iterdir() if p.is_dir() and p.name.startswith("head_")}
    assert len(listed) >= 2 and listed <= folders and len(folders) <= len(listed) + 1
    r = run("sample", recipe, "--out", killed, "--resume", "--src", kit_dir)
    assert r.exit_code == 0, r.output
    assert not (killed / ".staging").exists()
    assert run("sample", recipe, "--out", clean, "--src", kit_dir).exit_code == 0
    a, b = tree_bytes(clean), tree_bytes(killed)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def test_worker_processes_write_the_same_bytes(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    one, two = tmp_path / "one", tmp_path / "two"
    assert run("sample", recipe, "--out", one, "--count", 3, "--src", kit_dir).exit_code == 0
    r = run("sample", recipe, "--out", two, "--count", 3, "--jobs", 2, "--src", kit_dir)
    assert r.exit_code == 0, r.output
    a, b = tree_bytes(one), tree_bytes(two)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def test_ray_backend_on_a_local_two_cpu_cluster(kit_dir, tex, tmp_path):
    pytest.importorskip("ray", reason="the Ray backend is an extra: pip install 'facegen[ray]'")
    recipe = write_recipe(tmp_path, tex, CROWD)
    local, ray_out = tmp_path / "local", tmp_path / "ray"
    assert run("sample", recipe, "--out", local, "--count", 2, "--src", kit_dir).exit_code == 0
    r = run("sample", recipe, "--out", ray_out, "--count", 2, "--backend", "ray", "--jobs", 2, "--src", kit_dir)
    assert r.exit_code == 0, r.output
    a, b = tree_bytes(local), tree_bytes(ray_out)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def test_a_failing_item_is_listed_exit_1_and_the_others_are_written(kit_dir, tex, tmp_path, monkeypatch):
    import facegen.run.heads as heads

    real = heads.make_item

    def flaky(models, recipe, index, folder, **kw):
        if index == 1:
            (folder / "partial.obj").write_text("half")  # a half-written asset must not survive
            raise RuntimeError("boom")
        return real(models, recipe, index, folder, **kw)

    monkeypatch.setattr(heads, "make_item", flaky)
    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    r = run("sample", recipe, "--out", out, "--count", 3, "--src", kit_dir)
    assert r.exit_code == 1, r.output
    assert "head_4_00001" in r.output and "boom" in r.output
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("head_")) == ["head_4_00000", "head_4_00002"]
    report = json.loads((out / "report.json").read_text())
    assert report["failed"] == [{"index": 1, "id": "head_4_00001", "error": "RuntimeError: boom"}]
    monkeypatch.setattr(heads, "make_item", real)
    assert run("sample", recipe, "--out", out, "--count", 3, "--resume", "--src", kit_dir).exit_code == 0


def test_a_full_disk_stops_with_exit_4_and_keeps_earlier_assets(kit_dir, tex, tmp_path, monkeypatch):
    import facegen.run.heads as heads

    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    assert run("sample", recipe, "--out", out, "--count", 1, "--src", kit_dir).exit_code == 0
    before = tree_bytes(out)

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(heads, "make_item", full)
    r = run("sample", recipe, "--out", out, "--count", 3, "--resume", "--src", kit_dir)
    assert r.exit_code == 4 and "No space left" in r.output, r.output
    after = tree_bytes(out)
    assert {k: v for k, v in after.items() if k != "manifest.jsonl"} == \
        {k: v for k, v in before.items() if k != "manifest.jsonl"}
    assert not list(out.glob(".staging/*"))


def test_edit_recipe_writes_edited_assets_with_heat_maps(kit_dir, tex, tmp_path):
    body = """faces:
  - name: head 3
    base: {seed: 3}
    edits:
      - name: wider nose
        options: {iterations: 10}
        handles:
          - {vertex: nostril_left_outer, displacement: [3, 0, 0], symmetric: true}
"""
    recipe = write_recipe(tmp_path, tex, body)
    out = tmp_path / "out"
    r = run("edit", recipe, "--out", out, "--src", kit_dir)
    assert r.exit_code == 0, r.output
    folder = out / "head-3"
    assert (folder / "head-3_base.obj").is_file() and (folder / "head-3_edit01_heat.png").is_file()
    entry = json.loads((out / "manifest.jsonl").read_text())
    e = entry["metrics"]["edits"][0]
    assert e["parts"] == ["nose"] and e["delta_in_mm"] > e["delta_out_mm"] >= 0
    assert "wider nose" in (out / "report.html").read_text()


def test_a_texture_model_of_another_template_is_refused(kit_dir, tmp_path):
    import json as _json

    gan = save_tiny_gan(tmp_path / "gan")
    cfg = _json.loads((gan / "config.json").read_text())
    cfg["template"] = {"name": "studio", "hash": "0123456789abcdef"}
    (gan / "config.json").write_text(_json.dumps(cfg))
    up = save_tiny_upscaler(tmp_path / "up")
    recipe = write_recipe(tmp_path, (gan, up), CROWD)
    r = run("sample", recipe, "--out", tmp_path / "out", "--src", kit_dir)
    assert r.exit_code == 2 and "0123456789abcdef" in r.output and "config.json" in r.output
    assert not (tmp_path / "out").exists()


def test_expression_morph_targets_in_the_glb(kit_dir, tex, tmp_path):
    from facegen.assets.gltf_validator import problems, validate_glb

    recipe = write_recipe(tmp_path, tex, CROWD + "expressions: true\nformats: [glb]\n")
    out = tmp_path / "out"
    r = run("sample", recipe, "--out", out, "--count", 1, "--no-pictures", "--src", kit_dir)
    assert r.exit_code == 0, r.output
    glb = out / "head_4_00000" / "head_4_00000.glb"
    names = {p.name for p in glb.parent.iterdir()}
    assert "head_4_00000_albedo.png" in names and not any(n.endswith((".obj", ".mtl")) for n in names)
    assert problems(validate_glb(glb)) == []
    import struct

    data = glb.read_bytes()
    (length,) = struct.unpack_from("<I", data, 12)  # the JSON chunk follows the 12-byte GLB header
    meshes = {m["name"]: m for m in json.loads(data[20:20 + length])["meshes"]}
    skin = meshes["skin"]
    assert len(skin["extras"]["targetNames"]) == 53 and len(skin["primitives"][0]["targets"]) == 53
    # Each interior part carries the shapes that move it: jaw open moves the lower teeth, eye looks the eyes.
    assert "jawOpen" in meshes["teeth_lower"]["extras"]["targetNames"]
    assert any(n.startswith("eyeLook") for n in meshes["eyeball_left"]["extras"]["targetNames"])


def test_procedural_textures_need_no_texture_models(kit_dir, tmp_path):
    from facegen.io.images import read_image

    recipe = tmp_path / "recipe.yaml"
    recipe.write_text("version: 1\ntextures: {source: procedural, resolution: 64}\nrandom: {count: 1}\n")
    r = run("sample", recipe, "--out", tmp_path / "out", "--no-pictures", "--src", kit_dir)
    assert r.exit_code == 0, r.output
    albedo = read_image(tmp_path / "out" / "head_0_00000" / "head_0_00000_albedo.png")
    assert albedo.shape == (64, 128, 3) and albedo.std() > 5  # a real map, not the flat grey of textures: false
    assert json.loads((tmp_path / "out" / "run.json").read_text())["models"]["texture"].startswith("procedural")


def test_complete_heads_by_default_and_the_recipe_switch(kit_dir, tex, tmp_path):
    from facegen.io.obj import read_obj

    recipe = write_recipe(tmp_path, tex, CROWD + "hair: false\n")  # the head alone: skin + interior
    full, skin = tmp_path / "full", tmp_path / "skin"
    assert run("sample", recipe, "--out", full, "--count", 1, "--no-pictures", "--src", kit_dir).exit_code == 0
    skin_recipe = write_recipe(tmp_path, tex, CROWD + "interior: false\n", "skin.yaml")
    assert run("sample", skin_recipe, "--out", skin, "--count", 1, "--no-pictures", "--src", kit_dir).exit_code == 0
    a = read_obj(full / "head_4_00000" / "head_4_00000.obj")
    b = read_obj(skin / "head_4_00000" / "head_4_00000.obj")
    assert len(a.verts) == 26719 and len(b.verts) == 11248
    np.testing.assert_array_equal(a.verts[:11248], b.verts)  # the same skin; the interior joins it exactly
    groups = [name for name, _ in a.groups]
    assert "skin" in groups and any("eyeball" in g for g in groups) and any("teeth" in g for g in groups)
    entry = json.loads((full / "manifest.jsonl").read_text())
    assert entry["metrics"]["interior"]["skin_residual_mm"] < 2.0
    assert (full / "head_4_00000" / "head_4_00000_eyes.png").is_file()


def test_interior_on_a_studio_template_is_refused(tmp_path):
    from synthetic import tiny_trained_model

    tiny_trained_model(tmp_path / "run", epochs=1)
    recipe = tmp_path / "r.yaml"
    recipe.write_text(f"version: 1\nmodel: {tmp_path / 'run' / 'model'}\ninterior: true\ntextures: false\n"
                      "random: {count: 1}\n")
    r = run("sample", recipe, "--out", tmp_path / "out", "--src", tmp_path / "no-kit")
    assert r.exit_code == 2 and "interior" in r.output and not (tmp_path / "out").exists()
