"""The studio's HTTP API as plain functions: (session, request body) -> Response.

Meshes travel as little-endian binary: the topology once (``GET /api/topology``: Uint32
triangle corners, T x 3; ``GET /api/heat-topology``: the heat-map inset's coarser triangles on the
same vertices), then after every change a *frame*:

    uint32 n       bytes of the JSON state that follows
    n bytes        UTF-8 JSON: the state (edits, metrics, undo/redo counts, ...), padded with
                   spaces to a multiple of 4 bytes
    V x 3 float32  vertex positions, mm
    V float32      how far each vertex moved in the latest edit, mm (the heat map)

Errors are JSON ``{"error": message, "kind": ...}`` with 400 (bad input), 404 (missing file or
unknown path), 409 (cannot write), 413 (body too large); the server keeps serving.
"""

from __future__ import annotations

import hashlib
import json
import math
import mimetypes
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import BadInputError, FacegenError, MissingInputError, WriteError
from ..run.heads import Models
from ..run.recipe import parse_recipe
from ..shape.problem import Handle
from .recipe_yaml import handle_dict, recipe_text, vertex_label, write_recipe
from .session import DISPLACEMENT_DECIMALS, Document, Session, base_face, face_index, new_document

MAX_BODY_BYTES = 1_000_000
MAX_DISPLACEMENT_MM = 1000.0  # a drag across the whole head is ~300 mm; more is a typo


@dataclass(frozen=True)
class Response:
    status: int
    content_type: str
    body: bytes
    headers: dict[str, str] = field(default_factory=dict)


def json_response(body: Any, status: int = 200) -> Response:
    return Response(status, "application/json", json.dumps(body).encode())


def error_response(e: Exception) -> Response:
    if isinstance(e, MissingInputError):
        status, kind = 404, "missing"
    elif isinstance(e, WriteError):
        status, kind = 409, "cannot_write"
    else:
        status, kind = 400, "bad_input"
    return json_response({"error": str(e), "kind": kind}, status)


# --- reading request bodies ---------------------------------------------------------------------

def parse_body(body: bytes) -> dict:
    """A JSON object, or BadInputError saying what is wrong with it."""
    try:
        value = json.loads(body.decode("utf-8")) if body.strip() else {}
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadInputError(f"the request body is not JSON ({e})", key="body") from None
    if not isinstance(value, dict):
        raise BadInputError("the request body must be a JSON object", key="body")
    return value


def _only(body: dict, allowed: tuple[str, ...]) -> None:
    unknown = sorted(set(body) - set(allowed))
    if unknown:
        raise BadInputError(f"unknown key '{unknown[0]}'; expected one of: {', '.join(allowed)}", key=unknown[0])


def _int(body: dict, key: str, default: int | None = None, minimum: int = 0) -> int:
    value = body.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInputError(f"expected an integer, got {json.dumps(value)}", key=key)
    if value < minimum:
        raise BadInputError(f"must be >= {minimum}, got {value}", key=key)
    return value


def _str(body: dict, key: str) -> str:
    value = body.get(key)
    if not isinstance(value, str) or not value.strip():
        raise BadInputError(f"expected a non-empty string, got {json.dumps(value)}", key=key)
    if "\0" in value:
        raise BadInputError("may not hold a NUL character", key=key)
    return value


def _vec3(body: dict, key: str) -> tuple[float, float, float]:
    value = body.get(key)
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)):
        raise BadInputError(f"expected three numbers [x, y, z] in mm, got {json.dumps(value)[:80]}", key=key)
    if not all(math.isfinite(c) and abs(c) <= MAX_DISPLACEMENT_MM for c in value):
        raise BadInputError(f"expected finite numbers of at most {MAX_DISPLACEMENT_MM:g} mm", key=key)
    x, y, z = (round(float(c), DISPLACEMENT_DECIMALS) + 0.0 for c in value)  # + 0.0: no -0.0 in the recipe
    return x, y, z


