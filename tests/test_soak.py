"""The soak test (issue 17, docs/batch.md): 200 heads, the run killed with SIGKILL at random
moments and resumed with --resume until it finishes; then every file is byte-identical to an
uninterrupted run and the manifest lists every item once.

Minutes long, so behind a marker that the plain `pytest` deselects (pyproject.toml); the nightly
workflow runs it:

    python -m pytest -m soak tests/test_soak.py -s

Cheap heads: procedural albedo at 128 px per tile, no thumbnails; complete heads (the interior's
five maps are more files for a kill to interrupt). FACEGEN_SOAK_COUNT changes the count.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.soak

COUNT = int(os.environ.get("FACEGEN_SOAK_COUNT", "200"))
SEED = 17  # of the heads and of the kill schedule
OPTIONS = ("--texture-source", "procedural", "--resolution", "128", "--no-pictures")
TIMED = ("report.json", "report.html")  # hold timings, as the logs do
MAX_RUNS = 400


@pytest.fixture(scope="module")
def kit():
    from facegen.core.errors import MissingInputError
    from facegen.io.kit import find_kit

    try:
        return find_kit()
    except MissingInputError as e:
        if os.environ.get("CI"):
            pytest.fail(f"the soak test needs the ICT-FaceKit: {e}")
        pytest.skip(f"ICT-FaceKit not available: {e}")


def facegen(stderr: Path, *args) -> subprocess.Popen:
    code = "import sys; from facegen.commands import main; sys.exit(main())"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(stderr, "wb") as err:  # a file, not a pipe: a full pipe would stall the run
        return subprocess.Popen([sys.executable, "-c", code, *[str(a) for a in args]], env=env,
                                start_new_session=True, stdout=subprocess.DEVNULL, stderr=err)


def line_count(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def every_path(out: Path) -> dict[str, bytes | None]:
    """Every file (its bytes) and folder (None) under ``out``, hidden ones included."""
    return {p.relative_to(out).as_posix(): p.read_bytes() if p.is_file() else None for p in sorted(out.rglob("*"))}


def test_killed_at_random_and_resumed_200_heads_equal_one_uninterrupted_run(kit, tmp_path):
    rng = random.Random(SEED)
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    args = ("sample", "--count", COUNT, "--seed", SEED, *OPTIONS, "--src", kit)
    log = killed / "logs" / "shard-1-of-1.jsonl"
    stderr = tmp_path / "stderr.txt"
    runs = kills = early = 0
    started = time.perf_counter()
    while True:
        runs += 1
        assert runs <= MAX_RUNS, f"not done after {MAX_RUNS} runs"
        logged = line_count(log)
        proc = facegen(stderr, *args, "--out", killed, "--resume")
        t0 = time.perf_counter()
        anywhere = rng.random() < 0.2
        if anywhere:  # loading the models, checking the folder, verifying, writing, merging
            stop = t0 + rng.uniform(0.0, 6.0)
        else:  # once the run makes items, so that every run gets somewhere
            while proc.poll() is None and line_count(log) == logged and time.perf_counter() - t0 < 300:
                time.sleep(0.01)
            stop = time.perf_counter() + rng.uniform(0.0, 3.0)
        while proc.poll() is None and time.perf_counter() < stop:
            time.sleep(0.01)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            kills += 1
            early += anywhere
            continue
        assert proc.returncode == 0, stderr.read_text()
        break
    killed_seconds = time.perf_counter() - started

    started = time.perf_counter()
    proc = facegen(stderr, *args, "--out", clean)
    assert proc.wait() == 0, stderr.read_text()
    clean_seconds = time.perf_counter() - started

    a, b = every_path(clean), every_path(killed)
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))  # no staging, lock or temporary file left
    differ = [k for k in a if a[k] != b[k] and k not in TIMED and not k.startswith("logs/")]
    assert not differ, differ
    merged = [json.loads(x) for x in (killed / "manifest.jsonl").read_text().splitlines()]
    assert [e["index"] for e in merged] == list(range(COUNT)) and len({e["id"] for e in merged}) == COUNT
    shard = [json.loads(x)["index"] for x in (killed / "manifest" / "shard-1-of-1.jsonl").read_text().splitlines()]
    assert sorted(shard) == list(range(COUNT))  # no line twice, none torn
    ok = [json.loads(x)["index"] for x in log.read_text().splitlines() if '"status": "ok"' in x]
    report = json.loads((killed / "report.json").read_text())
    assert report["written"] == COUNT and not report["missing"] and not report["failed"]
    files = sum(v is not None for v in a.values())
    same = sum(v is not None and k not in TIMED and not k.startswith("logs/") for k, v in a.items())
    print(f"\nsoak: {COUNT} heads, {runs} runs, {kills} kills ({early} at any moment, {kills - early} during items), "
          f"{len(ok) - COUNT} items computed again (killed between their log line and their manifest line); "
          f"{killed_seconds:.0f} s killed and resumed, {clean_seconds:.0f} s uninterrupted; {files} files, "
          f"{same} byte-identical (all but the report and the log), manifest {len(merged)} lines")
