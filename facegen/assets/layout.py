"""The topology every asset of one model shares, built once when the models load.

A ``SkinLayout`` (from a template) and a ``HeadLayout`` (from a complete head's components)
hold what the writers (facegen.assets.writer) would otherwise recompute for every asset: the
seam split, the OBJ text that follows the positions, the glTF bytes that do not depend on the
head, the triangles and incidence matrix of the normals, and the sha256 of the maps every head
carries. facegen.run.heads.load_models builds them and passes them to the writers; a writer
called without one builds it (the same bytes, only slower).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.head import MATERIAL, Component
from ..io.obj import face_lines, fixed_lines, triangulate
from ..meshops.normals import incidence

if TYPE_CHECKING:
    import scipy.sparse as sp

    from ..template import Template



def split_seams(template: Template | Component) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One output vertex per distinct (vertex, uv) corner pair, so UV seams are split.

    ``template``: anything with ``polys`` (F, 4), ``poly_uvs`` (F, 4) and ``uvs`` (U, 2).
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


def _read_only(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.flags.writeable = False


@dataclass(frozen=True, eq=False)
class SkinLayout:
    """A skin-only asset's topology (write_asset).

    template:   the template it was built from (a writer given another refuses it)
    vert_index: (N,) int64 template vertex of each glTF vertex (split_seams)
    uv:         (N, 2) float64 UDIM coordinates of each glTF vertex
    tris:       (T, 3) int64 triangles into the glTF vertices
    obj_tail:   the OBJ after its ``v`` lines: ``vt`` (u / 2, v), ``usemtl skin``, ``f v/vt``
    """

    template: Template
    vert_index: np.ndarray
    uv: np.ndarray
    tris: np.ndarray
    obj_tail: bytes


def skin_layout(template: Template) -> SkinLayout:
    """The SkinLayout of ``template`` (polys, poly_uvs, uvs: topology only)."""
    vert_index, uv, tris = split_seams(template)
    _read_only(vert_index, uv, tris)
    atlas_uv = np.asarray(template.uvs, dtype=np.float64) * np.array([0.5, 1.0])
    text = fixed_lines("vt", atlas_uv).decode("ascii") + f"usemtl {MATERIAL}\n"
    tail = (text + face_lines(template.polys, template.poly_uvs, {}, MATERIAL)).encode("ascii")
    return SkinLayout(template, vert_index, uv, tris, tail)


@dataclass(frozen=True, eq=False)
class PartLayout:
    """One component's glTF primitive, less what depends on the head.

    vert_index: (N,) int64 head vertex of each of its seam-split vertices
    uv:         (N, 2) float64 their coordinates in the material's image
    tris:       (T, 3) int64 triangles into them
    texcoord:   TEXCOORD_0 bytes, (u, 1 - v) float32
    indices:    index bytes, uint16 when N <= 65535 (65535 is reserved), else uint32
    """

    vert_index: np.ndarray
    uv: np.ndarray
    tris: np.ndarray
    texcoord: bytes
    indices: bytes

    @property
    def small_indices(self) -> bool:
        return len(self.vert_index) <= 0xFFFF


@dataclass(frozen=True, eq=False)
class HeadLayout:
    """A complete head's topology (write_head_asset), for one model's components.

    components:  the components it was built from (a writer given others refuses it)
    n_verts:     the head's vertex count
    parts:       one PartLayout per component
    obj_faces:   the OBJ after its ``v`` lines: every component's ``vt``, then per component
                 ``g``, ``usemtl`` and its ``f v/vt`` lines in polygon order
    turned:      names of the components with ``rest_normals``, whose normals head_normals
                 turns rather than computes (when the head's ``rigid`` places them all, as the
                 interior's heads do)
    shaded_tris: (T, 3) triangles of the other components, and ``shaded_incidence`` their
                 (n_verts, T) sparse vertex incidence, for unit_normals
    map_digests: (PNG bytes, sha256 hex) of the maps every head of the model carries
    """

    components: tuple[Component, ...]
    n_verts: int
    parts: tuple[PartLayout, ...]
    obj_faces: bytes
    turned: frozenset[str]
    shaded_tris: np.ndarray
    shaded_incidence: sp.csr_matrix
    map_digests: tuple[tuple[bytes, str], ...] = ()

    def fits(self, components: Iterable) -> bool:
        """Whether this layout was built from exactly these component objects."""
        return same_components(components, self.components)

    def digest(self, data: bytes) -> str:
        """sha256 hex of ``data``, looked up for the model's shared maps (a bytes comparison is
        a length check for anything else)."""
        for png, hexdigest in self.map_digests:
            if png == data:
                return hexdigest
        return hashlib.sha256(data).hexdigest()


def same_components(a: Iterable, b: Iterable) -> bool:
    """Whether ``a`` and ``b`` hold the same component objects in the same order (a layout
    belongs to the model whose components it was built from)."""
    a, b = tuple(a), tuple(b)
    return len(a) == len(b) and all(x is y for x, y in zip(a, b))


def head_layout(components: Iterable[Component], n_verts: int, shared_maps: Iterable[bytes] = ()) -> HeadLayout:
    """The HeadLayout of a model's ``components`` on ``n_verts`` head vertices; ``shared_maps``:
    the PNGs every head carries (the interior's item-independent maps), hashed here once."""
    comps = tuple(components)
    parts = []
    for c in comps:
        vert_index, uv, tris = split_seams(c)
        _read_only(vert_index, uv, tris)
        texcoord = np.ascontiguousarray(np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), dtype="<f4").tobytes()
        small = len(vert_index) <= 0xFFFF
        parts.append(PartLayout(vert_index, uv, tris, texcoord, tris.astype("<u2" if small else "<u4").tobytes()))
    turned = frozenset(c.name for c in comps if getattr(c, "rest_normals", None) is not None)
    tris = shaded_tris(comps, turned)
    _read_only(tris)
    digests = tuple((bytes(png), hashlib.sha256(png).hexdigest()) for png in dict.fromkeys(shared_maps))
    return HeadLayout(comps, int(n_verts), tuple(parts), head_obj_faces(comps), turned, tris,
                      incidence(tris, n_verts), digests)


