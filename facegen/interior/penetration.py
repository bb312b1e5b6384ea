"""How deep the eyelids lie inside the eyeballs and the lips inside the teeth: the exact
measurement of collisions (the numbers of docs/interior.md (c), and the tests' check that
collision resolution worked).
"""

from __future__ import annotations

import functools

import numpy as np

from .contacts import depths_inside, rim_vertices
from .model import InteriorModel

# (pair, rim, the pieces its vertices are tested against)
_PAIRS = (("eyelids_left", "eyelids_left", ("eyeball_left",)),
          ("eyelids_right", "eyelids_right", ("eyeball_right",)),
          ("lips_teeth", "lips", ("teeth_upper", "teeth_lower")))


def penetration_depths(model: InteriorModel, verts, *, rings: int = 3) -> dict:
    """Per rim vertex, how deep it is inside the pieces it faces (0 outside), mm; exact.

    Rim vertices: skin vertices within ``rings`` polygon rings of the eye / mouth seam
    (``eyelids_left``, ``eyelids_right``, ``lips``). Pieces: each eyeball's sclera and every
    tooth, all closed meshes. Inside: generalized winding number > 0.5; depth: the exact
    distance to that body's surface. Returns {pair: (vertex indices (n,), depth (n,))} for
    eyelids_left, eyelids_right (in their eyeball) and lips_teeth (in any tooth).
    """
    v = np.asarray(verts, dtype=np.float64)
    rim = rim_vertices(model, rings)
    out = {}
    for key, rim_name, pieces in _PAIRS:
        idx = rim[rim_name]
        out[key] = (idx, depths_inside(model, v, v[idx], pieces)[0])
    return out


def penetrations(model: InteriorModel, head, *, rings: int = 3) -> dict:
    """Worst penetration of each pair (see :func:`penetration_depths`), mm: {pair: depth} and
    {pair + '_excess': the largest depth beyond the same vertex's depth in the kit's neutral}
    (the kit's own neutral has its eyelid margins 0.59 mm inside the sclera)."""
    verts = head.verts if hasattr(head, "verts") else head
    base = _neutral_depths(model, rings)
    out = {}
    for key, (_idx, depth) in penetration_depths(model, verts, rings=rings).items():
        out[key] = float(depth.max(initial=0.0))
        out[key + "_excess"] = float(np.maximum(depth - base[key], 0.0).max(initial=0.0))
    return out


@functools.lru_cache(maxsize=4)
def _neutral_depths(model: InteriorModel, rings: int) -> dict:
    """{pair: depth per rim vertex} of the kit's own neutral, the baseline of the excess."""
    return {k: d for k, (_, d) in penetration_depths(model, model.neutral, rings=rings).items()}
