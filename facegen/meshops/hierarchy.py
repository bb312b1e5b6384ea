"""The mesh hierarchy a part VAE runs on: levels, Laplacians, down and up matrices.

Built once from a template and cached on disk under a content key, as a ``.npz`` of plain
arrays (no pickles). The same inputs always give bit-identical matrices.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from ..core.errors import BadInputError
from ..io.npzcache import cache_dir, read_arrays, write_arrays
from .laplacian import adjacency_from_tris, scaled_laplacian
from .sampling import coarse_size, decimate, down_matrix, submesh, up_matrix

# Bump when anything changes the built matrices: old cache files then stop matching.
HIERARCHY_VERSION = 1
DEFAULT_FACTORS = (2, 2)
WHOLE = "whole"  # the scope name of the whole template (parts use their own names)


class PartVertices(Protocol):
    """What a hierarchy needs of a segmentation (facegen.template.parts.Parts)."""

    @property
    def names(self) -> Sequence[str]: ...

    def vertices(self, name: str) -> np.ndarray: ...


class MeshTemplate(Protocol):
    """What a hierarchy needs of a template (facegen.template.Template, or a test's stand-in):
    meshops sits below the template stage, so it names the attributes, not the class."""

    @property
    def verts(self) -> np.ndarray: ...

    @property
    def tris(self) -> np.ndarray: ...

    @property
    def adjacency(self) -> Any: ...  # scipy.sparse matrix, (V, V)

    @property
    def hash(self) -> str: ...

    @property
    def parts(self) -> PartVertices: ...


@dataclass(frozen=True, eq=False)
class Level:
    """One resolution of the mesh.

    verts:      (n, 3) float64 mm, original template positions of this level's vertices
    tris:       (t, 3) int64 triangles
    laplacian:  (n, n) float64 CSR scaled Laplacian ``2 L / lambda_max - I`` (int32 indices),
                exactly symmetric, spectrum in [-1, 1]
    lambda_max: the largest eigenvalue of L used for the scaling
    """

    verts: np.ndarray
    tris: np.ndarray
    laplacian: sp.csr_matrix
    lambda_max: float

    @property
    def n_verts(self) -> int:
        return len(self.verts)


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """A mesh and its coarser versions, level 0 finest.

    levels:     L + 1 levels for L factors
    down:       down[l] (n_{l+1}, n_l) float64 CSR, each row selects one vertex (a single 1)
    up:         up[l] (n_l, n_{l+1}) float64 CSR barycentric weights, rows >= 0 summing to 1
    factors:    the down-sampling factor of each step; n_{l+1} = ceil(n_l / factors[l])
    vertex_ids: (n_0,) int64 index of each level-0 vertex in the mesh it was cut from
                (arange for a whole mesh, the part's vertices for a part)
    """

    levels: list[Level]
    down: list[sp.csr_matrix]
    up: list[sp.csr_matrix]
    factors: tuple[float, ...]
    vertex_ids: np.ndarray

    @property
    def sizes(self) -> tuple[int, ...]:
        """Vertex count of each level, finest first."""
        return tuple(level.n_verts for level in self.levels)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain named arrays (for ``np.savez``); ``from_arrays`` inverts it exactly."""
        out: dict[str, np.ndarray] = {
            "factors": np.asarray(self.factors, dtype=np.float64),
            "vertex_ids": np.asarray(self.vertex_ids, dtype=np.int64),
        }
        for i, level in enumerate(self.levels):
            out[f"level{i}.verts"] = level.verts
            out[f"level{i}.tris"] = level.tris
            out[f"level{i}.lambda_max"] = np.asarray(level.lambda_max, dtype=np.float64)
            _put_csr(out, f"level{i}.laplacian", level.laplacian)
        for i, (d, u) in enumerate(zip(self.down, self.up)):
            _put_csr(out, f"down{i}", d)
            _put_csr(out, f"up{i}", u)
        return out

    @classmethod
    def from_arrays(cls, arrays) -> Hierarchy:
        factors = tuple(float(f) for f in np.asarray(arrays["factors"]))
        levels = [
            Level(verts=np.asarray(arrays[f"level{i}.verts"]), tris=np.asarray(arrays[f"level{i}.tris"]),
                  laplacian=_get_csr(arrays, f"level{i}.laplacian"),
                  lambda_max=float(arrays[f"level{i}.lambda_max"]))
            for i in range(len(factors) + 1)
        ]
        down = [_get_csr(arrays, f"down{i}") for i in range(len(factors))]
        up = [_get_csr(arrays, f"up{i}") for i in range(len(factors))]
        return cls(levels=levels, down=down, up=up, factors=factors, vertex_ids=np.asarray(arrays["vertex_ids"]))


def build_hierarchy(verts: np.ndarray, tris: np.ndarray, factors: Sequence[float] = DEFAULT_FACTORS, *,
                    adjacency: sp.spmatrix | None = None, vertex_ids: np.ndarray | None = None) -> Hierarchy:
    """Decimate (verts (V, 3) mm, tris (T, 3)) by each factor in turn.

    adjacency:  optional (V, V) graph for the level-0 Laplacian (the template passes its quad
                edges, which are mirror symmetric where a triangulation's diagonals are not);
                default, and at every coarser level, the triangle edges
    vertex_ids: optional (V,) int64 recorded in the result (default arange(V))

    Level l + 1 has ceil(n_l / factor) vertices at their original positions.
    """
    verts = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int64)
    factors = _check_factors(factors)
    if verts.ndim != 2 or verts.shape[1] != 3 or not np.isfinite(verts).all():
        raise BadInputError(f"vertices must be a finite (V, 3) array, got shape {verts.shape}")
    if tris.ndim != 2 or tris.shape[1] != 3 or (tris.size and (tris.min() < 0 or tris.max() >= len(verts))):
        raise BadInputError(f"triangles must be (T, 3) indices below {len(verts)}")
    if adjacency is not None and adjacency.shape != (len(verts), len(verts)):
        raise BadInputError(f"adjacency of shape {adjacency.shape} for {len(verts)} vertices")
    ids = np.arange(len(verts)) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)

    graph = adjacency_from_tris(tris, len(verts)) if adjacency is None else adjacency
    laplacian, lam = scaled_laplacian(graph)
    levels = [Level(verts=verts, tris=tris, laplacian=laplacian, lambda_max=lam)]
    down, up = [], []
    for factor in factors:
        fine = levels[-1]
        n_target = coarse_size(fine.n_verts, factor)
        if n_target < 3:
            raise BadInputError(f"a level of {fine.n_verts} vertices cannot be down-sampled by {factor}", key="factors")
        dec = decimate(fine.verts, fine.tris, n_target)
        coarse_verts = fine.verts[dec.kept]
        laplacian, lam = scaled_laplacian(adjacency_from_tris(dec.tris, len(coarse_verts)))
        levels.append(Level(verts=coarse_verts, tris=dec.tris, laplacian=laplacian, lambda_max=lam))
        down.append(down_matrix(dec.kept, fine.n_verts))
        up.append(up_matrix(fine.verts, coarse_verts, dec.tris, dec.owner, dec.kept))
    return Hierarchy(levels=levels, down=down, up=up, factors=factors, vertex_ids=ids)


