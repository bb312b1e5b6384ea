"""Face assets on disk: a textured OBJ (+ MTL + PNG) and a glTF 2.0 binary (.glb).

Conventions (docs/assets-format.md):

- OBJ: millimetres, template axes (+y up, +z forward, +x toward the subject's left), quads
  kept, ``vt`` in atlas-image space: the template's UDIM coordinate (u, v) becomes (u / 2, v),
  origin bottom-left, because the albedo atlas holds tile 1001 in its left half and tile 1002
  in its right half (facegen.texture.atlas).
- glTF: metres (mm * 0.001), the same axes (glTF is +Y up, +Z forward, right-handed), triangles,
  vertices split at UV seams, TEXCOORD_0 = (u / 2, 1 - v) (glTF's origin is top-left), normals
  of the unsplit mesh so a seam has no shading crease, the PNG embedded, optional morph targets.

The GLB container is written by hand (a JSON chunk and a BIN chunk, 4-byte aligned): the
format is small, it keeps facegen free of another dependency and makes the bytes depend only
on the inputs (no timestamps; the JSON is built in a fixed order).

What every asset of a model shares (seam split, OBJ face lines, glTF statics) comes in a
layout (facegen.assets.layout) built once per model; without one a writer builds its own.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.errors import BadInputError
from ..core.head import ALPHA_MODES, MATERIAL, ROUGHNESS, Material
from ..io.atomic import atomic_write_bytes
from ..io.obj import fixed_lines, mtl_bytes
from ..meshops.geometry import check_finite
from ..meshops.normals import incidence, unit_normals, vertex_normals
from .layout import HeadLayout, LodLayout, SkinLayout, head_layout, head_obj_faces, shaded_tris, skin_layout

if TYPE_CHECKING:
    from ..template import Template

MM_TO_M = 0.001
FORMATS = ("obj", "glb")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_ID_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")

# glTF enums (glTF 2.0 specification, section 5).
_FLOAT, _UINT16, _UINT32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_TRIANGLES = 4
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071
_GLB_MAGIC, _GLB_VERSION = 0x46546C67, 2  # b"glTF"
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942  # b"JSON", b"BIN\0"


# --------------------------------------------------------------------------- geometry


def _checked_verts(template: Template, verts_mm, key: str) -> np.ndarray:
    """(V, 3) float64 or BadInputError naming ``key``: wrong shape, NaN or inf."""
    from ..meshops.geometry import checked_points

    return checked_points(verts_mm, template.n_verts, key, f"the template '{template.name}' needs")


def _checked_id(asset_id: str) -> str:
    if not isinstance(asset_id, str) or not _ID_RE.fullmatch(asset_id):
        raise BadInputError(f"'{asset_id}' is not a file-name-safe id (letters, digits, '.', '_', '-')", key="asset_id")
    return asset_id


def _checked_png(data: bytes) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)) or not bytes(data[:8]) == PNG_SIGNATURE:
        raise BadInputError("is not PNG data (bytes starting with the PNG signature)", key="albedo_png")
    return bytes(data)


def _named_targets(morph_targets):
    """(i, name, delta) of each (name, delta_mm) pair; names must be unique non-empty strings."""
    seen: set[str] = set()
    for i, item in enumerate(morph_targets or ()):
        try:
            name, delta = item
        except (TypeError, ValueError):
            raise BadInputError("each morph target must be a (name, delta_mm) pair", key=f"morph_targets[{i}]") from None
        if not isinstance(name, str) or not name or name in seen:
            raise BadInputError(f"name {name!r} is empty, not a string or repeated", key=f"morph_targets[{i}]")
        seen.add(name)
        yield i, name, delta


def _checked_targets(template: Template, morph_targets) -> list[tuple[str, np.ndarray]]:
    return [(name, _checked_verts(template, delta, f"morph_targets[{i}] '{name}'"))
            for i, name, delta in _named_targets(morph_targets)]


# --------------------------------------------------------------------------- OBJ


def _header(asset_id: str, header_lines: Iterable[str]) -> str:
    lines = [
        f"facegen face asset {asset_id}",
        "units: millimetres",
        "axes: +y up, +z forward (the face looks toward +z), +x toward the subject's left (right-handed)",
        f"vt: atlas image {asset_id}_albedo.png, origin bottom-left; u in [0, 0.5] = UDIM tile 1001 (face),"
        " [0.5, 1] = tile 1002 (head and neck)",
    ]
    return "\n".join([*lines, *header_lines])


def _checked_target(folder: str | os.PathLike, asset_id: str, formats: Iterable[str],
                    albedo_png: bytes) -> tuple[Path, str, tuple[str, ...], bytes]:
    """The checks every writer makes before encoding: (folder, id, formats, png)."""
    folder = Path(folder)
    asset_id = _checked_id(asset_id)
    formats = tuple(formats)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise BadInputError(f"unknown or no formats {unknown or list(formats)}, expected some of {list(FORMATS)}",
                            key="formats")
    if not folder.is_dir():
        raise BadInputError("is not an existing folder", path=folder)
    return folder, asset_id, formats, _checked_png(albedo_png)


def _skin_layout_for(template: Template, layout: SkinLayout | None) -> SkinLayout:
    """``layout`` when it was built for ``template``, a new one when None."""
    if layout is None:
        return skin_layout(template)
    if layout.template is not template:
        raise BadInputError(f"was built for another template than '{template.name}'", key="layout")
    return layout


def obj_asset_bytes(template: Template, verts_mm, *, asset_id: str, header_lines: Sequence[str] = (),
                    layout: SkinLayout | None = None) -> tuple[bytes, bytes]:
    """(OBJ bytes, MTL bytes) of one face: quads, mm, atlas-image ``vt`` (u / 2, v).

    The OBJ says ``mtllib <id>.mtl`` and ``usemtl skin``; the MTL's ``map_Kd`` is
    ``<id>_albedo.png``. ``header_lines`` are appended to the ``#`` header (units and axes
    are always stated). ``layout``: the template's skin_layout, when the caller keeps one.
    """
    asset_id = _checked_id(asset_id)
    v = _checked_verts(template, verts_mm, "verts_mm")
    text = "".join(f"# {line}\n" if line else "#\n" for line in _header(asset_id, header_lines).splitlines())
    text += f"mtllib {asset_id}.mtl\n"
    obj = text.encode("utf-8") + fixed_lines("v", v) + _skin_layout_for(template, layout).obj_tail
    return obj, mtl_bytes(MATERIAL, f"{asset_id}_albedo.png")


# --------------------------------------------------------------------------- glTF


class _Buffer:
    """The GLB's single binary buffer: bufferViews appended 4-byte aligned."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []

    def add(self, data: bytes, target: int | None = None) -> int:
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        pad = -len(data) % 4  # every view starts 4-byte aligned (float32 / uint32 data needs it)
        self.parts.append(data + b"\0" * pad)
        self.size += len(data) + pad
        self.views.append(view)
        return len(self.views) - 1

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _vec_accessor(buf: _Buffer, accessors: list, data: np.ndarray, *, bounds: bool) -> int:
    """A float32 VEC2/VEC3 accessor; ``bounds`` adds min/max (required for POSITION)."""
    data = np.ascontiguousarray(data, dtype="<f4")
    acc = {
        "bufferView": buf.add(data.tobytes(), _ARRAY_BUFFER),
        "componentType": _FLOAT,
        "count": len(data),
        "type": f"VEC{data.shape[1]}",
    }
    if bounds:
        # float(float32) is exact, and json writes the shortest repr that reads back to it, so the
        # validator's min/max check sees exactly the stored values.
        cols = np.ascontiguousarray(data.T)  # reducing contiguous rows is ~25x faster than data.min(0)
        acc["min"] = [float(x) for x in cols.min(1)]
        acc["max"] = [float(x) for x in cols.max(1)]
    accessors.append(acc)
    return len(accessors) - 1