def shaded_tris(components: Iterable[Component], turned: Iterable[str]) -> np.ndarray:
    """(T, 3) triangles, in component order, of the components whose normals are computed: all
    but those with ``rest_normals`` named in ``turned``."""
    turned = set(turned)
    return np.concatenate([triangulate(np.asarray(c.polys)) for c in components
                           if getattr(c, "rest_normals", None) is None or c.name not in turned])


def head_obj_faces(components: Iterable[Component]) -> bytes:
    """The OBJ's ``vt`` lines, then per component ``g <name>``, ``usemtl <material>`` and its
    ``f v/vt`` lines in polygon order: everything but the positions."""
    vt = []
    faces = []
    offset = 0
    for c in components:
        uv = np.asarray(c.uvs, dtype=np.float64)
        vt.append(fixed_lines("vt", uv).decode("ascii"))
        uvs = np.where(np.asarray(c.poly_uvs) >= 0, np.asarray(c.poly_uvs, dtype=np.int64) + offset, -1)
        faces.append(face_lines(c.polys, uvs, {0: c.name}, c.material))
        offset += len(uv)
    return ("".join(vt) + "".join(faces)).encode("ascii")


# --------------------------------------------------------------------------- levels of detail

LOD_RATIOS = (0.5, 0.25, 0.125)  # triangles of LOD 1, 2, 3 against LOD 0, per component
MAX_LODS = 1 + len(LOD_RATIOS)  # LOD 0 (the full head) and its coarser levels
LOD_VERSION = 1  # bump when the decimation changes: the cache key holds it


@dataclass(frozen=True, eq=False)
class LodLayout:
    """Level ``level`` (1 ..) of a model's heads: one topology for every head of the model.

    used:       (n,) int64 sorted head vertices the level keeps; its vertex j is head vertex
                ``used[j]`` (the level of a head is ``head.verts[used]``, of a morph target
                ``delta[used]``)
    components: the level's components (the head's names, materials and UVs; triangles padded
                to (F, 4) with -1; rigid pieces keep their rest normals for the vertices kept)
    layout:     their HeadLayout, for the writers
    """

    level: int
    used: np.ndarray
    components: tuple[Component, ...]
    layout: HeadLayout


def _lod_key(components: tuple[Component, ...], rest_verts: np.ndarray) -> str:
    h = hashlib.sha256(f"lods {LOD_VERSION} {LOD_RATIOS}".encode())
    h.update(np.ascontiguousarray(rest_verts, dtype="<f8").tobytes())
    for c in components:
        h.update(c.name.encode() + b"\0")
        for a in (c.polys, c.poly_uvs, c.uvs):
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    return h.hexdigest()


