"""Runs beside other runs and on failing disks (issue 17): a lock per shard, shards joining a
folder, --resume with --overwrite, a full disk's log and report, the free-space check.

A run "held mid-way" is a subprocess whose first item waits for a file: it holds its shard's
lock for as long as the test needs, with no race on how fast it is.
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

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_batch import CROWD, run, tree_bytes, write_recipe  # noqa: E402
from test_texture_cli import save_tiny_upscaler  # noqa: E402
from test_texture_gan import save_tiny_gan  # noqa: E402


@pytest.fixture(scope="module")
def tex(tmp_path_factory):
    d = tmp_path_factory.mktemp("texmodels")
    return save_tiny_gan(d / "gan"), save_tiny_upscaler(d / "up")


HELD = """
import sys, time
from pathlib import Path
import facegen.run.heads as heads

real, gate = heads.make_item, Path(sys.argv[1])

def held(*a, **kw):
    (gate / "started").touch()
    while not (gate / "go").exists():
        time.sleep(0.05)
    return real(*a, **kw)

heads.make_item = held
from facegen.commands import main
sys.exit(main(sys.argv[2:]))
"""


def held_run(gate: Path, *args) -> subprocess.Popen:
    """`facegen ARGS` in a subprocess, stopped at its first item until ``gate/go`` exists."""
    gate.mkdir(exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", HELD, str(gate), *[str(a) for a in args]], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while not (gate / "started").exists():
        assert proc.poll() is None and time.time() < deadline, proc.stdout.read().decode()
        time.sleep(0.05)
    return proc


def lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_resume_with_overwrite_is_refused_before_anything(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    r = run("sample", recipe, "--out", out, "--resume", "--overwrite", "--src", kit_dir)
    assert r.exit_code == 2 and "--overwrite" in r.output and "--resume" in r.output, r.output
    assert not out.exists()


def test_a_second_resume_run_of_a_running_shard_exits_2_naming_its_pid(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    first = held_run(tmp_path / "gate", "sample", recipe, "--out", out, "--resume", "--no-pictures", "--src", kit_dir)
    try:
        r = run("sample", recipe, "--out", out, "--resume", "--no-pictures", "--src", kit_dir)
        assert r.exit_code == 2 and f"process {first.pid}" in r.output and "shard 1/1" in r.output, r.output
        assert not (out / "manifest").exists()  # the refused run computed nothing
        # Another split of the same items while shard 1/1 runs would compute them twice.
        r = run("sample", recipe, "--out", out, "--shard", "2/2", "--no-pictures", "--src", kit_dir)
        assert r.exit_code == 2 and f"process {first.pid}" in r.output and "K/1" in r.output, r.output
    finally:
        first.send_signal(signal.SIGKILL)  # the kernel releases a killed holder's lock
        first.wait()
    r = run("sample", recipe, "--out", out, "--resume", "--no-pictures", "--src", kit_dir)
    assert r.exit_code == 0, r.output
    assert sorted(e["index"] for e in lines(out / "manifest" / "shard-1-of-1.jsonl")) == [0, 1, 2, 3]
    ok = [row["index"] for row in lines(out / "logs" / "shard-1-of-1.jsonl") if row["status"] == "ok"]
    assert sorted(ok) == [0, 1, 2, 3]  # every item computed once
    assert not (out / "locks").exists() and not (out / ".staging").exists()  # the killed run's lock is tidied


def test_shards_run_side_by_side_and_join_a_folder_of_their_recipe(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    common = ("--out", out, "--no-pictures", "--src", kit_dir)
    gate = tmp_path / "gate"
    first = held_run(gate, "sample", recipe, "--shard", "1/2", *common)
    try:
        run_json = (out / "run.json").read_bytes()
        r = run("sample", recipe, "--shard", "2/2", *common)  # no --resume: it joins, shard 1/2 still running
        assert r.exit_code == 0, r.output
        assert (out / "run.json").read_bytes() == run_json
        assert sorted(p.name for p in out.glob("head_*")) == ["head_4_00001", "head_4_00003"]
        other = write_recipe(tmp_path, tex, "seed: 5\nrandom: {count: 4}\n", "other.yaml")
        r = run("sample", other, "--shard", "2/2", "--resume", *common)
        assert r.exit_code == 2 and "another recipe" in r.output and f"process {first.pid}" in r.output, r.output
        r = run("sample", recipe, "--shard", "2/2", "--overwrite", *common)
        assert r.exit_code == 2 and "--overwrite" in r.output and f"process {first.pid}" in r.output, r.output
        assert (out / "run.json").read_bytes() == run_json
        (gate / "go").touch()
        assert first.wait(timeout=120) == 0, first.stdout.read().decode()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    report = json.loads((out / "report.json").read_text())
    assert report["written"] == 4 and not report["missing"]  # the last merge saw both shards
    assert [e["index"] for e in lines(out / "manifest.jsonl")] == [0, 1, 2, 3]
    assert not (out / "locks").exists()
    # A shard started after the others finished joins too; one whose items are done needs --resume.
    r = run("sample", recipe, "--shard", "1/2", *common)
    assert r.exit_code == 2 and "--resume" in r.output and "shard 1/2" in r.output, r.output
    r = run("sample", other, "--shard", "1/2", *common)
    assert r.exit_code == 2 and "another recipe" in r.output, r.output


def test_a_shard_started_after_another_finished_needs_no_resume(kit_dir, tex, tmp_path):
    recipe = write_recipe(tmp_path, tex, CROWD)
    out, one = tmp_path / "out", tmp_path / "one"
    for k in (1, 2):
        r = run("sample", recipe, "--out", out, "--shard", f"{k}/2", "--no-pictures", "--src", kit_dir)
        assert r.exit_code == 0, r.output
    assert run("sample", recipe, "--out", one, "--no-pictures", "--src", kit_dir).exit_code == 0
    a, b = tree_bytes(one), tree_bytes(out)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


class FullDisk:
    """open() for writing under ``root`` fails with ENOSPC once a .glb is written (``after_glb``:
    every later write too, the log and the report included)."""

    def __init__(self, root: Path, everything_after: bool):
        self.root, self.everything_after, self.full = str(root), everything_after, False

    def __call__(self, file, mode="r", *args, **kw):
        name = str(file)
        writing = any(c in mode for c in "wax+")
        if writing and name.startswith(self.root) and (".glb." in Path(name).name or self.full):
            self.full = self.everything_after
            raise OSError(errno.ENOSPC, "No space left on device", name)
        return open(file, mode, *args, **kw)


@pytest.mark.parametrize("everything", [False, True], ids=["asset", "asset-log-report"])
def test_a_full_disk_logs_the_item_and_writes_the_report(kit_dir, tex, tmp_path, monkeypatch, everything):
    import facegen.io.atomic as atomic
    import facegen.run.manifest as manifest

    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    assert run("sample", recipe, "--out", out, "--count", 1, "--no-pictures", "--src", kit_dir).exit_code == 0
    disk = FullDisk(out, everything)
    monkeypatch.setattr(atomic, "open", disk, raising=False)
    monkeypatch.setattr(manifest, "open", disk, raising=False)
    r = run("sample", recipe, "--out", out, "--count", 3, "--resume", "--no-pictures", "--src", kit_dir)
    assert r.exit_code == 4 and "No space left" in r.output, r.output
    log = lines(out / "logs" / "shard-1-of-1.jsonl")
    report = json.loads((out / "report.json").read_text())
    if not everything:
        assert log[-1]["index"] == 1 and log[-1]["status"] == "failed" and "No space left" in log[-1]["error"]
        assert report["written"] == 1 and [f["id"] for f in report["failed"]] == ["head_4_00001"]
        assert f"logged in {out / 'logs'}" in r.output and "report:" in r.output
    else:  # best effort: the earlier log and report stay, and the message says what could not be written
        assert [row["index"] for row in log] == [0]
        assert report["written"] == 1 and not report["failed"]
        assert "log line could not be written either" in r.output
        assert "report could not be written either" in r.output
    assert "item 1 (head_4_00001)" in r.output and "the run stopped after 0 assets" in r.output
    assert sorted(p.name for p in out.glob("head_*")) == ["head_4_00000"] and not list(out.glob(".staging/*/*"))
    monkeypatch.undo()
    r = run("sample", recipe, "--out", out, "--count", 3, "--resume", "--no-pictures", "--src", kit_dir)
    assert r.exit_code == 0 and "1 already done" in r.output, r.output


def test_a_run_that_cannot_fit_exits_4_before_writing(kit_dir, tex, tmp_path, monkeypatch):
    import shutil

    recipe = write_recipe(tmp_path, tex, CROWD)
    out = tmp_path / "out"
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=2_000_000))
    r = run("sample", recipe, "--out", out, "--src", kit_dir)
    assert r.exit_code == 4 and "--no-space-check" in r.output and "4 assets need about" in r.output, r.output
    assert not out.exists()
    r = run("sample", recipe, "--out", out, "--no-space-check", "--src", kit_dir)
    assert r.exit_code == 0, r.output
    # Resuming a finished run needs no space; nor does redoing an item whose folder it replaces.
    assert run("sample", recipe, "--out", out, "--resume", "--src", kit_dir).exit_code == 0
    obj = out / "head_4_00001" / "head_4_00001.obj"
    obj.write_bytes(obj.read_bytes() + b"# edited\n")
    r = run("sample", recipe, "--out", out, "--resume", "--src", kit_dir)
    assert r.exit_code == 0 and "3 already done" in r.output, r.output
    r = run("edit", recipe, "--out", tmp_path / "edit", "--src", kit_dir)
    assert r.exit_code == 4 and "--no-space-check" in r.output and not (tmp_path / "edit").exists(), r.output


@pytest.mark.parametrize("options", [
    ["--texture-source", "procedural", "--resolution", "128"],
    ["--no-textures", "--no-interior", "--expressions", "--formats", "glb", "--no-pictures"],
], ids=["procedural-128-interior", "skin-expressions-glb"])
def test_the_space_estimate_covers_the_assets_written(kit_dir, tmp_path, options):
    from facegen.run.batch import item_bytes
    from facegen.run.heads import load_models
    from facegen.run.recipe import Textures, implicit_recipe

    out = tmp_path / "out"
    r = run("sample", "--count", 2, "--seed", 8, "--out", out, "--src", kit_dir, *options)
    assert r.exit_code == 0, r.output
    textures = Textures(enabled="--no-textures" not in options, source="procedural", resolution=128)
    recipe = implicit_recipe(count=2, seed=8, out=out, textures=textures, expressions="--expressions" in options,
                             formats=("glb",) if "glb" in options else ("obj", "glb"),
                             interior=False if "--no-interior" in options else None)
    models = load_models(recipe, kit_dir)
    for folder in out.glob("head_*"):
        written = sum(p.stat().st_size for p in folder.iterdir())
        estimate = item_bytes(recipe, models, int(folder.name[-5:]), "--no-pictures" not in options)
        assert written <= estimate <= 1.5 * written, (written, estimate)  # and 1.25x that is checked


def test_the_lock_folder_is_a_reserved_name():
    from facegen.run.names import LOCKS_DIR, reserved

    assert LOCKS_DIR == "locks" and reserved("Locks")
