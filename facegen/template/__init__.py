"""The face template: the fixed mesh every facegen face shares.

The default template is the ICT-FaceKit skin (face, head and neck: vertices 0-11247,
polygons 0-11143) in millimetres, with template axes +y up, +z forward (nose tip has the
largest z), +x toward the subject's left. A studio can build one from its own OBJ.

Built from the kit at run time (nothing of the kit is stored in facegen), identified by a
content hash that checkpoints and datasets record.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import yaml
from scipy.spatial import cKDTree

from ..core.errors import BadInputError
from ..io import kit
from ..io.obj import PolyMesh, read_obj, triangulate
from ..io.yamlfile import read_yaml_mapping
from .parts import Parts, check_parts, load_parts

HERE = Path(__file__).parent
DEFAULT_PARTS = HERE / "parts.yaml"
LANDMARK_NAMES = HERE / "landmarks.yaml"
ICT_NAME = "ict-facekit-skin"
MIRROR_TOLERANCE_MM = 0.5


@dataclass(frozen=True, eq=False)
class Template:
    """A face template.

    name:      'ict-facekit-skin' or the studio file's stem
    verts:     (V, 3) float64 mean positions, mm (mirror-symmetrized when ``mirror`` exists)
    polys:     (F, 4) int64 polygons, -1 pads triangles (the ICT skin is all quads)
    tris:      (T, 3) int64 triangulation, each quad split along its first diagonal
    uvs:       (U, 2) float64 texture coordinates; u in [0, 1] face tile, [1, 2] head tile
    poly_uvs:  (F, 4) int64 per-corner indices into ``uvs``
    parts:     the segmentation (names in latent order, per-vertex part ids)
    mirror:    (V,) int64 left/right map (an involution), or None for an asymmetric template
    landmarks: name -> vertex index
    hash:      16 hex digits over all of the above
    """

    name: str
    verts: np.ndarray
    polys: np.ndarray
    tris: np.ndarray
    uvs: np.ndarray
    poly_uvs: np.ndarray
    parts: Parts
    mirror: np.ndarray | None
    landmarks: dict[str, int]
    hash: str = field(default="")

    @property
    def n_verts(self) -> int:
        return len(self.verts)

    @property
    def part_ids(self) -> np.ndarray:
        return self.parts.part_ids

    @functools.cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(V, V) symmetric 0/1 vertex adjacency from polygon edges."""
        return adjacency(self.polys, self.n_verts)

    def polymesh(self, verts: np.ndarray | None = None) -> PolyMesh:
        """The template's polygons and UVs around ``verts`` (default: the mean), (V, 3) mm."""
        v = self.verts if verts is None else np.asarray(verts, dtype=np.float64)
        if v.shape != self.verts.shape:
            raise BadInputError(f"vertices of shape {v.shape}, the template needs {self.verts.shape}")
        return PolyMesh(verts=v, polys=self.polys, uvs=self.uvs, poly_uvs=self.poly_uvs)

    def vertex(self, handle: int | str) -> int:
        """A vertex index from an index or a landmark name."""
        if isinstance(handle, str):
            if handle not in self.landmarks:
                raise BadInputError(f"unknown landmark '{handle}'")
            return self.landmarks[handle]
        if not 0 <= int(handle) < self.n_verts:
            raise BadInputError(f"vertex {handle} does not exist (the template has {self.n_verts})")
        return int(handle)

    def problems(self) -> list[str]:
        """Segmentation problems (connectivity, mirror symmetry); empty when sound."""
        return check_parts(self.parts, self.adjacency, self.mirror)


def adjacency(polys: np.ndarray, n_verts: int) -> sp.csr_matrix:
    polys = np.asarray(polys)
    nxt = np.where(np.roll(polys, -1, axis=1) >= 0, np.roll(polys, -1, axis=1), polys[:, :1])
    edges = np.stack([polys.ravel(), nxt.ravel()], 1)
    edges = edges[(edges >= 0).all(1) & (edges[:, 0] != edges[:, 1])]
    a = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_verts, n_verts))
    a = ((a + a.T) > 0).astype(np.float64)
    return a.tocsr()