def _vertex(session: Session, value) -> int | str:
    """A vertex index or landmark name the template has; a landmark's index becomes its name."""
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise BadInputError(f"expected a vertex index or a landmark name, got {json.dumps(value)[:80]}", key="vertex")
    try:
        index = session.template.vertex(value)
    except FacegenError as e:
        raise BadInputError(e.detail, key="vertex") from None
    return vertex_label(session.template, index)


# --- the state ----------------------------------------------------------------------------------

def state(session: Session) -> dict:
    """Everything the page shows besides the mesh."""
    t = session.template
    edits = [{"name": a.step.name, "handles": [handle_dict(t, h) for h in a.step.handles], "parts": list(a.parts),
              "delta_in": a.delta_in, "delta_out": a.delta_out, "residual": a.residual,
              "max_moved": float(a.moved.max()), "seconds": a.seconds} for a in session.applied]
    doc = session.document
    return {
        "version": session.version,
        "face": session.face.name,
        "base": session.face.base.describe(),
        "recipe": str(doc.recipe.file) if doc.recipe.file else None,
        "faces": [f.name for f in doc.recipe.faces],
        "model": session.model_name,
        "encoding_error_mm": session.encoding_error,
        "edits": edits,
        "undo": len(session.applied),
        "redo": len(session.undone),
        "redo_names": [a.step.name for a in reversed(session.undone)],
        "saved_to": str(session.saved_to) if session.saved_to else None,
        "n_verts": t.n_verts,
    }


def frame(session: Session) -> Response:
    """The state and the current mesh in one binary response (see the module docstring)."""
    with session.lock:
        info = json.dumps(state(session)).encode()
        info += b" " * (-len(info) % 4)
        verts = np.ascontiguousarray(session.verts, "<f4")
        moved = np.ascontiguousarray(session.moved, "<f4")
    return Response(200, "application/octet-stream", struct.pack("<I", len(info)) + info + verts.tobytes()
                    + moved.tobytes())


# --- the heat map's triangles ---------------------------------------------------------------------

HEAT_MAP_RATIO = 0.25  # the heat-map inset's triangles against the face's
HEAT_MAP_VERSION = 1  # bump when the decimation changes: the cache key holds it
_heat_lock = threading.Lock()
_heat_tris: dict[str, np.ndarray] = {}


def heat_map_tris(template) -> np.ndarray:
    """(T', 3) int64 triangles for the page's heat-map inset: the template's, decimated to about
    HEAT_MAP_RATIO of them on a subset of its vertices (facegen.meshops.lodchain: no vertex moves),
    so the inset draws the face's own positions, normals and heat colours by vertex index.

    The inset is ~290 px across, where the full mesh has about a triangle per pixel; a software
    renderer (Chromium's SwiftShader) spends the same time on a triangle however small, and drew
    the inset in as long as the face itself (~13 ms; ~4 ms decimated). Made once per template
    (~2 s) and kept in ``$FACEGEN_CACHE/lods/``; the full triangles where the template's UVs do
    not follow its polygons (the decimation keeps UV seams, so it needs them)."""
    from ..io.npzcache import cache_dir, read_arrays, write_arrays
    from ..io.obj import triangulate
    from ..meshops.lodchain import decimation_chain

    h = hashlib.sha256(f"studio heat map {HEAT_MAP_VERSION} {HEAT_MAP_RATIO}".encode())
    for a in (template.verts, template.tris, template.uvs, template.poly_uvs):
        h.update(np.ascontiguousarray(a, "<f8").tobytes())
    key = h.hexdigest()
    with _heat_lock:
        if key in _heat_tris:
            return _heat_tris[key]
        path = cache_dir() / "lods" / f"studio-heat-{key[:32]}.npz"
        stored = read_arrays(path, key)
        if stored is not None and "tris" in stored:
            tris = stored["tris"]
        else:
            tris = np.asarray(template.tris)
            tri_uvs = triangulate(template.poly_uvs)
            if tri_uvs.shape == tris.shape and tri_uvs.min(initial=0) >= 0:
                try:
                    (level,) = decimation_chain(template.verts, tris, tri_uvs, template.uvs, [HEAT_MAP_RATIO])
                    tris = level.tris
                    write_arrays(path, key, {"tris": tris}, "the studio's heat-map triangles")
                except FacegenError:
                    pass  # the full triangles: slower to draw, the same picture
        _heat_tris[key] = tris
        return tris


