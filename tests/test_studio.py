"""facegen studio (docs/studio.md): the API without a browser (bad input answers 4xx JSON and
the server keeps serving), the saved recipe, the CLI's errors, and the page itself in headless
Chromium: click a vertex, drag it, save, and `facegen edit` on the saved recipe gives the mesh the
page showed. On the shipped model and the ICT template (the kit's fixture skips without it)."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import socket
import struct
import textwrap
from dataclasses import replace

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from facegen.commands import main
from facegen.core.errors import BadInputError
from facegen.io.obj import read_obj
from facegen.run.recipe import parse_recipe
from facegen.shape.problem import Handle

RECIPE = """\
version: 1
textures: false
interior: false
formats: [obj]
faces:
  - name: other
    base: {seed: 5}
  - name: head
    base: {seed: 3}
    edits:
      - name: wider nose
        options: {iterations: 10}   # kept by Save; few, so that reopening is quick
        handles:
          - {vertex: nostril_left_outer, displacement: [2, 0, 0], symmetric: true}
"""


@pytest.fixture(scope="module")
def recipe(tmp_path_factory):
    p = tmp_path_factory.mktemp("studio") / "start.yaml"
    p.write_text(RECIPE)
    return p


@pytest.fixture(scope="module")
def server(recipe, kit_dir):
    from facegen.studio.launch import open_session
    from facegen.studio.server import make_server, serve_in_thread

    session = open_session(recipe, face="head", src=kit_dir)
    srv = make_server(session, "127.0.0.1", 0)
    serve_in_thread(srv)
    yield srv
    srv.shutdown()
    srv.server_close()


def call(server, method, path, body=None, *, raw=None, headers=None):
    """(status, content type, body bytes) of one request."""
    conn = http.client.HTTPConnection(*server.server_address[:2], timeout=120)
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    hdrs = {"Content-Type": "application/json"} if method == "POST" else {}
    hdrs.update(headers or {})
    conn.request(method, path, body=data, headers=hdrs)
    r = conn.getresponse()
    out = (r.status, r.getheader("Content-Type"), r.read())
    conn.close()
    return out


def read_frame(body: bytes, n_verts: int):
    n = struct.unpack("<I", body[:4])[0]
    state = json.loads(body[4:4 + n])
    verts = np.frombuffer(body, "<f4", n_verts * 3, 4 + n).reshape(-1, 3)
    moved = np.frombuffer(body, "<f4", n_verts, 4 + n + n_verts * 12)
    return state, verts, moved


def reopen(server, recipe):
    status, _, body = call(server, "POST", "/api/open", {"recipe": str(recipe), "face": "head"})
    assert status == 200, body
    return read_frame(body, server.session.template.n_verts)


def test_opening_a_recipe_replays_its_edits(server, recipe):
    state, verts, moved = reopen(server, recipe)
    assert state["face"] == "head" and state["faces"] == ["other", "head"]
    (e,) = state["edits"]
    assert e["name"] == "wider nose" and e["parts"] == ["nose"] and e["delta_in"] > e["delta_out"] > 0
    assert e["handles"] == [{"vertex": "nostril_left_outer", "displacement": [2.0, 0.0, 0.0], "symmetric": True}]
    assert np.allclose(verts, server.session.verts, atol=1e-4) and moved.max() == pytest.approx(e["max_moved"], 1e-5)
    status, kind, body = call(server, "GET", "/api/topology")
    tris = np.frombuffer(body, "<u4").reshape(-1, 3)
    assert status == 200 and np.array_equal(tris, server.session.template.tris)
    # The heat-map inset's triangles: about a quarter of the face's, on a subset of its vertices.
    status, kind, body = call(server, "GET", "/api/heat-topology")
    coarse = np.frombuffer(body, "<u4").reshape(-1, 3)
    assert status == 200 and 0.2 * len(tris) < len(coarse) < 0.3 * len(tris)
    assert coarse.max() < server.session.template.n_verts and len(np.unique(coarse)) < 0.4 * server.session.template.n_verts


def test_edit_undo_redo_and_the_saved_recipe_round_trips(server, recipe, tmp_path):
    reopen(server, recipe)
    t = server.session.template
    status, _, body = call(server, "POST", "/api/edit", {"vertex": t.landmarks["chin"], "displacement": [0, -1.23456, 2]})
    assert status == 200, body
    state, verts, _ = read_frame(body, t.n_verts)
    assert len(state["edits"]) == 2 and state["edits"][1]["handles"][0] == {"vertex": "chin", "displacement": [0.0, -1.235, 2.0]}
    assert call(server, "POST", "/api/undo", {})[0] == 200
    state, _, _ = read_frame(call(server, "POST", "/api/redo", {})[2], t.n_verts)
    assert len(state["edits"]) == 2 and state["redo"] == 0
    out = tmp_path / "sub" / "saved.yaml"
    status, _, body = call(server, "POST", "/api/save", {"path": str(out)})
    assert status == 200 and json.loads(body)["saved"] == str(out)
    parsed = parse_recipe(out, t)
    assert [f.name for f in parsed.faces] == ["other", "head"] and not parsed.textures.enabled
    assert parsed.formats == ("obj",) and parsed.interior is False
    steps = parsed.faces[1].edits
    assert [s.name for s in steps] == ["wider nose", "edit 2"]
    assert steps[0].options.iterations == 10 and steps[1].options.iterations == 50
    assert steps[1].handles == (Handle("chin", displacement=(0.0, -1.235, 2.0)),)
    assert "vertex: chin" in out.read_text() and "Written by `facegen studio`" in out.read_text()


def test_bad_requests_answer_4xx_json_and_the_server_keeps_serving(server, recipe, tmp_path):
    reopen(server, recipe)
    before = server.session.version
    cases = [
        ("POST", "/api/edit", {"vertex": 99999, "displacement": [1, 0, 0]}, 400, "vertex 99999 does not exist"),
        ("POST", "/api/edit", {"vertex": "nostril_middle", "displacement": [1, 0, 0]}, 400, "unknown landmark"),
        ("POST", "/api/edit", {"vertex": "nose_tip", "displacement": [1, 0, 0], "symmetric": True}, 400, "mid-plane"),
        ("POST", "/api/edit", {"vertex": 10, "displacement": [1, 0]}, 400, "three numbers"),
        ("POST", "/api/edit", {"vertex": 10, "displacement": [1e9, 0, 0]}, 400, "finite numbers"),
        ("POST", "/api/edit", {"vertex": 10, "displacement": [1, 0, 0], "target": [0, 0, 0]}, 400, "exactly one"),
        ("POST", "/api/edit", {"vertex": 10, "displacment": [1, 0, 0]}, 400, "unknown key 'displacment'"),
        ("POST", "/api/edit", {"vertex": True, "displacement": [1, 0, 0]}, 400, "vertex index"),
        ("POST", "/api/edit", [1, 2], 400, "JSON object"),
        ("POST", "/api/redo", {}, 400, "nothing to redo"),
        ("POST", "/api/open", {"recipe": str(tmp_path / "missing.yaml")}, 404, "not found"),
        ("POST", "/api/open", {"recipe": str(recipe), "face": "nobody"}, 400, "no face named 'nobody'"),
        ("POST", "/api/open", {"base": {"seed": -1}}, 400, ">= 0"),
        ("POST", "/api/open", {"base": {"obj": str(tmp_path / "none.obj")}}, 404, "none.obj"),
        ("POST", "/api/save", {"path": str(tmp_path / "a.txt")}, 400, ".yaml"),
        ("GET", "/api/nothing", None, 404, "no such API path"),
        ("GET", "/api/edit", None, 405, "takes POST"),
        ("GET", "/../pyproject.toml", None, 404, "no such page"),
    ]
    for method, path, body, status, message in cases:
        got, kind, answer = call(server, method, path, body)
        assert (got, kind) == (status, "application/json"), (path, body, answer)
        assert message in json.loads(answer)["error"], (path, body, answer)
    got, _, answer = call(server, "POST", "/api/edit", raw=b"{not json")
    assert got == 400 and "not JSON" in json.loads(answer)["error"]
    got, _, answer = call(server, "POST", "/api/undo", raw=b"{}", headers={"Content-Type": "text/plain"})
    assert got == 415
    got, _, _ = call(server, "GET", "/api/frame", headers={"Host": "evil.example:80"})
    assert got == 403  # DNS rebinding: another site's name for this address
    # A save that cannot be written says so and loses no edit.
    (tmp_path / "file").write_text("x")
    got, _, answer = call(server, "POST", "/api/save", {"path": str(tmp_path / "file" / "r.yaml")})
    assert got == 409 and "cannot write" in json.loads(answer)["error"]
    assert server.session.version == before and len(server.session.applied) == 1
    got, _, body = call(server, "GET", "/api/frame")
    assert got == 200 and len(read_frame(body, server.session.template.n_verts)[0]["edits"]) == 1
    got, kind, body = call(server, "GET", "/")
    assert got == 200 and kind.startswith("text/html") and b"studio.js" in body


def test_a_port_in_use_and_a_missing_model_or_base_exit_2_and_3(tmp_path, kit_dir):
    from facegen.studio.server import make_server

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(BadInputError, match=f"port {port} on 127.0.0.1 is in use"):
            make_server(None, "127.0.0.1", port)
        r = CliRunner().invoke(main, ["studio", "--port", str(port), "--src", str(kit_dir)])
        assert r.exit_code == 2 and "is in use" in r.output
    r = CliRunner().invoke(main, ["studio", "--port", "0", "--model", str(tmp_path / "nope"), "--src", str(kit_dir)])
    assert r.exit_code == 3 and "nope" in r.output
    r = CliRunner().invoke(main, ["studio", "--port", "0", "--obj", str(tmp_path / "none.obj"), "--src", str(kit_dir)])
    assert r.exit_code == 3 and "none.obj" in r.output
    r = CliRunner().invoke(main, ["studio", "--port", "0", "--seed", "1", "--obj", "a.obj"])
    assert r.exit_code == 2 and "--obj" in r.output


def save_and_read(server, path):
    status, _, body = call(server, "POST", "/api/save", {"path": str(path)})
    assert status == 200, body
    return yaml.safe_load(path.read_text())


def test_new_edits_take_the_recipes_options_and_facegen_edit_reproduces_them(server, recipe, tmp_path, kit_dir):
    from facegen.shape.problem import EditOptions

    p = tmp_path / "opts.yaml"
    p.write_text(RECIPE.replace("faces:", "options: {iterations: 20, w_reg: 2.5}\nfaces:"))
    status, _, body = call(server, "POST", "/api/open", {"recipe": str(p), "face": "head"})
    assert status == 200, body
    defaults = EditOptions(iterations=20, w_reg=2.5)
    assert server.session.applied[0].step.options == EditOptions(iterations=10, w_reg=2.5)  # its own over them
    status, _, body = call(server, "POST", "/api/edit", {"vertex": "chin", "displacement": [0, -1, 1]})
    assert status == 200, body
    assert server.session.applied[1].step.options == defaults  # a new edit: the recipe's defaults
    saved = tmp_path / "saved.yaml"
    doc = save_and_read(server, saved)
    assert doc["options"] == {"iterations": 20, "w_reg": 2.5}  # kept once, at the top
    edits = doc["faces"][1]["edits"]
    assert edits[0]["options"] == {"iterations": 10} and "options" not in edits[1]
    assert parse_recipe(saved, server.session.template).faces[1].edits[1].options == defaults
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["edit", str(saved), "--out", str(out), "--no-pictures", "--src", str(kit_dir)])
    assert r.exit_code == 0, r.output
    assert np.abs(read_obj(out / "head" / "head.obj").verts - server.session.verts).max() <= 5.1e-7
    reopen(server, recipe)


FULL_RECIPE = """\
version: 1
model: shape-ict
out: renders/crowd
seed: 4
formats: [obj]
expressions: true
interior: false
lods: 3
hair: {style: short, density: 1.5, grey: 0.25}
textures: {source: procedural, resolution: 512, psi: 0.75}
options: {iterations: 12, regularize: false}
random: {count: 2, temperature: 0.8, parts: {nose: {temperature: 0.5}}}
faces:
  - name: other
    base: {seed: 5, index: 2}
    texture: {seed: 9}
    edits:
      - name: lips
        options: {scope: global}
        handles:
          - {vertex: lip_upper_middle, displacement: [0, 0, 1.5]}
  - name: head
    base: {seed: 3}
    parts: {mouth: {from: other}, eyes: {resample: true}}
    edits:
      - name: chin
        handles:
          - {vertex: chin, target: [0, -80, 90]}
