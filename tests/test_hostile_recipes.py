"""Hostile recipes (issue 17): every bad input ends with a documented exit code, one line naming
the file, no traceback, and nothing written.

The fixed cases are the files a fuzzer finds first (alias bombs, deep nesting, huge numbers,
characters YAML refuses); the property test generates recipes in the shape of
facegen/schemas/recipe.schema.json, breaks them, and runs each through the real command line
in-process: `facegen validate`, and `facegen sample` where validate refuses (the refusing paths
only, so the test stays fast).
"""

from __future__ import annotations

import os
import tempfile
import time
import tracemalloc
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facegen.commands import main
from facegen.core.errors import BadInputError
from facegen.io.obj import PolyMesh, write_obj
from facegen.run.names import RESERVED
from facegen.run.recipe import parse_recipe


def _cli(*args) -> tuple[int, str]:
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), f"{args}: {r.exception!r}\n{r.output}"
    assert "Traceback" not in r.output, r.output
    return r.exit_code, r.output


def _bomb(levels: int = 9, width: int = 10) -> str:
    """width ** levels leaves in a few hundred bytes."""
    lines = [f"a0: &a0 [{', '.join(['x'] * width)}]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]" for i in range(1, levels + 1)]
    return "version: 1\nrandom: {count: 1}\n" + "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_at_once_with_little_memory(tmp_path, template):
    p = tmp_path / "bomb.yaml"
    p.write_text(_bomb())  # 10^10 leaves once expanded
    tracemalloc.start()
    t = time.perf_counter()
    try:
        with pytest.raises(BadInputError, match=r"bomb\.yaml:\d+: more than 100,000 keys, values and list items once "
                                                r"its aliases are expanded"):
            parse_recipe(p, template)
        seconds = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert seconds < 0.5 and peak < 20e6, (seconds, peak)


def test_a_merge_key_bomb_and_a_self_reference_are_refused(tmp_path, template):
    # Each level merges the one below twice: 2^40 keys once flattened.
    merge = "version: 1\nm0: &m0 {k: 1}\n" + "".join(f"m{i}: &m{i} {{<<: [*m{i - 1}, *m{i - 1}]}}\n" for i in range(1, 41))
    cases = [(merge, "more than 100,000"), ("version: 1\nrandom: &r {count: 1, parts: *r}\n", "contains it"),
             ("version: 1\nfaces: &f [{name: a, base: {seed: 1}, edits: *f}]\n", "contains it")]
    for text, message in cases:
        p = tmp_path / "recipe.yaml"
        p.write_text(text)
        t = time.perf_counter()
        with pytest.raises(BadInputError, match=message):
            parse_recipe(p, template)
        assert time.perf_counter() - t < 0.5


def test_aliases_within_the_limits_read_as_their_values(tmp_path, template):
    p = tmp_path / "recipe.yaml"
    p.write_text("version: 1\noptions: &o {iterations: 7}\nfaces:\n  - name: a\n    base: &b {seed: 3}\n"
                 "    edits: [{options: *o, handles: [{vertex: nose_tip, displacement: [0, 0, 1]}]}]\n"
                 "  - {name: b, base: *b}\n")
    recipe = parse_recipe(p, template)
    assert recipe.faces[0].edits[0].options.iterations == 7 and recipe.faces[1].base.seed == 3


@pytest.mark.parametrize("text,message", [
    ("version: 1\nx: " + "[" * 100_000 + "]" * 100_000 + "\n", "nested more than 50 levels deep"),
    ("version: 1\n" + "".join(" " * i + f"k{i}:\n" for i in range(60)), "nested more than 50 levels deep"),
    ("version: 1\nx: [" + "1, " * 200_000 + "1]\n", "more than 100,000 keys"),
    ("version: 1\nout: " + "a" * 1_000_001 + "\n", "larger than 1,000,000 bytes"),
    ("version: 1\nseed: 1" + "0" * 5000 + "\n", "cannot read the value"),
    ("version: 1\nseed: 2001-13-45\n", "cannot read the value (month must be in 1..12)"),
    ("version: 1\nout: a\x00b\n", "character #x0000 is not allowed"),
    ('version: 1\nout: "a\\0b"\nrandom: {count: 1}\n', "NUL character"),
    ('version: 1\nout: "\\ud800"\nrandom: {count: 1}\n', "lone surrogate"),
    ('version: 1\n"\\udfff": 1\n', "lone surrogate"),
    ("version: 1\nmodel: " + "m" * 300 + "\nrandom: {count: 1}\n", "at most 255 bytes"),
    ("version: 1\nout: ~nosuchuser-h5/x\nrandom: {count: 1}\n", "cannot expand '~'"),
    ("version: 1\noptions: {lr: 1" + "0" * 400 + "}\nrandom: {count: 1}\n", "expected a finite number"),
    ("version: 1\nrandom: {count: 1, temperature: .nan}\n", "expected a finite number"),
    ("version: 1\nrandom: {count: 1, parts: {nose: {temperature: .inf}}}\n", "expected a finite number"),
    ("version: 1\nformats: [obj, {a: b}]\nrandom: {count: 1}\n", "expected one of: obj, glb, got a mapping"),
])
def test_hostile_files_are_refused_fast_with_the_file_named(tmp_path, kit_dir, text, message):
    p = tmp_path / "recipe.yaml"
    p.write_bytes(text.encode("utf-8", "surrogatepass"))
    t = time.perf_counter()
    code, output = _cli("validate", p, "--src", kit_dir)
    assert code == 2 and f"facegen: error: {p}" in output and message in output, output
    assert time.perf_counter() - t < 15  # the largest take about 3 s on one core: bounded, not minutes or hours
    assert len(output) < 1000 and output.count("\n") == 1
    assert os.listdir(tmp_path) == ["recipe.yaml"]


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
def test_an_endless_file_is_read_only_to_the_limit(kit_dir):
    code, output = _cli("validate", "/dev/zero", "--src", kit_dir)
    assert code == 2 and "larger than 1,000,000 bytes" in output