# --- the handlers ------------------------------------------------------------------------------

def get_template(session: Session, body: dict) -> Response:
    t = session.template
    return json_response({
        "name": t.name,
        "n_verts": t.n_verts,
        "n_tris": len(t.tris),
        "parts": list(t.parts.names),
        "part_ids": t.part_ids.astype(int).tolist(),
        "landmarks": {k: int(v) for k, v in sorted(t.landmarks.items())},
        "mirror": t.mirror.astype(int).tolist() if t.mirror is not None else None,
    })


def get_topology(session: Session, body: dict) -> Response:
    return Response(200, "application/octet-stream", np.ascontiguousarray(session.template.tris, "<u4").tobytes())


def get_heat_topology(session: Session, body: dict) -> Response:
    return Response(200, "application/octet-stream",
                    np.ascontiguousarray(heat_map_tris(session.template), "<u4").tobytes())


def get_frame(session: Session, body: dict) -> Response:
    return frame(session)


def post_edit(session: Session, body: dict) -> Response:
    """One handle: {vertex, displacement: [x, y, z] mm | target: [...], symmetric, name}."""
    _only(body, ("vertex", "displacement", "target", "symmetric", "name"))
    if "vertex" not in body:
        raise BadInputError("give the 'vertex' to drag (an index or a landmark name)", key="vertex")
    vertex = _vertex(session, body["vertex"])
    symmetric = body.get("symmetric", False)
    if not isinstance(symmetric, bool):
        raise BadInputError(f"expected true or false, got {json.dumps(symmetric)[:80]}", key="symmetric")
    if ("displacement" in body) == ("target" in body):
        raise BadInputError("give exactly one of 'displacement' or 'target'", key="displacement")
    kind = "displacement" if "displacement" in body else "target"
    handle = Handle(vertex=vertex, symmetric=symmetric, **{kind: _vec3(body, kind)})
    name = None
    if "name" in body:
        name = _str(body, "name")
        if len(name) > 80 or not all(c.isalnum() or c in "._ -" for c in name) or not name[0].isalnum():
            raise BadInputError("use letters, digits, spaces, '.', '_' or '-', at most 80 characters", key="name")
    session.apply([handle], name=name)
    return frame(session)


def post_undo(session: Session, body: dict) -> Response:
    _only(body, ())
    session.undo()
    return frame(session)


def post_redo(session: Session, body: dict) -> Response:
    _only(body, ())
    session.redo()
    return frame(session)


def _save_path(body: dict) -> Path:
    p = Path(_str(body, "path")).expanduser()
    if p.suffix.lower() not in (".yaml", ".yml"):
        raise BadInputError(f"'{p}': a recipe file ends in .yaml or .yml", key="path")
    return p.absolute()


def post_save(session: Session, body: dict) -> Response:
    """Write the recipe ({path}); a failed write changes nothing in the session."""
    _only(body, ("path",))
    path = _save_path(body)
    with session.lock:
        write_recipe(session.document_now(), session.template, path, session.model_name)
        session.saved_to = path
        session.version += 1
    return json_response({"saved": str(path), "version": session.version})


def post_preview(session: Session, body: dict) -> Response:
    """The YAML that Save would write to {path}."""
    _only(body, ("path",))
    path = _save_path(body)
    with session.lock:
        text = recipe_text(session.document_now(), session.template, path, session.model_name)
    return json_response({"path": str(path), "text": text})


def post_open(session: Session, body: dict) -> Response:
    """{recipe: PATH, face: NAME}: a recipe's face, its edits replayed; or {base: ...}: a new face."""
    _only(body, ("recipe", "face", "base"))
    if ("recipe" in body) == ("base" in body):
        raise BadInputError("give 'recipe' (and optionally 'face') or 'base'", key="recipe")
    if "base" in body:
        session.open(new_document(base_face(session.template, body["base"])))
        return frame(session)
    path = Path(_str(body, "recipe")).expanduser().absolute()
    face = body.get("face")
    if face is not None and not isinstance(face, str):
        raise BadInputError(f"expected a face name, got {json.dumps(face)[:80]}", key="face")
    document, models = open_recipe(session, path, face or None)
    session.open(document, models, document.recipe.model)  # models None (--model): the loaded ones
    return frame(session)