def glb_bytes(template: Template, verts_mm, albedo_png: bytes, *, name: str, morph_targets=None,
              layout: SkinLayout | None = None) -> bytes:
    """A glTF 2.0 binary of one face: one mesh, one triangle primitive, the PNG embedded.

    POSITION in metres (float32, min/max), NORMAL (unit, area-weighted over the unsplit mesh),
    TEXCOORD_0 = (u / 2, 1 - v), uint16 indices when they fit (else uint32), a
    pbrMetallicRoughness material (metallic 0, roughness 0.6) on the albedo texture.

    morph_targets: optional [(name, delta_mm (V, 3))] per template vertex; each becomes a morph
    target of POSITION deltas in metres (with min/max), mesh.weights all 0 and the names in
    mesh.extras.targetNames. ``layout``: the template's skin_layout, when the caller keeps one.
    Same inputs give the same bytes.
    """
    v = _checked_verts(template, verts_mm, "verts_mm")
    png = _checked_png(albedo_png)
    targets = _checked_targets(template, morph_targets)
    skin = _skin_layout_for(template, layout)
    vert_index, uv, tris = skin.vert_index, skin.uv, skin.tris

    # Normals on the unsplit mesh, then copied to every split copy: no crease along UV seams.
    normals = vertex_normals(v, np.asarray(template.tris)).astype(np.float64)[vert_index]
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0.5, normals / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])

    buf = _Buffer()
    accessors: list[dict[str, Any]] = []
    attributes = {
        "POSITION": _vec_accessor(buf, accessors, v[vert_index] * MM_TO_M, bounds=True),
        "NORMAL": _vec_accessor(buf, accessors, normals, bounds=False),
        "TEXCOORD_0": _vec_accessor(buf, accessors, np.stack([uv[:, 0] * 0.5, 1.0 - uv[:, 1]], 1), bounds=False),
    }
    # uint16 when every index fits; 65535 is reserved (primitive restart), so N <= 65535.
    small = len(vert_index) <= 0xFFFF
    index_data = tris.astype("<u2" if small else "<u4").tobytes()
    accessors.append({
        "bufferView": buf.add(index_data, _ELEMENT_ARRAY_BUFFER),
        "componentType": _UINT16 if small else _UINT32,
        "count": int(tris.size),
        "type": "SCALAR",
    })
    indices = len(accessors) - 1
    morphs = [{"POSITION": _vec_accessor(buf, accessors, d[vert_index] * MM_TO_M, bounds=True)} for _, d in targets]
    image_view = buf.add(png)  # images have no bufferView target

    primitive: dict[str, Any] = {"attributes": attributes, "indices": indices, "material": 0, "mode": _TRIANGLES}
    mesh: dict[str, Any] = {"name": name, "primitives": [primitive]}
    if targets:
        primitive["targets"] = morphs
        mesh["weights"] = [0.0] * len(targets)
        mesh["extras"] = {"targetNames": [n for n, _ in targets]}
    binary = buf.bytes()
    doc = {
        "asset": {"version": "2.0", "generator": "facegen"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [mesh],
        "materials": [{
            "name": MATERIAL,
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicFactor": 0.0,
                "roughnessFactor": ROUGHNESS,
            },
        }],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                      "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}],
        "images": [{"bufferView": image_view, "mimeType": "image/png"}],
        "accessors": accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": len(binary)}],
    }
    return _glb_container(doc, binary)