def cache_key(template_hash: str, factors: Sequence[float] = DEFAULT_FACTORS, scope: str = WHOLE) -> str:
    """sha256 hex over (template hash, factors, HIERARCHY_VERSION, scope: 'whole' or a part name)."""
    doc = {"template": template_hash, "factors": [float(f) for f in _check_factors(factors)],
           "version": HIERARCHY_VERSION, "scope": scope}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def cache_path(key: str, folder: str | os.PathLike | None = None) -> Path:
    return Path(folder if folder is not None else cache_dir()) / "hierarchy" / f"{key[:32]}.npz"


def hierarchy_for_template(template: MeshTemplate, factors: Sequence[float] = DEFAULT_FACTORS, *, part: str | None = None,
                           cache: str | os.PathLike | None = None) -> Hierarchy:
    """The hierarchy of a template (``facegen.template.Template``) or of one of its parts.

    Level 0 of the whole template is the template itself with its quad-edge graph; a part's
    level 0 is ``submesh(template.verts, template.tris, part vertices)`` with the quad edges
    inside the part, and ``vertex_ids`` holds the part's template vertices.

    Cached as ``<cache>/hierarchy/<key>.npz`` (default folder ``cache_dir()``), ``key`` from
    ``cache_key(template.hash, factors, part or 'whole')``; reused when present and intact,
    written atomically otherwise. An unwritable cache only warns.
    """
    scope = WHOLE if part is None else part
    key = cache_key(template.hash, factors, scope)
    path = cache_path(key, cache)
    n_expected = len(template.verts) if part is None else len(template.parts.vertices(part))
    cached = _read_cache(path, key)
    if cached is not None and cached.sizes[0] == n_expected:
        return cached
    if part is None:
        built = build_hierarchy(template.verts, template.tris, factors, adjacency=template.adjacency)
    else:
        ids = template.parts.vertices(part)
        sub = submesh(template.verts, template.tris, ids)
        graph = template.adjacency[sub.vertex_ids][:, sub.vertex_ids]
        built = build_hierarchy(sub.verts, sub.tris, factors, adjacency=graph, vertex_ids=sub.vertex_ids)
    write_arrays(path, key, built.to_arrays(), "mesh hierarchy")
    return built


def part_hierarchies(template: MeshTemplate, factors: Sequence[float] = DEFAULT_FACTORS, *,
                     cache: str | os.PathLike | None = None) -> dict[str, Hierarchy]:
    """Part name -> its hierarchy, for every part of the template, in latent order."""
    return {name: hierarchy_for_template(template, factors, part=name, cache=cache) for name in template.parts.names}


def _check_factors(factors: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(f) for f in factors)
    except (TypeError, ValueError):
        raise BadInputError(f"factors must be a list of numbers, got {factors!r}", key="factors") from None
    if any(not np.isfinite(f) or f <= 1.0 for f in out):
        raise BadInputError(f"each down-sampling factor must be greater than 1, got {list(out)}", key="factors")
    return out


def _put_csr(out: dict, name: str, matrix: sp.csr_matrix) -> None:
    out[f"{name}.data"] = matrix.data
    out[f"{name}.indices"] = matrix.indices
    out[f"{name}.indptr"] = matrix.indptr
    out[f"{name}.shape"] = np.asarray(matrix.shape, dtype=np.int64)


def _get_csr(arrays, name: str) -> sp.csr_matrix:
    shape = tuple(int(s) for s in np.asarray(arrays[f"{name}.shape"]))
    return sp.csr_matrix((np.asarray(arrays[f"{name}.data"]), np.asarray(arrays[f"{name}.indices"]),
                          np.asarray(arrays[f"{name}.indptr"])), shape=shape)


def _read_cache(path: Path, key: str) -> Hierarchy | None:
    arrays = read_arrays(path, key)
    try:
        return None if arrays is None else Hierarchy.from_arrays(arrays)
    except (KeyError, ValueError):
        return None  # from another layout: rebuild and overwrite
