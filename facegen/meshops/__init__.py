"""Mesh operations for the graph VAE: Laplacians, the CoMA-style sampling hierarchy, geometry.

Data flow: ``hierarchy_for_template(template)`` -> ``Hierarchy`` (levels with triangles and
scaled Laplacians, down and up matrices) -> ``facegen.shape.chebconv`` turns them into buffers.
"""

from .hierarchy import (
    DEFAULT_FACTORS,
    HIERARCHY_VERSION,
    Hierarchy,
    Level,
    build_hierarchy,
    cache_dir,
    cache_key,
    hierarchy_for_template,
    part_hierarchies,
)
from .laplacian import adjacency_from_tris, edges_from_tris, normalized_laplacian, scaled_laplacian
from .sampling import Decimation, SubMesh, decimate, down_matrix, submesh, up_matrix

__all__ = [
    "DEFAULT_FACTORS",
    "HIERARCHY_VERSION",
    "Decimation",
    "Hierarchy",
    "Level",
    "SubMesh",
    "adjacency_from_tris",
    "build_hierarchy",
    "cache_dir",
    "cache_key",
    "decimate",
    "down_matrix",
    "edges_from_tris",
    "hierarchy_for_template",
    "normalized_laplacian",
    "part_hierarchies",
    "scaled_laplacian",
    "submesh",
    "up_matrix",
]
