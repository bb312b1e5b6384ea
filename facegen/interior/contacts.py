"""Where the skin meets the rigid pieces: the rim vertices around each opening, the closed
bodies of each eyeball and set of teeth, and the exact test of how deep points lie inside them
(generalized winding number > 0.5, depth the exact distance to the body's surface).

Shared by collision resolution (facegen.interior.collisions) and its measurement
(facegen.interior.penetration). Per-model results are kept by lru_cache on the model object.
"""

from __future__ import annotations

import functools

import numpy as np
import scipy.sparse as sp

from ..io import kit
from ..meshops.queries import closest_points, winding_numbers
from .model import IRIS_POLYS, KIT_VERTS, InteriorModel


@functools.lru_cache(maxsize=4)
def skin_adjacency(model: InteriorModel) -> sp.csr_matrix:
    """(11248, 11248) 0/1 adjacency of the skin's polygon edges: the rings around the openings."""
    from ..template import adjacency

    return adjacency(model.components[0].polys, kit.SKIN_VERTS)


@functools.lru_cache(maxsize=4)
def rim_vertices(model: InteriorModel, rings: int) -> dict:
    """Skin vertices within ``rings`` polygon rings of each opening's seam:
    {'eyelids_left', 'eyelids_right', 'lips'} -> (n,) int64."""
    skin_n = kit.SKIN_VERTS
    adj = skin_adjacency(model)
    out = {}
    for name, comps in (("eyelids_left", ("eye_socket_left",)), ("eyelids_right", ("eye_socket_right",)),
                        ("lips", ("mouth_socket",))):
        polys = np.concatenate([model.component(c).polys for c in comps])
        mask = np.zeros(skin_n, bool)
        used = polys[(polys >= 0) & (polys < skin_n)]
        mask[used] = True
        for _ in range(rings):
            mask |= adj @ mask > 0
        out[name] = np.nonzero(mask)[0]
    return out


@functools.lru_cache(maxsize=4)
def bodies(model: InteriorModel, name: str) -> tuple[np.ndarray, ...]:
    """Triangles (T, 3) of each closed body of a rigid piece: an eyeball's sclera (its outer
    shell; the iris lies inside it), each tooth of a set (16 closed teeth)."""
    from scipy.sparse.csgraph import connected_components

    from ..io.obj import triangulate

    comp = model.component(name)
    polys = comp.polys
    if name in IRIS_POLYS:
        polys = polys[comp.poly_index < IRIS_POLYS[name][0]]
    tris = triangulate(polys)
    n = KIT_VERTS
    edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]]])
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    body = label[tris[:, 0]]
    return tuple(tris[body == k] for k in np.unique(body))


def depths_inside(model: InteriorModel, v: np.ndarray, pts: np.ndarray, pieces) -> tuple[np.ndarray, np.ndarray]:
    """For points (n, 3) and the closed bodies of ``pieces`` in the head ``v``: (depth (n,), 0
    outside; exit (n, 3), the nearest surface point of the body each point is deepest in)."""
    depth = np.zeros(len(pts))
    exit_ = pts.copy()
    for piece in pieces:
        for tri_idx in bodies(model, piece):
            tris = v[tri_idx]
            flat = tris.reshape(-1, 3)
            cand = np.nonzero(((pts >= flat.min(0)) & (pts <= flat.max(0))).all(1))[0]
            if not len(cand):
                continue
            inside = cand[winding_numbers(pts[cand], tris) > 0.5]
            if len(inside):
                near = closest_points(pts[inside], tris)
                d = np.linalg.norm(near - pts[inside], axis=1)
                deeper = d > depth[inside]
                depth[inside[deeper]] = d[deeper]
                exit_[inside[deeper]] = near[deeper]
    return depth, exit_