"""


def test_save_keeps_every_key_and_face_of_the_opened_recipe(server, recipe, tmp_path):
    p = tmp_path / "full.yaml"
    p.write_text(FULL_RECIPE)
    t = server.session.template
    status, _, body = call(server, "POST", "/api/open", {"recipe": str(p), "face": "head"})
    assert status == 200, body
    assert call(server, "POST", "/api/edit", {"vertex": "nose_tip", "displacement": [0, 0, 1]})[0] == 200
    saved = tmp_path / "elsewhere" / "saved.yaml"  # another folder: the relative 'out' is rebased
    save_and_read(server, saved)
    before, after = parse_recipe(p, t), parse_recipe(saved, t)
    head = after.faces[1]
    assert [s.name for s in head.edits] == ["chin", "edit 2"] and head.edits[1].options == before.options
    assert replace(after, file=p, faces=(after.faces[0], replace(head, edits=head.edits[:1]))) == before
    reopen(server, recipe)


def test_a_recipe_names_its_model_the_studio_loads_it_or_says_why_not(server, recipe, tmp_path):
    shipped = server.session.models.shape.source
    other = tmp_path / "other-model"
    shutil.copytree(shipped, other)
    p = tmp_path / "other.yaml"
    p.write_text(RECIPE.replace("faces:", f"model: {other}\nfaces:"))
    state, _, _ = read_frame(call(server, "POST", "/api/open", {"recipe": str(p), "face": "head"})[2],
                             server.session.template.n_verts)
    assert state["model"] == str(other) and server.session.models.shape.source == other
    assert save_and_read(server, tmp_path / "saved.yaml")["model"] == str(other)
    # A model of another template, a missing one: said with the file, the key and both models.
    config = json.loads((other / "config.json").read_text())
    config["template"]["hash"] = "0" * len(config["template"]["hash"])
    (other / "config.json").write_text(json.dumps(config))
    reopen(server, recipe)  # no 'model': back on the default one
    assert server.session.models.shape.source == shipped and server.session.model_name is None
    before = server.session.version
    got, _, answer = call(server, "POST", "/api/open", {"recipe": str(p)})
    message = json.loads(answer)["error"]
    assert got == 400 and message.startswith(f"{p}: key 'model': ") and "another template" in message
    assert str(other) in message and str(shipped) in message
    p.write_text(RECIPE.replace("faces:", f"model: {tmp_path / 'nope'}\nfaces:"))
    got, _, answer = call(server, "POST", "/api/open", {"recipe": str(p)})
    assert got == 404 and json.loads(answer)["error"].startswith(f"{p}: key 'model': ")
    assert server.session.version == before and server.session.models.shape.source == shipped


# --- the page in headless Chromium ------------------------------------------------------------------

def _chromium():
    """The system browser (Debian's chromium package) and Playwright, or why not."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None, None, "Playwright is not installed (pip install -e '.[test]')"
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        return None, None, "no chromium on PATH (apt-get install chromium)"
    return sync_playwright, exe, None


def test_the_page_drags_a_vertex_and_facegen_edit_reproduces_the_saved_recipe(server, recipe, tmp_path, kit_dir):
    sync_playwright, exe, why = _chromium()
    if why:
        if os.environ.get("CI"):
            pytest.fail(f"the studio's browser test is required in CI: {why}")
        pytest.skip(why)
    reopen(server, recipe)
    t = server.session.template
    saved = tmp_path / "saved.yaml"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 760})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url)
            page.wait_for_function("window.studio && window.studio.ready", timeout=60_000)
            assert page.locator("#edits li").count() == 1  # the recipe's edit, replayed
            shown0 = np.asarray(page.evaluate("studio.positions()")).reshape(-1, 3)
            v = t.landmarks["mouth_corner_left"]
            xy = page.evaluate(f"studio.screenOf({v})")
            page.mouse.click(xy["x"], xy["y"])  # a click picks
            assert "mouth_corner_left" in page.locator("#picked").inner_text() or \
                "mouth_corner_left" in page.locator("#near").inner_text()
            picked = page.evaluate("studio.selected")
            page.check("#symmetric")
            page.mouse.move(xy["x"], xy["y"])
            page.mouse.down()
            for k in range(1, 6):
                page.mouse.move(xy["x"] + 5 * k, xy["y"] - 2 * k)
            # the picked vertex, its mirror, the drag's target and line: SVG over the canvas
            shown_marks = "[...document.querySelectorAll('#marks > *')].map(e => e.style.display !== 'none')"
            assert page.evaluate(shown_marks) == [True, True, True, True]
            page.mouse.up()  # a drag edits
            page.wait_for_function("studio.latencies.length === 1", timeout=120_000)
            assert page.evaluate(shown_marks) == [True, True, False, False]  # the target goes with the old face
            lat = page.evaluate("studio.latencies[0]")  # what benchmarks/studio_latency.py reads
            assert lat["server_ms"] >= lat["solver_ms"] - 0.1 and lat["response_ms"] > lat["solver_ms"]
            assert lat["response_ms"] <= lat["drawn_ms"] <= lat["first_frame_ms"] <= lat["total_ms"]
            shown = np.asarray(page.evaluate("studio.positions()")).reshape(-1, 3)
            assert np.linalg.norm(shown - shown0, axis=1).max() > 0.5  # the displayed mesh moved
            assert np.linalg.norm(shown[picked] - shown0[picked]) > 0.5
            for cell in ("#m-in", "#m-out", "#m-res", "#m-latency"):
                assert any(ch.isdigit() for ch in page.locator(cell).inner_text()), cell
            assert page.locator("#edits li").count() == 2
            page.click("#undo")
            page.wait_for_function("studio.state.redo === 1 && !studio.busy")
            assert "(undone)" in page.locator("#edits li").nth(1).inner_text()
            assert np.abs(np.asarray(page.evaluate("studio.positions()")).reshape(-1, 3) - shown0).max() == 0
            page.click("#redo")
            page.wait_for_function("studio.state.redo === 0 && !studio.busy")
            assert np.abs(np.asarray(page.evaluate("studio.positions()")).reshape(-1, 3) - shown).max() == 0
            # An unwritable path: said on the page, nothing lost; then a good save.
            (tmp_path / "file").write_text("x")
            page.fill("#save-path", str(tmp_path / "file" / "r.yaml"))
            page.click("#save")
            page.wait_for_function("document.querySelector('#message').className === 'error'")
            assert "cannot write" in page.locator("#message").inner_text()
            assert page.locator("#edits li").count() == 2
            page.fill("#save-path", str(saved))
            page.click("#save")
            page.wait_for_function("document.querySelector('#message').className === 'ok'")
            state = page.evaluate("studio.state")
            # Open replays the saved recipe: the same edits, the same mesh.
            page.fill("#open-path", str(saved))
            page.fill("#open-face", "head")
            page.click("#open")
            page.wait_for_function(f"studio.state.recipe === {json.dumps(str(saved))} && !studio.busy", timeout=120_000)
            assert page.locator("#edits li").count() == 2
            assert np.abs(np.asarray(page.evaluate("studio.positions()")).reshape(-1, 3) - shown).max() == 0
            assert not errors, errors
        finally:
            browser.close()
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["edit", str(saved), "--out", str(out), "--no-pictures", "--src", str(kit_dir)])
    assert r.exit_code == 0, r.output
    written = read_obj(out / "head" / "head.obj").verts
    # What the page showed (float32) and what the session computed (float64), against the OBJ (6 decimals).
    assert np.abs(written - shown).max() < 1e-4
    assert np.abs(written - server.session.verts).max() <= 5.1e-7
    manifest = {json.loads(x)["id"]: json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()}
    edits = manifest["head"]["metrics"]["edits"]
    assert [e["name"] for e in edits] == [e["name"] for e in state["edits"]]
    for mine, theirs in zip(state["edits"], edits):
        assert theirs["delta_in_mm"] == pytest.approx(mine["delta_in"], abs=1e-6)
        assert theirs["delta_out_mm"] == pytest.approx(mine["delta_out"], abs=1e-6)
        assert theirs["residual_mm"] == pytest.approx(mine["residual"], abs=1e-6)