def _glb_container(doc: dict, binary: bytes) -> bytes:
    """GLB = 12-byte header + JSON chunk (space-padded) + BIN chunk (zero-padded), 4-byte aligned."""
    text = json.dumps(doc, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode("ascii")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([
        struct.pack("<III", _GLB_MAGIC, _GLB_VERSION, total),
        struct.pack("<II", len(text), _CHUNK_JSON), text,
        struct.pack("<II", len(binary), _CHUNK_BIN), binary,
    ])


# --------------------------------------------------------------------------- files


def write_asset(
    folder: str | os.PathLike,
    asset_id: str,
    template: Template,
    verts_mm,
    albedo_png: bytes,
    *,
    header_lines: Sequence[str] = (),
    morph_targets=None,
    formats: Sequence[str] = FORMATS,
    layout: SkinLayout | None = None,
) -> dict[str, str]:
    """Write one face's files into the existing ``folder``; returns {file name: sha256 hex}.

    Files: ``<id>.obj`` + ``<id>.mtl`` (format "obj"), ``<id>.glb`` (format "glb") and
    ``<id>_albedo.png`` (either). Every file is encoded before the first is written, so bad
    input (NaN or inf, wrong vertex count, non-PNG texture) raises BadInputError naming the key
    and writes nothing; each write is atomic. The caller stages the folder (atomic_dir).
    Morph targets go into the .glb only. ``layout``: the template's skin_layout (load_models
    keeps one per model); without it one is built here.
    """
    folder, asset_id, formats, png = _checked_target(folder, asset_id, formats, albedo_png)
    layout = _skin_layout_for(template, layout)
    files: dict[str, bytes] = {f"{asset_id}_albedo.png": png}
    if "obj" in formats:
        obj, mtl = obj_asset_bytes(template, verts_mm, asset_id=asset_id, header_lines=header_lines, layout=layout)
        files[f"{asset_id}.mtl"] = mtl
        files[f"{asset_id}.obj"] = obj
    if "glb" in formats:
        files[f"{asset_id}.glb"] = glb_bytes(template, verts_mm, png, name=asset_id, morph_targets=morph_targets,
                                             layout=layout)
    for file_name, data in files.items():  # texture and MTL before the OBJ that refers to them
        atomic_write_bytes(folder / file_name, data)
    return {file_name: hashlib.sha256(files[file_name]).hexdigest() for file_name in sorted(files)}


# --------------------------------------------------------------------------- complete heads
#
# A head (facegen.interior.Head, or anything with the same attributes) is ``verts`` (V, 3) mm and
# ``components``, each with ``name``, ``material``, ``polys`` (F, 4) vertex indices into
# ``verts`` (-1 pads), ``uvs`` (U, 2) in its material image's space (origin bottom-left) and
# ``poly_uvs`` (F, 4). Components may share vertices (the sockets use the skin's seam vertices).


def _checked_head(head, key: str = "head") -> np.ndarray:
    try:
        v = np.asarray(head.verts, dtype=np.float64)
        comps = tuple(head.components)
    except (AttributeError, TypeError, ValueError):
        raise BadInputError("needs 'verts' (V, 3) and 'components'", key=key) from None
    if v.ndim != 2 or v.shape[1] != 3 or not comps:
        raise BadInputError(f"verts of shape {v.shape} and {len(comps)} components", key=key)
    check_finite(v, f"{key}.verts")
    for c in comps:
        if np.asarray(c.polys).max(initial=-1) >= len(v):
            raise BadInputError(f"component '{c.name}' refers to a vertex beyond {len(v) - 1}", key=key)
    return v


def _fitting(layout: HeadLayout | None, comps: tuple, n_verts: int) -> HeadLayout | None:
    """``layout`` when it was built for these components and vertex count (else BadInputError)."""
    if layout is not None and not (layout.fits(comps) and layout.n_verts == n_verts):
        raise BadInputError("was built for another model's components", key="layout")
    return layout


def _checked_materials(head, materials, albedo_png) -> dict[str, Material]:
    out: dict[str, Material] = {}
    for i, m in enumerate(materials or ()):
        if not isinstance(m, Material) or not _ID_RE.fullmatch(m.name) or m.name in out:
            raise BadInputError(f"{m!r} is not a Material with a new, file-name-safe name", key=f"materials[{i}]")
        if m.alpha_mode not in ALPHA_MODES:
            raise BadInputError(f"alpha_mode {m.alpha_mode!r}, expected one of {list(ALPHA_MODES)}",
                                key=f"materials[{i}]")
        if m.texture_png is not None:
            _checked_png(m.texture_png)
        out[m.name] = m
    if MATERIAL not in out and albedo_png is not None:
        out[MATERIAL] = Material(MATERIAL, texture_png=_checked_png(albedo_png))
    missing = sorted({c.material for c in head.components} - set(out))
    if missing:
        raise BadInputError(f"no material given for {missing}", key="materials")
    return out


def _head_header(asset_id: str, header_lines: Iterable[str], materials: dict[str, Material]) -> str:
    maps = ", ".join(f"{m.name}: {m.file_name(asset_id)}" for m in materials.values() if m.texture_png is not None)
    lines = [
        f"facegen head asset {asset_id}",
        "units: millimetres",
        "axes: +y up, +z forward (the face looks toward +z), +x toward the subject's left (right-handed)",
        "groups: one 'g' per component, 'usemtl' its material; vt in each material's image, origin bottom-left",
        f"maps: {maps}",
    ]
    return "\n".join([*lines, *header_lines])


def _mtl_head(asset_id: str, materials: dict[str, Material], used: Sequence[str]) -> bytes:
    out = []
    for name in used:
        m = materials[name]
        r, g, b, a = (float(x) for x in m.base_color)
        out += [f"newmtl {name}", "Ka 0 0 0", f"Kd {r:.4f} {g:.4f} {b:.4f}", "Ks 0 0 0", f"d {a:.4f}",
                "illum 1" if m.alpha_mode == "OPAQUE" else "illum 4"]
        file = m.file_name(asset_id)
        if file:
            out.append(f"map_Kd {file}")
            if m.alpha_mode != "OPAQUE":
                out.append(f"map_d {file}")
        out.append("")
    return "\n".join(out).encode("utf-8")


def head_obj_bytes(head, *, asset_id: str, materials: Sequence[Material] = (), albedo_png: bytes | None = None,
                   header_lines: Sequence[str] = (), layout: HeadLayout | None = None) -> tuple[bytes, bytes]:
    """(OBJ bytes, MTL bytes) of a complete head: every vertex in order (mm, 6 decimals), one
    ``g <component>`` + ``usemtl <material>`` per component, its quads and triangles as they
    are; the MTL has one material per name used, ``map_Kd`` (and ``map_d`` for alpha) naming
    ``<id>_<material>.png`` (``<id>_albedo.png`` for the skin). ``albedo_png`` makes the skin
    material when ``materials`` has none named 'skin'. ``layout``: the model's head_layout,
    when the caller keeps one."""
    asset_id = _checked_id(asset_id)
    v = _checked_head(head)
    mats = _checked_materials(head, materials, albedo_png)
    comps = tuple(head.components)
    layout = _fitting(layout, comps, len(v))
    faces = layout.obj_faces if layout is not None else head_obj_faces(comps)
    used = list(dict.fromkeys(c.material for c in comps))
    text = "".join(f"# {line}\n" if line else "#\n" for line in _head_header(asset_id, header_lines, {
        n: mats[n] for n in used}).splitlines())
    text += f"mtllib {asset_id}.mtl\n"
    return text.encode("utf-8") + fixed_lines("v", v) + faces, _mtl_head(asset_id, mats, used)


def head_normals(head, layout: HeadLayout | None = None) -> np.ndarray:
    """(V, 3) float64 unit vertex normals of a complete head, as its glTF carries them;
    ``layout``: the model's head_layout, when the caller keeps one."""
    v = _checked_head(head)
    comps = tuple(head.components)
    return _head_normals(head, v, comps, _fitting(layout, comps, len(v)))


def _head_normals(head, v: np.ndarray, comps: tuple, layout: HeadLayout | None) -> np.ndarray:
    """unit_normals of the whole head, but a rigid piece (a component with ``rest_normals``,
    its normals in its own frame, and its (R, t) in ``head.rigid``; no other component uses its
    vertices) takes those turned by R: about a third of a complete head's triangles are rigid.
    The layout holds the other pieces' triangles and incidence when the head turns the same."""
    rigid = getattr(head, "rigid", None) or {}
    fixed = [c for c in comps if getattr(c, "rest_normals", None) is not None and c.name in rigid]
    turned = frozenset(c.name for c in fixed)
    if layout is not None and layout.turned == turned:
        tris, inc = layout.shaded_tris, layout.shaded_incidence
    else:
        tris = shaded_tris(comps, turned)
        inc = incidence(tris, len(v))  # the same sums as the layout's (normal_sums without one rounds differently)
    normals = unit_normals(v, tris, inc)
    for c in fixed:
        a, b = c.vertex_range
        normals[a : b + 1] = c.rest_normals @ np.asarray(rigid[c.name][0], dtype=np.float64).T
    return normals


def _checked_head_targets(n_verts: int, morph_targets) -> list[tuple[str, np.ndarray]]:
    out = []
    for i, name, delta in _named_targets(morph_targets):
        d = np.asarray(delta, dtype=np.float32)
        if d.shape != (n_verts, 3):
            raise BadInputError(f"has shape {d.shape}, the head needs {(n_verts, 3)}", key=f"morph_targets[{i}] '{name}'")
        if not np.isfinite(d).all():
            raise BadInputError("has values that are not finite (NaN or inf)", key=f"morph_targets[{i}] '{name}'")
        out.append((name, d))
    return out


TARGET_EPS_MM = 1e-4  # a component's morph target is written when some vertex moves more than this


def head_glb_bytes(head, *, name: str, materials: Sequence[Material] = (), albedo_png: bytes | None = None,
                   morph_targets=None, normals: np.ndarray | None = None,
                   layout: HeadLayout | None = None, lods: Sequence[LodLayout] = ()) -> bytes:
    """A glTF 2.0 binary of a complete head: a root node ``name`` with one child node and one
    mesh per component, each a triangle primitive with its own seam-split vertices (POSITION in
    metres with min/max, NORMAL of the unsplit whole head, TEXCOORD_0 = (u, 1 - v) of its
    material image when the material has a map, uint16 indices) and its own material
    (pbrMetallicRoughness, alphaMode as given, each map embedded once).

    morph_targets: optional [(name, delta_mm (V, 3))] on the head's vertices; a component gets
    the targets that move it (any vertex by more than TARGET_EPS_MM), named in its
    mesh.extras.targetNames, weights 0. ``normals``: head_normals(head) when the caller has
    them already (a thumbnail shades with the same). ``layout``: the model's head_layout (else
    one is built here). ``lods``: the model's LodLayouts (levels 1 ..): each level is one more
    root node ``<name>_lod<k>`` with its own meshes (``<component>_lod<k>``, the same materials
    and maps, the full head's normals and morph targets at its vertices), named by the first
    root's ``MSFT_lod`` extension. Same inputs give the same bytes.
    """
    v = _checked_head(head)
    mats = _checked_materials(head, materials, albedo_png)
    targets = _checked_head_targets(len(v), morph_targets)
    comps = tuple(head.components)
    lod_levels = _checked_lods(lods, comps, len(v))
    layout = _fitting(layout, comps, len(v)) or head_layout(comps, len(v))
    if normals is None:
        normals_all = _head_normals(head, v, comps, layout)
    else:
        normals_all = np.asarray(normals, dtype=np.float64)
        if normals_all.shape != v.shape:
            raise BadInputError(f"has shape {normals_all.shape}, the head needs {v.shape}", key="normals")
    # which vertices each target moves, (T, V): one gather per component finds its targets
    moves = np.array([np.einsum("ij,ij->i", d, d) > TARGET_EPS_MM**2 for _, d in targets]).reshape(len(targets), len(v))

    buf = _Buffer()
    accessors: list[dict[str, Any]] = []
    used = list(dict.fromkeys(c.material for c in comps))
    textures: list[dict[str, Any]] = []
    images: list[dict[str, Any]] = []
    material_docs: list[dict[str, Any]] = []
    for mname in used:
        m = mats[mname]
        pbr: dict[str, Any] = {"metallicFactor": float(m.metallic), "roughnessFactor": float(m.roughness)}
        color = [float(x) for x in m.base_color]
        if color != [1.0, 1.0, 1.0, 1.0]:
            pbr["baseColorFactor"] = color
        if m.texture_png is not None:
            images.append({"bufferView": -1, "mimeType": "image/png", "_png": m.texture_png})
            textures.append({"sampler": 0, "source": len(images) - 1})
            pbr["baseColorTexture"] = {"index": len(textures) - 1}
        doc_m: dict[str, Any] = {"name": mname, "pbrMetallicRoughness": pbr}
        if m.alpha_mode != "OPAQUE":
            doc_m["alphaMode"] = m.alpha_mode
            if m.alpha_mode == "MASK":
                doc_m["alphaCutoff"] = float(m.alpha_cutoff)
        if m.double_sided:
            doc_m["doubleSided"] = True
        material_docs.append(doc_m)

    meshes: list[dict[str, Any]] = []
    nodes: list[dict[str, Any]] = [{"name": name, "children": list(range(1, len(comps) + 1))}]
    _head_meshes(buf, accessors, meshes, nodes, comps, layout, v, normals_all, targets, moves, mats, used, "")
    lod_roots = []
    for lod in lod_levels:
        lv = lod.used
        lod_head = _lod_head(head, v[lv], lod)
        lod_normals = normals_all[lv]  # LOD 0's: a level shades like the full head (and costs nothing)
        lod_roots.append(len(nodes))
        root: dict[str, Any] = {"name": f"{name}_lod{lod.level}", "children": []}
        nodes.append(root)
        root["children"] = _head_meshes(buf, accessors, meshes, nodes, lod.components, lod.layout, lod_head.verts,
                                        lod_normals, [(t, d[lv]) for t, d in targets], moves[:, lv], mats, used,
                                        f"_lod{lod.level}")
    if lod_roots:
        # MSFT_lod: the root holds the full head and names its coarser levels; a viewer without the
        # extension shows the full head (the levels are in no scene).
        nodes[0]["extensions"] = {"MSFT_lod": {"ids": lod_roots}}
        nodes[0]["extras"] = {"MSFT_screencoverage": list(LOD_SCREEN_COVERAGE[: len(lod_roots) + 1])}
    for img in images:
        img["bufferView"] = buf.add(img.pop("_png"))
    binary = buf.bytes()
    doc = {
        "asset": {"version": "2.0", "generator": "facegen"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": nodes,
        "meshes": meshes,
        "materials": material_docs,
    }
    if textures:
        doc["textures"] = textures
        doc["samplers"] = [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR,
                            "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}]
        doc["images"] = images
    doc.update({"accessors": accessors, "bufferViews": buf.views, "buffers": [{"byteLength": len(binary)}]})
    if lod_roots:
        doc["extensionsUsed"] = ["MSFT_lod"]
    return _glb_container(doc, binary)


# MSFT_lod's screen coverage thresholds (share of the viewport's height) for LOD 0, 1, 2, 3.
LOD_SCREEN_COVERAGE = (0.25, 0.1, 0.04, 0.0)


def _head_meshes(buf, accessors, meshes, nodes, comps, layout, v, normals_all, targets, moves, mats, used,
                 suffix: str) -> list[int]:
    """One node and one mesh per component (its name + ``suffix``); returns the node indices."""
    first = len(nodes)
    for c, part in zip(comps, layout.parts):
        m = mats[c.material]
        vert_index = part.vert_index
        attributes = {
            "POSITION": _vec_accessor(buf, accessors, v[vert_index] * MM_TO_M, bounds=True),
            "NORMAL": _vec_accessor(buf, accessors, normals_all[vert_index], bounds=False),
        }
        if m.texture_png is not None:
            accessors.append({"bufferView": buf.add(part.texcoord, _ARRAY_BUFFER), "componentType": _FLOAT,
                              "count": len(part.uv), "type": "VEC2"})
            attributes["TEXCOORD_0"] = len(accessors) - 1
        accessors.append({
            "bufferView": buf.add(part.indices, _ELEMENT_ARRAY_BUFFER),
            "componentType": _UINT16 if part.small_indices else _UINT32,
            "count": int(part.tris.size),
            "type": "SCALAR",
        })
        primitive: dict[str, Any] = {"attributes": attributes, "indices": len(accessors) - 1,
                                     "material": used.index(c.material), "mode": _TRIANGLES}
        mesh: dict[str, Any] = {"name": c.name + suffix, "primitives": [primitive]}
        moving = [targets[t] for t in np.nonzero(moves[:, vert_index].any(1))[0]]
        if moving:
            primitive["targets"] = [{"POSITION": _vec_accessor(buf, accessors, d[vert_index] * np.float32(MM_TO_M),
                                                               bounds=True)} for _, d in moving]
            mesh["weights"] = [0.0] * len(moving)
            mesh["extras"] = {"targetNames": [t for t, _ in moving]}
        meshes.append(mesh)
        nodes.append({"name": c.name + suffix, "mesh": len(meshes) - 1})
    return list(range(first, len(nodes)))


def _checked_lods(lods, comps: tuple, n_verts: int) -> tuple[LodLayout, ...]:
    """``lods`` when each is a LodLayout of these components' model (else BadInputError 'lods')."""
    out = tuple(lods or ())
    names = [c.name for c in comps]
    for i, lod in enumerate(out):
        if (not isinstance(lod, LodLayout) or [c.name for c in lod.components] != names
                or len(lod.used) == 0 or int(lod.used[-1]) >= n_verts):
            raise BadInputError("is not a LodLayout of this head's model (facegen.assets.layout.lod_layouts)",
                                key=f"lods[{i}]")
    return out


def _lod_head(head, verts: np.ndarray, lod: LodLayout):
    """The head at level ``lod``: its kept vertices and the level's components, the rest as is."""
    import dataclasses
    from types import SimpleNamespace

    if dataclasses.is_dataclass(head) and not isinstance(head, type):
        return dataclasses.replace(head, verts=verts, components=lod.components)
    return SimpleNamespace(verts=verts, components=lod.components, rigid=getattr(head, "rigid", None))


def write_head_asset(
    folder: str | os.PathLike,
    asset_id: str,
    head,
    albedo_png: bytes,
    *,
    materials: Sequence[Material] = (),
    header_lines: Sequence[str] = (),
    morph_targets=None,
    formats: Sequence[str] = FORMATS,
    normals: np.ndarray | None = None,
    layout: HeadLayout | None = None,
    lods: Sequence[LodLayout] = (),
) -> dict[str, str]:
    """write_asset for a complete head (facegen.interior.complete_head): returns {file: sha256}.

    Files: ``<id>.obj`` + ``<id>.mtl`` ("obj"), ``<id>.glb`` ("glb"), and every material's map
    ``<id>_<material>.png`` (``<id>_albedo.png`` for the skin's ``albedo_png``). Everything is
    encoded before the first write (bad input raises BadInputError naming the key and writes
    nothing); each write is atomic, maps and MTL before the OBJ. Morph targets go into the .glb.
    ``layout``: the model's head_layout (load_models keeps one per model); without it one is
    built here. ``lods``: the model's LodLayouts (facegen.assets.layout.lod_layouts): the .glb
    holds every level (MSFT_lod) and each level k gets ``<id>_lod<k>.obj`` (the same MTL and maps).
    """
    folder, asset_id, formats, png = _checked_target(folder, asset_id, formats, albedo_png)
    v = _checked_head(head)
    mats = _checked_materials(head, materials, png)
    comps = tuple(head.components)
    lod_levels = _checked_lods(lods, comps, len(v))
    layout = _fitting(layout, comps, len(v)) or head_layout(comps, len(v))
    used = list(dict.fromkeys(c.material for c in comps))
    files: dict[str, bytes] = {}
    for mname in used:
        m = mats[mname]
        map_name = m.file_name(asset_id)  # None exactly when the material has no map
        if m.texture_png is not None and map_name is not None:
            files[map_name] = m.texture_png
    mat_list = [mats[n] for n in used]
    if "obj" in formats:
        obj, mtl = head_obj_bytes(head, asset_id=asset_id, materials=mat_list, header_lines=header_lines,
                                  layout=layout)
        files[f"{asset_id}.mtl"] = mtl
        files[f"{asset_id}.obj"] = obj
        for lod in lod_levels:
            lod_head = _lod_head(head, v[lod.used], lod)
            n_tris = sum(int(p.tris.shape[0]) for p in lod.layout.parts)
            lines = [*header_lines, f"level of detail {lod.level}: {len(lod.used)} of the head's {len(v)} vertices, "
                     f"{n_tris} triangles; materials and maps those of {asset_id}.obj"]
            files[f"{asset_id}_lod{lod.level}.obj"] = head_obj_bytes(lod_head, asset_id=asset_id, materials=mat_list,
                                                                     header_lines=lines, layout=lod.layout)[0]
    if "glb" in formats:
        files[f"{asset_id}.glb"] = head_glb_bytes(head, name=asset_id, materials=mat_list, morph_targets=morph_targets,
                                                  normals=normals, layout=layout, lods=lod_levels)
    for file_name, data in files.items():  # maps and MTL before the OBJ that refers to them
        atomic_write_bytes(folder / file_name, data)
    return {file_name: layout.digest(files[file_name]) for file_name in sorted(files)}