def open_recipe(session: Session, path: Path, face: str | None) -> tuple[Document, Models | None]:
    """The document of a recipe file, parsed against the session's template, and the models to
    replay it with: the recipe's own model (no 'model': the default), as `facegen edit` runs it,
    loaded (~0.4 s) where it is not the one loaded; None with --model, which overrides a recipe's
    as `facegen edit --model` does. A model of another template is refused: the page has one."""
    from ..io.modelstore import resolve_model
    from ..run.recipe import recipe_model
    from ..shape.load import DEFAULT_SHAPE_MODEL, load_shape_model

    models = None
    if not session.model_override:
        wanted = recipe_model(path)
        here = Path(session.models.shape.source)
        try:
            folder = resolve_model(wanted, DEFAULT_SHAPE_MODEL)
            models = session.models
            if folder.resolve() != here.resolve():
                models = replace(models, shape=load_shape_model(folder, session.template))
        except FacegenError as e:
            if e.key == "template.hash":
                raise BadInputError(f"the recipe's model '{wanted}' is made for another template than this "
                                    f"studio's model {here} (the page shows one template): start `facegen "
                                    f"studio {path}` to edit with it", path=path, key="model") from None
            raise type(e)(str(e), path=path, key="model") from None  # a missing one stays 404
    recipe = parse_recipe(path, session.template)
    return Document(recipe, face_index(recipe, face)), models


Handler = Callable[[Session, dict], Response]

ROUTES: dict[tuple[str, str], Handler] = {
    ("GET", "/api/template"): get_template,
    ("GET", "/api/topology"): get_topology,
    ("GET", "/api/heat-topology"): get_heat_topology,
    ("GET", "/api/frame"): get_frame,
    ("POST", "/api/edit"): post_edit,
    ("POST", "/api/undo"): post_undo,
    ("POST", "/api/redo"): post_redo,
    ("POST", "/api/save"): post_save,
    ("POST", "/api/preview"): post_preview,
    ("POST", "/api/open"): post_open,
}

STATIC = resources.files("facegen.studio") / "static"


def static_file(path: str) -> Response:
    """A file of the page (facegen/studio/static); nothing outside it."""
    rel = "index.html" if path in ("", "/") else path.lstrip("/")
    parts = rel.split("/")
    if any(p in ("", ".", "..") or p.startswith(".") for p in parts):
        raise MissingInputError(f"no such page: {path}")
    node = STATIC
    for p in parts:
        node = node / p
    if not node.is_file():
        raise MissingInputError(f"no such page: {path}")
    kind = mimetypes.guess_type(parts[-1])[0] or "application/octet-stream"
    if kind in ("text/javascript", "application/javascript"):
        kind = "text/javascript; charset=utf-8"  # module scripts need a JavaScript type
    elif kind.startswith("text/"):
        kind += "; charset=utf-8"
    return Response(200, kind, node.read_bytes(), {"Cache-Control": "no-cache"})


def handle(session: Session, method: str, path: str, body: bytes) -> Response:
    """Answer one request; a user error becomes a 4xx JSON answer, never an exception."""
    try:
        if path.startswith("/api/"):
            fn = ROUTES.get((method, path))
            if fn is None:
                allowed = [m for (m, p) in ROUTES if p == path]
                if allowed:
                    return json_response({"error": f"{path} takes {', '.join(allowed)}", "kind": "bad_input"}, 405)
                raise MissingInputError(f"no such API path: {path}")
            return fn(session, parse_body(body) if method == "POST" else {})
        if method != "GET":
            return json_response({"error": f"{method} is not supported here", "kind": "bad_input"}, 405)
        return static_file(path)
    except FacegenError as e:
        return error_response(e)