def test_recipe_text_names_landmarks_and_keeps_the_documents_settings(tmp_path, template):
    from facegen.run.recipe import EditStep
    from facegen.shape.problem import EditOptions
    from facegen.studio.recipe_yaml import recipe_text

    p = tmp_path / "r.yaml"
    p.write_text(textwrap.dedent(RECIPE).replace("faces:", "seed: 4\nrandom: {count: 2, parts: {nose: {temperature: 0.5}}}\nfaces:"))
    parsed = parse_recipe(p, template)
    step = EditStep("tiny", (Handle(template.landmarks["chin"], displacement=(1e-05, 0.1 + 0.2, -3.0)),),
                    EditOptions(iterations=7))
    face = parsed.faces[1]
    doc = type(parsed)(**{**parsed.__dict__, "faces": (parsed.faces[0], type(face)(**{**face.__dict__, "edits": (step,)}))})
    out = tmp_path / "elsewhere" / "copy.yaml"
    out.parent.mkdir()
    out.write_text(recipe_text(doc, template, out, None))
    again = parse_recipe(out, template)
    assert again.seed == 4 and again.random_count == 2 and again.random_parts == parsed.random_parts
    (s,) = again.faces[1].edits
    assert s.options.iterations == 7 and s.handles[0].vertex == "chin"
    assert s.handles[0].displacement == (1e-05, 0.1 + 0.2, -3.0)  # the same float64 values