# --- the property test ------------------------------------------------------------------------

PARTS = ("forehead", "eyes", "ears", "nose", "cheeks", "mouth", "chin", "scalp_neck")
ODD_NAMES = (*RESERVED, *(r.upper() for r in RESERVED), "Manifest", "head_0_00001", "HEAD_7_00000", "a.", "a\n",
             "", " a", "a/b", "..", "-", "x" * 81, "ä", "a\tb", "a\x00b", "CON", "report.HTML ")
GOOD_OBJ = "@GOOD_OBJ@"  # replaced with the path of a mesh on the template's topology

# Most values are good (one_of picks its branches evenly), so that the mutations reach deep into the parser.
seeds = st.one_of(st.integers(0, 20), st.integers(0, 20), st.integers(0, 20), st.sampled_from([2**63 - 1, 2**63, -1]))
good_name = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9._ -]{0,10}", fullmatch=True)
names = st.one_of(good_name, good_name, good_name, st.sampled_from(ODD_NAMES))
small = st.floats(0, 2, allow_nan=False)
vec3 = st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3)
seed_base = st.fixed_dictionaries({"seed": seeds}, optional={"index": seeds})
base = st.one_of(
    seed_base, seed_base, seed_base,
    st.fixed_dictionaries({"obj": st.sampled_from(["missing.obj", "bad.obj", GOOD_OBJ])}),
    st.fixed_dictionaries({"dataset": st.sampled_from(["missing-data", "not-a-dataset"]), "index": seeds}),
)
options = st.fixed_dictionaries({}, optional={
    "iterations": st.one_of(st.integers(0, 100), st.just(10**9)), "lr": st.floats(0.001, 1), "w_reg": small,
    "scope": st.sampled_from(["part", "global"]), "regularize": st.booleans(),
    "solver": st.sampled_from(["adam", "lm", "reference"])})
vertex = st.one_of(st.sampled_from(["nose_tip", "chin", "nostril_left_outer", "mouth_corner_left", "nose_tipp"]),
                   st.sampled_from([0, 5, 10585, 11247, 11248, -1]))
handle = st.builds(lambda v, kind, vec, sym: {"vertex": v, kind: vec, **({} if sym is None else {"symmetric": sym})},
                   vertex, st.sampled_from(["displacement", "target"]), vec3, st.none() | st.booleans())
edit = st.fixed_dictionaries({"handles": st.lists(handle, min_size=1, max_size=2)},
                             optional={"name": names, "options": options})
control = st.fixed_dictionaries({}, optional={"temperature": small, "resample": st.booleans()})
face_control = st.fixed_dictionaries({}, optional={"temperature": small, "resample": st.booleans(),
                                                   "from": st.one_of(names, seed_base)})
face = st.fixed_dictionaries({"name": names, "base": base}, optional={
    "parts": st.dictionaries(st.sampled_from(PARTS), face_control, max_size=2),
    "texture": st.fixed_dictionaries({"seed": seeds}, optional={"index": seeds}),
    "edits": st.lists(edit, max_size=2)})
textures = st.one_of(st.booleans(), st.fixed_dictionaries({}, optional={
    "enabled": st.booleans(), "source": st.sampled_from(["gan", "procedural", "procedural"]),
    "model": st.sampled_from(["texture-gan", "nope"]), "upscaler": st.sampled_from(["texture-upscaler", "none"]),
    "resolution": st.sampled_from([16, 256, 1024, 1024, 8192, 16384]), "psi": small}))
counts = st.one_of(st.integers(0, 3), st.integers(0, 3), st.sampled_from([10**6, 10**6 + 1, 10**12]))
random_heads = st.fixed_dictionaries({"count": counts}, optional={
    "temperature": small, "parts": st.dictionaries(st.sampled_from(PARTS), control, max_size=2)})