def mirror_map(verts: np.ndarray, tolerance: float = MIRROR_TOLERANCE_MM) -> tuple[np.ndarray | None, float]:
    """Map each vertex to its reflection in x = 0, if the mesh is symmetric.

    Returns (mirror (V,) int64 or None, largest reflection distance in mm). None when the
    nearest-neighbour map is not an involution within ``tolerance``.
    """
    reflected = verts * np.array([-1.0, 1.0, 1.0])
    dist, mirror = cKDTree(verts).query(reflected)
    worst = float(dist.max())
    if worst > tolerance or not np.array_equal(mirror[mirror], np.arange(len(verts))):
        return None, worst
    return mirror.astype(np.int64), worst


def symmetrize(verts: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Average each vertex with its mirror's reflection, so the mesh is exactly symmetric."""
    return 0.5 * (verts + verts[mirror] * np.array([-1.0, 1.0, 1.0]))


def content_hash(verts, polys, uvs, poly_uvs, parts: Parts, mirror, landmarks) -> str:
    """What the mesh is, not what it is called: a renamed copy keeps its hash."""
    h = hashlib.sha256()
    # Positions at 0.1 micrometre so the hash does not depend on the last float bit.
    h.update(np.round(np.asarray(verts, dtype=np.float64), 4).astype("<f8").tobytes())
    for arr in (polys, poly_uvs, parts.part_ids):
        h.update(np.asarray(arr, dtype="<i8").tobytes())
    h.update(np.round(np.asarray(uvs, dtype=np.float64), 6).astype("<f8").tobytes())
    h.update(json.dumps([list(parts.names), list(parts.paired)]).encode())
    h.update(b"none" if mirror is None else np.asarray(mirror, dtype="<i8").tobytes())
    h.update(json.dumps(sorted(landmarks.items())).encode())
    return h.hexdigest()[:16]


def _assemble(name, verts, polys, uvs, poly_uvs, parts, landmarks) -> Template:
    mirror, _ = mirror_map(verts)
    if mirror is not None:
        verts = symmetrize(verts, mirror)
    digest = content_hash(verts, polys, uvs, poly_uvs, parts, mirror, landmarks)
    return Template(
        name=name,
        verts=verts,
        polys=polys,
        tris=triangulate(polys),
        uvs=uvs,
        poly_uvs=poly_uvs,
        parts=parts,
        mirror=mirror,
        landmarks=landmarks,
        hash=digest,
    )


def multipie_names() -> list[str]:
    names = yaml.safe_load(LANDMARK_NAMES.read_text())["multipie68"]
    assert len(names) == 68 and len(set(names)) == 68
    return names


def ict_skin_mesh(folder: Path) -> PolyMesh:
    """The kit's neutral skin (vertices 0-11247, polygons 0-11143), mm."""
    full = kit.read_neutral(folder)
    if full.uvs is None or full.poly_uvs is None:
        raise BadInputError("the kit's neutral mesh has no UVs", path=folder)
    polys = full.polys[: kit.SKIN_POLYS]
    if polys.max() >= kit.SKIN_VERTS:
        raise BadInputError("skin polygons reach beyond vertex 11247: not the ICT-FaceKit topology", path=folder)
    poly_uvs = full.poly_uvs[: kit.SKIN_POLYS]
    used = np.unique(poly_uvs)
    remap = np.full(len(full.uvs), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return PolyMesh(verts=full.verts[: kit.SKIN_VERTS], polys=polys, uvs=full.uvs[used], poly_uvs=remap[poly_uvs])


@functools.lru_cache(maxsize=4)
def _ict_template(folder: Path, parts_path: Path) -> Template:
    mesh = ict_skin_mesh(folder)
    parts = load_parts(parts_path, kit.SKIN_VERTS)
    lm_verts = kit.read_vertex_indices(folder)["idx_to_landmark_verts"]
    landmarks = dict(zip(multipie_names(), (int(v) for v in lm_verts)))
    return _assemble(ICT_NAME, mesh.verts, mesh.polys, mesh.uvs, mesh.poly_uvs, parts, landmarks)


def load_template(
    src: str | os.PathLike | None = None,
    *,
    mesh: str | os.PathLike | None = None,
    parts: str | os.PathLike | None = None,
    landmarks: str | os.PathLike | None = None,
    units: str = "mm",
) -> Template:
    """The ICT template (from ``src``, see ``facegen.io.kit.find_kit``) or a studio template.

    A studio template is an OBJ (``mesh``, with UVs) plus a parts file and an optional
    landmarks file (YAML ``name: vertex``); ``units`` says the OBJ's unit (mm, cm or m).
    """
    if mesh is None:
        return _ict_template(kit.find_kit(src), Path(parts or DEFAULT_PARTS).resolve())
    return _studio_template(Path(mesh).resolve(), Path(parts).resolve() if parts else None,
                            Path(landmarks).resolve() if landmarks else None, units)


_UNIT_SCALE = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@functools.lru_cache(maxsize=4)
def _studio_template(mesh_path: Path, parts_path: Path | None, landmarks_path: Path | None, units: str) -> Template:
    if units not in _UNIT_SCALE:
        raise BadInputError(f"unknown unit '{units}', expected mm, cm or m", key="units")
    if parts_path is None:
        raise BadInputError("a studio template needs a parts file (--parts)", path=mesh_path)
    mesh = read_obj(mesh_path)
    if mesh.uvs is None:
        raise BadInputError("the template needs texture coordinates on every polygon", path=mesh_path)
    part_set = load_parts(parts_path, len(mesh.verts))
    marks: dict[str, int] = {}
    if landmarks_path is not None:
        doc = read_yaml_mapping(landmarks_path, "landmarks file")
        for key, value in doc.items():
            if not isinstance(value, int) or not 0 <= value < len(mesh.verts):
                raise BadInputError(f"expected a vertex index below {len(mesh.verts)}", path=landmarks_path, key=str(key))
            marks[str(key)] = value
    verts = mesh.verts * _UNIT_SCALE[units]
    return _assemble(mesh_path.stem, verts, mesh.polys, mesh.uvs, mesh.poly_uvs, part_set, marks)




def poly_parts(template: Template) -> np.ndarray:
    """(F,) part id of each polygon: the part most of its corners are in (lowest id on a tie)."""
    ids = np.where(template.polys >= 0, template.part_ids[template.polys], -1)
    counts = np.stack([(ids == k).sum(1) for k in range(len(template.parts.names))], 1)
    return counts.argmax(1)


def summary(template: Template) -> dict:
    """A JSON-friendly description: sizes, UV tiles, parts, landmarks, symmetry, hash."""
    pp = poly_parts(template)
    n_corners = (template.polys >= 0).sum(1)
    tiles = sorted({int(np.floor(u)) for u in template.uvs[:, 0]})
    return {
        "name": template.name,
        "hash": template.hash,
        "vertices": template.n_verts,
        "polygons": int(len(template.polys)),
        "quads": int((n_corners == 4).sum()),
        "triangles": int((n_corners == 3).sum()),
        "triangulated": int(len(template.tris)),
        "uv_tiles": [1001 + t for t in tiles],
        "units": "mm",
        "axes": "+y up, +z forward, +x subject's left",
        "bounds_mm": np.round(np.stack([template.verts.min(0), template.verts.max(0)]), 1).tolist(),
        "symmetric": template.mirror is not None,
        "midplane_vertices": int((template.mirror == np.arange(template.n_verts)).sum()) if template.mirror is not None else 0,
        "parts": [
            {"name": n, "paired": template.parts.paired[k], "vertices": int((template.part_ids == k).sum()),
             "polygons": int((pp == k).sum())}
            for k, n in enumerate(template.parts.names)
        ],
        "landmarks": [
            {"name": n, "vertex": v, "part": template.parts.names[template.part_ids[v]]}
            for n, v in template.landmarks.items()
        ],
    }


__all__ = ["Template", "load_template", "mirror_map", "adjacency", "summary", "poly_parts", "ICT_NAME"]