def lod_chain(components: Iterable[Component], rest_verts) -> list[list]:
    """Per component, its decimation Levels (facegen.meshops.lodchain) at LOD_RATIOS, made from
    the rest positions ``rest_verts`` (the kit's neutral head) once and kept in
    ``$FACEGEN_CACHE/lods/`` keyed by the components' topology and UVs and those positions.

    A vertex another component uses (the sockets' seam with the skin) is never removed, so the
    pieces stay joined at every level."""
    from ..io.npzcache import cache_dir, read_arrays, write_arrays
    from ..meshops.lodchain import Level, decimation_chain

    comps = tuple(components)
    rest = np.asarray(rest_verts, dtype=np.float64)
    key = _lod_key(comps, rest)
    path = cache_dir() / "lods" / f"{key[:32]}.npz"
    stored = read_arrays(path, key)
    names = [f"{i}.{k}.{a}" for i in range(len(comps)) for k in range(len(LOD_RATIOS)) for a in ("tris", "uvs", "src")]
    if stored is not None and all(n in stored for n in names):
        return [[Level(stored[f"{i}.{k}.tris"], stored[f"{i}.{k}.uvs"], stored[f"{i}.{k}.src"])
                 for k in range(len(LOD_RATIOS))] for i in range(len(comps))]
    users = np.zeros((len(rest), len(comps)), bool)
    for i, c in enumerate(comps):
        p = np.asarray(c.polys)
        users[p[p >= 0], i] = True
    shared = users.sum(1) > 1
    chain = []
    for c in comps:
        tris, tri_uvs = triangulate(np.asarray(c.polys)), triangulate(np.asarray(c.poly_uvs))
        chain.append(decimation_chain(rest, tris, tri_uvs, c.uvs, LOD_RATIOS, fixed=shared))
    arrays = {}
    for i, levels in enumerate(chain):
        for k, lv in enumerate(levels):
            arrays.update({f"{i}.{k}.tris": lv.tris, f"{i}.{k}.uvs": lv.tri_uvs, f"{i}.{k}.src": lv.source})
    write_arrays(path, key, arrays, "LOD decimation")
    return chain


def _poly_of_tri(polys: np.ndarray) -> np.ndarray:
    """(T,) the polygon of each triangle of triangulate(polys)."""
    polys = np.asarray(polys)
    per = np.where(polys[:, 3] >= 0, 2, 1) if polys.shape[1] == 4 else np.ones(len(polys), np.int64)
    return np.repeat(np.arange(len(polys)), per)


def lod_layouts(components: Iterable[Component], rest_verts, lods: int) -> tuple[LodLayout, ...]:
    """The LodLayouts of levels 1 .. ``lods`` - 1 (``lods`` counts LOD 0; at most MAX_LODS)."""
    comps = tuple(components)
    if not 0 <= lods <= MAX_LODS:
        raise ValueError(f"lods must be in 0 .. {MAX_LODS}, got {lods}")
    if lods <= 1:
        return ()
    chain = lod_chain(comps, rest_verts)
    poly_of = [_poly_of_tri(np.asarray(c.polys)) for c in comps]
    out = []
    for k in range(lods - 1):
        levels = [chain[i][k] for i in range(len(comps))]
        used = np.unique(np.concatenate([lv.tris.ravel() for lv in levels]))
        remap = np.full(len(rest_verts), -1, np.int64)
        remap[used] = np.arange(len(used))
        lod_comps = []
        for c, lv, pof in zip(comps, levels, poly_of):
            uv_used, uv_local = np.unique(lv.tri_uvs, return_inverse=True)
            pad = np.full((len(lv.tris), 1), -1, np.int64)
            polys = np.concatenate([remap[lv.tris], pad], 1)
            poly_uvs = np.concatenate([uv_local.reshape(-1, 3), pad], 1)
            a, b = c.vertex_range
            own = used[(used >= a) & (used <= b)]
            rng = (int(remap[own[0]]), int(remap[own[-1]])) if len(own) else (0, -1)
            rest_normals = None if c.rest_normals is None else np.asarray(c.rest_normals)[own - a]
            lc = Component(c.name, c.material, np.asarray(c.poly_index)[pof[lv.source]], polys,
                           np.asarray(c.uvs)[uv_used], poly_uvs, rng, c.rigid, rest_normals)
            _read_only(lc.polys, lc.poly_uvs, lc.uvs, lc.poly_index, used)
            lod_comps.append(lc)
        lod_comps_t = tuple(lod_comps)
        out.append(LodLayout(k + 1, used, lod_comps_t, head_layout(lod_comps_t, len(used))))
    return tuple(out)