recipes = st.fixed_dictionaries(
    {"version": st.just(1), "random": random_heads, "faces": st.lists(face, max_size=3)},
    optional={"model": st.sampled_from(["shape-ict", "shape-ict", "shape-ict", "nope"]),
              "out": st.sampled_from(["out/x", "../elsewhere"]), "seed": seeds,
              "formats": st.lists(st.sampled_from(["obj", "glb"]), min_size=1, max_size=2, unique=True),
              "expressions": st.booleans(), "interior": st.booleans(), "textures": textures, "options": options})

hostile_values = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.sampled_from([10**12, 10**30, 2**63, -1, 10**400]),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12), st.sampled_from(ODD_NAMES),
    st.lists(st.integers(0, 3), max_size=3), st.dictionaries(st.text(max_size=4), st.integers(0, 3), max_size=2),
    st.binary(max_size=8))
# Text pasted into the YAML at a random line: YAML that PyYAML reads into odd values, or cannot read.
snippets = st.sampled_from([
    "\x00", "\x07", "\t", ": :", "- ", "*nope", "&a", "!!binary bad=", "!!python/object:os.system x", "? [a]",
    "{", "]", "'", '"\\ud800"', "<<: *a", "x: 2001-13-45", "x: 1" + "0" * 5000, "%YAML 9.9", "--- ", "...",
    "x: " + "[" * 80, _bomb(6, 10)[11:], "x: &s [1, *s]"])


def _nodes(doc, seen=None):
    """Every (container, key) of a document, for mutations (a shared or cyclic part once)."""
    seen = set() if seen is None else seen
    if id(doc) in seen:
        return
    seen.add(id(doc))
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for k, v in list(items):
        yield doc, k
        yield from _nodes(v, seen)


def _mutate(doc, data) -> bytes:
    for _ in range(data.draw(st.integers(0, 3), label="mutations")):
        spots = list(_nodes(doc))
        kind = data.draw(st.sampled_from(["replace", "unknown key", "delete", "share"]), label="mutation")
        if not spots:
            break
        container, key = data.draw(st.sampled_from(spots), label="where")
        if kind == "replace":
            container[key] = data.draw(hostile_values, label="value")
        elif kind == "unknown key" and isinstance(container[key], dict):
            container[key][data.draw(st.sampled_from(["colour", "Name", "names", 7, "seed "]), label="key")] = 1
        elif kind == "delete":
            del container[key]
        elif kind == "share":  # the same object twice: the dump writes an anchor and an alias
            other, okey = data.draw(st.sampled_from(spots), label="other")
            try:
                other[okey] = container[key]
            except (KeyError, IndexError, TypeError):
                pass
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=data.draw(st.booleans(), label="unicode"))
    raw = text.encode("utf-8")
    cut = data.draw(st.sampled_from(["none", "none", "truncate", "bytes", "snippet"]), label="text mutation")
    if cut == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw)), label="at")]
    elif cut == "bytes":
        at = data.draw(st.integers(0, len(raw)), label="at")
        raw = raw[:at] + data.draw(st.binary(min_size=1, max_size=6), label="bytes") + raw[at:]
    elif cut == "snippet":
        lines = raw.split(b"\n")
        at = data.draw(st.integers(0, len(lines)), label="line")
        lines.insert(at, data.draw(snippets, label="snippet").encode("utf-8", "surrogatepass"))
        raw = b"\n".join(lines)
    return raw


@pytest.fixture(scope="module")
def good_obj(tmp_path_factory, template):
    path = tmp_path_factory.mktemp("hostile") / "head.obj"
    write_obj(path, PolyMesh(verts=template.verts, polys=template.polys))
    return path


# 200 examples with a fixed seed: about 7 s on one core (the whole file 13 s); the refused ones
# also run `facegen sample`, which must refuse them the same way and write nothing.
@settings(max_examples=200, derandomize=True, database=None, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
@given(doc=recipes, data=st.data())
def test_generated_and_broken_recipes_end_cleanly(kit_dir, good_obj, doc, data):
    raw = _mutate(doc, data).replace(GOOD_OBJ.encode(), str(good_obj).encode())
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "bad.obj").write_text("v 1 2\n")
        (d / "not-a-dataset").mkdir()
        recipe = d / "recipe.yaml"
        recipe.write_bytes(raw)
        before = sorted(os.listdir(d))
        code, output = _cli("validate", recipe, "--src", kit_dir)
        assert code in (0, 2, 3), output
        if code:  # one line, the user's strings in it shortened and escaped
            assert output.startswith("facegen: error: ") and output[:-1].isprintable() and len(output) < 2000, output
        assert sorted(os.listdir(d)) == before  # validate writes nothing
        if code:
            out = d / "out-sample"
            scode, soutput = _cli("sample", recipe, "--out", out, "--no-pictures", "--src", kit_dir)
            assert scode == code and not out.exists(), soutput  # the same refusal as validate
            assert sorted(os.listdir(d)) == before
