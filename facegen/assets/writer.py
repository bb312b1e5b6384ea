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
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import struct
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import BadInputError
from ..io.atomic import atomic_write_bytes
from ..io.obj import PolyMesh, mtl_bytes, obj_bytes, triangulate
from ..render import vertex_normals

MATERIAL = "skin"
ROUGHNESS = 0.6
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


def split_seams(template) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One output vertex per distinct (vertex, uv) corner pair, so UV seams are split.

    Returns (vert_index (N,) int64 template vertex of each output vertex, uv (N, 2) float64
    template UDIM coordinates, tris (T, 3) int64 into the output vertices). Output vertices
    are sorted by (vertex, uv index); triangle k is ``template.tris[k]``, i.e.
    ``vert_index[tris] == template.tris``. Vertices no polygon uses are dropped.
    """
    polys = np.asarray(template.polys)
    poly_uvs = np.asarray(template.poly_uvs)
    used = polys >= 0
    # key = vertex * U + uv is ordered exactly as the pair (vertex, uv index).
    n_uv = len(template.uvs)
    keys = polys[used] * n_uv + poly_uvs[used]
    uniq, inverse = np.unique(keys, return_inverse=True)
    corners = np.full(polys.shape, -1, dtype=np.int64)
    corners[used] = inverse.ravel()
    tris = triangulate(corners)
    return uniq // n_uv, np.asarray(template.uvs, dtype=np.float64)[uniq % n_uv], tris


def _checked_verts(template, verts_mm, key: str) -> np.ndarray:
    """(V, 3) float64 or BadInputError naming ``key``: wrong shape, NaN or inf."""
    v = np.asarray(verts_mm, dtype=np.float64)
    want = (template.n_verts, 3)
    if v.shape != want:
        raise BadInputError(f"has shape {v.shape}, the template '{template.name}' needs {want}", key=key)
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        bad = np.nonzero(~finite)[0]
        raise BadInputError(f"{len(bad)} vertices are not finite (NaN or inf), the first is {int(bad[0])}", key=key)
    return v


def _checked_id(asset_id: str) -> str:
    if not isinstance(asset_id, str) or not _ID_RE.fullmatch(asset_id):
        raise BadInputError(f"'{asset_id}' is not a file-name-safe id (letters, digits, '.', '_', '-')", key="asset_id")
    return asset_id


def _checked_png(data: bytes) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)) or not bytes(data[:8]) == PNG_SIGNATURE:
        raise BadInputError("is not PNG data (bytes starting with the PNG signature)", key="albedo_png")
    return bytes(data)


def _checked_targets(template, morph_targets) -> list[tuple[str, np.ndarray]]:
    out: list[tuple[str, np.ndarray]] = []
    seen: set[str] = set()
    for i, item in enumerate(morph_targets or ()):
        try:
            name, delta = item
        except (TypeError, ValueError):
            raise BadInputError("each morph target must be a (name, delta_mm) pair", key=f"morph_targets[{i}]") from None
        if not isinstance(name, str) or not name or name in seen:
            raise BadInputError(f"name {name!r} is empty, not a string or repeated", key=f"morph_targets[{i}]")
        seen.add(name)
        out.append((name, _checked_verts(template, delta, f"morph_targets[{i}] '{name}'")))
    return out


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


def obj_asset_bytes(template, verts_mm, *, asset_id: str, header_lines: Sequence[str] = ()) -> tuple[bytes, bytes]:
    """(OBJ bytes, MTL bytes) of one face: quads, mm, atlas-image ``vt`` (u / 2, v).

    The OBJ says ``mtllib <id>.mtl`` and ``usemtl skin``; the MTL's ``map_Kd`` is
    ``<id>_albedo.png``. ``header_lines`` are appended to the ``#`` header (units and axes
    are always stated).
    """
    asset_id = _checked_id(asset_id)
    v = _checked_verts(template, verts_mm, "verts_mm")
    uv = np.asarray(template.uvs, dtype=np.float64) * np.array([0.5, 1.0])
    mesh = PolyMesh(verts=v, polys=template.polys, uvs=uv, poly_uvs=template.poly_uvs)
    obj = obj_bytes(mesh, header=_header(asset_id, header_lines), mtl_name=f"{asset_id}.mtl", material=MATERIAL)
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
        acc["min"] = [float(x) for x in data.min(0)]
        acc["max"] = [float(x) for x in data.max(0)]
    accessors.append(acc)
    return len(accessors) - 1


def glb_bytes(template, verts_mm, albedo_png: bytes, *, name: str, morph_targets=None) -> bytes:
    """A glTF 2.0 binary of one face: one mesh, one triangle primitive, the PNG embedded.

    POSITION in metres (float32, min/max), NORMAL (unit, area-weighted over the unsplit mesh),
    TEXCOORD_0 = (u / 2, 1 - v), uint16 indices when they fit (else uint32), a
    pbrMetallicRoughness material (metallic 0, roughness 0.6) on the albedo texture.

    morph_targets: optional [(name, delta_mm (V, 3))] per template vertex; each becomes a morph
    target of POSITION deltas in metres (with min/max), mesh.weights all 0 and the names in
    mesh.extras.targetNames. Same inputs give the same bytes.
    """
    v = _checked_verts(template, verts_mm, "verts_mm")
    png = _checked_png(albedo_png)
    targets = _checked_targets(template, morph_targets)
    vert_index, uv, tris = split_seams(template)

    # Normals on the unsplit mesh, then copied to every split copy: no crease along UV seams.
    normals = vertex_normals(v, np.asarray(template.tris)).astype(np.float64)[vert_index]
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0.5, normals / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])

    buf, accessors = _Buffer(), []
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

    primitive = {"attributes": attributes, "indices": indices, "material": 0, "mode": _TRIANGLES}
    mesh = {"name": name, "primitives": [primitive]}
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
    template,
    verts_mm,
    albedo_png: bytes,
    *,
    header_lines: Sequence[str] = (),
    morph_targets=None,
    formats: Sequence[str] = FORMATS,
) -> dict[str, str]:
    """Write one face's files into the existing ``folder``; returns {file name: sha256 hex}.

    Files: ``<id>.obj`` + ``<id>.mtl`` (format "obj"), ``<id>.glb`` (format "glb") and
    ``<id>_albedo.png`` (either). Every file is encoded before the first is written, so bad
    input (NaN or inf, wrong vertex count, non-PNG texture) raises BadInputError naming the key
    and writes nothing; each write is atomic. The caller stages the folder (atomic_dir).
    Morph targets go into the .glb only.
    """
    folder = Path(folder)
    asset_id = _checked_id(asset_id)
    formats = tuple(formats)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise BadInputError(f"unknown or no formats {unknown or list(formats)}, expected some of {list(FORMATS)}",
                            key="formats")
    if not folder.is_dir():
        raise BadInputError("is not an existing folder", path=folder)
    png = _checked_png(albedo_png)
    files: dict[str, bytes] = {f"{asset_id}_albedo.png": png}
    if "obj" in formats:
        obj, mtl = obj_asset_bytes(template, verts_mm, asset_id=asset_id, header_lines=header_lines)
        files[f"{asset_id}.mtl"] = mtl
        files[f"{asset_id}.obj"] = obj
    if "glb" in formats:
        files[f"{asset_id}.glb"] = glb_bytes(template, verts_mm, png, name=asset_id, morph_targets=morph_targets)
    for file_name, data in files.items():  # texture and MTL before the OBJ that refers to them
        atomic_write_bytes(folder / file_name, data)
    return {file_name: hashlib.sha256(files[file_name]).hexdigest() for file_name in sorted(files)}
