"""Wavefront OBJ reading and writing that keeps quads, vertex order and per-corner UVs.

Polygons are stored padded: ``polys`` is (F, 4) int64 with -1 in the last column of a
triangle, so quads and triangles can be mixed; ``poly_uvs`` indexes ``uvs`` the same way.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import BadInputError, MissingInputError
from .atomic import atomic_write_bytes


@dataclass(frozen=True)
class PolyMesh:
    """A polygon mesh as read from or written to OBJ.

    verts:    (V, 3) float64, in the file's units (mm for facegen's files)
    polys:    (F, 4) int64 vertex indices, -1 pads triangles
    uvs:      (T, 2) float64 texture coordinates, or None
    poly_uvs: (F, 4) int64 indices into ``uvs`` (-1 pads), or None
    groups:   optional (name, first_poly) pairs for ``g`` statements, in order
    """

    verts: np.ndarray
    polys: np.ndarray
    uvs: np.ndarray | None = None
    poly_uvs: np.ndarray | None = None
    groups: tuple[tuple[str, int], ...] = ()


def triangulate(polys: np.ndarray) -> np.ndarray:
    """Split padded polygons into triangles: quad (a, b, c, d) -> (a, b, c), (a, c, d).

    polys: (F, 4) int, -1 pads triangles. Returns (T, 3) int64, quads' two triangles adjacent.
    """
    polys = np.asarray(polys)
    is_quad = polys[:, 3] >= 0
    first = polys[:, [0, 1, 2]]
    second = polys[is_quad][:, [0, 2, 3]]
    # Interleave so triangle order follows polygon order.
    out = np.empty((len(polys) + len(second), 3), dtype=np.int64)
    slot = np.arange(len(polys)) + np.concatenate([[0], np.cumsum(is_quad)[:-1]])
    out[slot] = first
    out[slot[is_quad] + 1] = second
    return out


def read_obj_vertices(path: str | os.PathLike, count: int | None = None) -> np.ndarray:
    """Only the ``v`` lines of an OBJ (fast path for the kit's 100 identity files).

    Returns (V, 3) float64 (the first ``count`` vertices when given).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingInputError("file not found", path=path) from None
    rows = [ln[2:] for ln in data.split(b"\n") if ln.startswith(b"v ")]
    if count is not None:
        if len(rows) < count:
            raise BadInputError(f"has {len(rows)} vertices, expected at least {count}", path=path)
        rows = rows[:count]
    try:
        arr = np.array(b" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        raise BadInputError("a 'v' line is not three numbers", path=path) from None
    if arr.size != 3 * len(rows):
        raise BadInputError("a 'v' line does not have exactly three coordinates", path=path)
    return arr.reshape(-1, 3)


def read_obj(path: str | os.PathLike) -> PolyMesh:
    """Read an OBJ keeping vertex order, quads and per-corner UVs. Normals are ignored.

    Raises BadInputError naming the file and line for anything it cannot read.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise MissingInputError("file not found", path=path) from None
    except IsADirectoryError:
        raise BadInputError("is a folder, expected an OBJ file", path=path) from None
    verts: list[str] = []
    uvs: list[str] = []
    polys: list[list[int]] = []
    poly_uvs: list[list[int]] = []
    groups: list[tuple[str, int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line or line[0] == "#":
            continue
        tag, _, rest = line.partition(" ")
        if tag == "v":
            verts.append(rest)
        elif tag == "vt":
            uvs.append(rest)
        elif tag == "f":
            corners = rest.split()
            if not 3 <= len(corners) <= 4:
                raise BadInputError(
                    f"line {lineno}: a polygon with {len(corners)} corners (only triangles and quads are supported)",
                    path=path,
                )
            vi, ti = [], []
            try:
                for c in corners:
                    parts = c.split("/")
                    vi.append(_obj_index(int(parts[0]), len(verts)))
                    ti.append(_obj_index(int(parts[1]), len(uvs)) if len(parts) > 1 and parts[1] else -1)
            except ValueError:
                raise BadInputError(f"line {lineno}: cannot read polygon '{rest.strip()}'", path=path) from None
            pad = 4 - len(corners)
            polys.append(vi + [-1] * pad)
            poly_uvs.append(ti + [-1] * pad)
        elif tag in ("g", "o"):
            groups.append((rest.strip(), len(polys)))
    if not verts:
        raise BadInputError("no vertices ('v' lines) found", path=path)
    v = _parse_floats(verts, 3, path, "v")
    if not np.all(np.isfinite(v)):
        bad = int(np.nonzero(~np.isfinite(v).all(axis=1))[0][0])
        raise BadInputError(f"vertex {bad} is not finite (NaN or inf)", path=path)
    p = np.array(polys, dtype=np.int64).reshape(-1, 4)
    if p.size and (p.max() >= len(v) or p[p >= 0].min() < 0):
        raise BadInputError("a polygon refers to a vertex that does not exist", path=path)
    pu = np.array(poly_uvs, dtype=np.int64).reshape(-1, 4)
    uv = _parse_floats(uvs, 2, path, "vt") if uvs else None
    has_uv = uv is not None and bool(np.all((pu >= 0) == (p >= 0)))
    if uv is not None and pu.size and pu.max() >= len(uv):
        raise BadInputError("a polygon refers to a texture coordinate that does not exist", path=path)
    return PolyMesh(
        verts=v,
        polys=p,
        uvs=uv if has_uv else None,
        poly_uvs=pu if has_uv else None,
        groups=tuple(groups),
    )


def _obj_index(i: int, n: int) -> int:
    # OBJ indices are 1-based; negative ones count back from the last element read.
    return i - 1 if i > 0 else n + i


def _parse_floats(rows: list[str], width: int, path: Path, tag: str) -> np.ndarray:
    # 'vt' may carry an optional third coordinate; keep the first ``width`` columns.
    try:
        split = [r.split() for r in rows]
        if any(len(s) < width for s in split):
            raise ValueError
        return np.array([s[:width] for s in split], dtype=np.float64)
    except ValueError:
        raise BadInputError(f"a '{tag}' line does not hold {width} numbers", path=path) from None


def _words(chars: list[str]) -> np.ndarray:
    """Little-endian uint32 words of 4-character strings: a digit table one gather reads."""
    return np.frombuffer("".join(chars).encode("ascii"), dtype="<u4").copy()


# A number of 0-999.999999 is 12 characters, three words: " -dd", "d.dd", "dddd"; sign and
# leading zeros are dropped afterwards.
_W_HEAD = _words([f" -{i:02d}" for i in range(100)])  # whole // 10
_W_MID = _words([f"{i // 100}.{i % 100:02d}" for i in range(1000)])  # (whole % 10, frac // 10^4)
_W_TAIL = _words([f"{i:04d}" for i in range(10000)])  # frac % 10^4


def fixed_lines(tag: str, values: np.ndarray) -> bytes:
    """``"<tag> %.6f %.6f ...\n"`` for every row of ``values`` (N, k), from digit tables with
    numpy: several times faster than Python's % formatting, which was the largest single cost
    of writing a complete head (80k numbers), and the same text: the digits are those of
    ``rint(|x| * 1e6)`` but where that lies within 1e-6 of a half, which Python formats; the
    sign follows ``signbit`` as % does ("-0.000000"). Values of 1000 and more (or not finite)
    go through % formatting."""
    a = np.asarray(values, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"fixed_lines needs a 2-d array, got shape {a.shape}")
    n, k = a.shape
    if n == 0 or k == 0:
        return b""
    scaled = np.abs(a) * 1e6
    q = np.rint(scaled)
    if not np.isfinite(q).all() or q.max() >= 1e9:
        return ((tag + " %.6f" * k + "\n") * n % tuple(a.ravel().tolist())).encode("ascii")
    q = q.astype(np.int64)
    # Within a rounding error of a half (common: a 6-decimal UV halved), rint's product can
    # round the other way from the exact binary value: ask Python for those digits.
    tie = np.abs(np.abs(scaled - np.floor(scaled)) - 0.5) < 1e-6
    if tie.any():
        q[tie] = [int(("%.6f" % x).replace(".", "")) for x in np.abs(a[tie]).tolist()]  # noqa: UP031 (the OBJ writer's exact rounding of ties)
    whole, frac = np.divmod(q, 1_000_000)
    words = np.empty((n, k, 3), dtype="<u4")
    words[..., 0] = _W_HEAD[whole // 10]
    words[..., 1] = _W_MID[(whole % 10) * 100 + frac // 10_000]
    words[..., 2] = _W_TAIL[frac % 10_000]
    pre = len(tag)
    line = np.empty((n, pre + 12 * k + 1), dtype=np.uint8)
    line[:, :pre] = np.frombuffer(tag.encode("ascii"), dtype=np.uint8)
    line[:, pre:-1] = words.view(np.uint8).reshape(n, 12 * k)
    line[:, -1] = ord("\n")
    keep = np.ones(line.shape, dtype=bool)
    fields = keep[:, pre:-1].reshape(n, k, 12)
    fields[..., 1] = np.signbit(a)
    fields[..., 2] = whole >= 100
    fields[..., 3] = whole >= 10
    return line[keep].tobytes()


def face_lines(polys: np.ndarray, poly_uvs: np.ndarray | None, group_starts: dict | None = None,
               material: str | None = None) -> str:
    """The ``f`` lines of (F, 4) 0-based polygons (-1 pads a triangle), ``f v/vt`` when
    ``poly_uvs`` is given, with ``g <name>`` (and ``usemtl <material>``) before the polygons
    that start a group ({first polygon: name}); one % formatting per group, not per polygon."""
    polys = np.asarray(polys, dtype=np.int64)
    n = np.where(polys[:, 3] >= 0, 4, 3)
    cols = polys + 1
    if poly_uvs is not None:
        cols = np.stack([cols, np.asarray(poly_uvs, dtype=np.int64) + 1], -1).reshape(len(polys), 8)
        quad, tri = "f %d/%d %d/%d %d/%d %d/%d\n", "f %d/%d %d/%d %d/%d\n"
        used = np.arange(8)[None, :] < 2 * n[:, None]
    else:
        quad, tri = "f %d %d %d %d\n", "f %d %d %d\n"
        used = np.arange(4)[None, :] < n[:, None]
    starts = sorted({i for i in (group_starts or {}) if 0 <= i < len(polys)} | {0})
    out = []
    for a, b in zip(starts, [*starts[1:], len(polys)]):
        if group_starts and a in group_starts:
            out.append(f"g {group_starts[a]}\n" + (f"usemtl {material}\n" if material else ""))
        fmt = "".join(quad if k == 4 else tri for k in n[a:b])
        out.append(fmt % tuple(cols[a:b][used[a:b]].tolist()))
    return "".join(out)


def obj_bytes(mesh: PolyMesh, *, header: str = "", mtl_name: str | None = None, material: str | None = None) -> bytes:
    """Serialize a mesh to OBJ text (1-based, ``f v/vt`` when UVs are present).

    Positions are written with 6 decimals (well below 1 micrometre in mm).
    """
    buf = io.StringIO()
    for line in header.splitlines():
        buf.write(f"# {line}\n" if line else "#\n")
    if mtl_name:
        buf.write(f"mtllib {mtl_name}\n")
    buf.write(fixed_lines("v", mesh.verts).decode("ascii"))
    if mesh.uvs is not None:
        buf.write(fixed_lines("vt", mesh.uvs).decode("ascii"))
    group_starts = dict((first, name) for name, first in mesh.groups)
    if material and not group_starts:
        buf.write(f"usemtl {material}\n")
    buf.write(face_lines(mesh.polys, mesh.poly_uvs, group_starts, material))
    return buf.getvalue().encode("utf-8")


def mtl_bytes(material: str, texture: str | None = None) -> bytes:
    """A minimal MTL with one diffuse material, optionally textured."""
    lines = [f"newmtl {material}", "Ka 0 0 0", "Kd 0.8 0.8 0.8", "Ks 0 0 0", "d 1", "illum 1"]
    if texture:
        lines.append(f"map_Kd {texture}")
    return ("\n".join(lines) + "\n").encode("utf-8")


def write_obj(
    path: str | os.PathLike,
    mesh: PolyMesh,
    *,
    header: str = "",
    material: str = "skin",
    texture: str | None = None,
) -> None:
    """Write ``path`` (.obj) and a sibling .mtl atomically; the OBJ is written last."""
    path = Path(path)
    mtl_path = path.with_suffix(".mtl")
    atomic_write_bytes(mtl_path, mtl_bytes(material, texture))
    atomic_write_bytes(path, obj_bytes(mesh, header=header, mtl_name=mtl_path.name, material=material))
