"""The identity fit and head completion: the ICT-FaceKit's interior (sockets, gums and tongue,
teeth, eyeballs, eye layers, eyelashes) placed on any skin of the template's topology.

Method (docs/interior.md):

1. ``fit_identity``: ridge least squares of the skin's 11,248 vertices on the kit's 100
   identity modes, ``w = argmin |A w - (skin - neutral)|^2 + ridge |w|^2``, solved with one SVD
   of the 33,744 x 100 skin basis made when the model is built.
2. ``complete_head``: the interior from ``w`` through the kit's linear model. Deformable pieces
   (mouth and eye sockets, gums and tongue, lacrimal fluid, eye blend, eye occlusion,
   eyelashes) take the linear model's positions plus the fit's skin residual carried over from
   the nearby seam vertices (a Gaussian-weighted average, so they follow the given lips and
   eyelids rather than the model's). Interior vertices that sit exactly on a skin vertex in the
   kit (lash roots, lacrimal and occlusion rims: 365 of them) take that skin vertex's position.
   The 158 socket polygons that touch the skin reference the skin's own vertices, so the seam
   is shared vertices: zero gap by construction.
3. Rigid pieces (each eyeball = sclera + iris, the upper and the lower teeth) keep the kit's
   neutral shape: a rotation and a translation (Kabsch, no scale or shear) fitted to their
   linear-model positions. Their cross-covariance is linear in ``w``, so the fit costs 100 x 9
   multiply-adds per piece, not a pass over the vertices.
4. Collisions (``resolve=True``, facegen.interior.collisions): the eyeballs and the teeth move
   back just far enough that no eyelid / lip vertex is more than RESOLVE_TARGET_MM inside them.

Everything is millimetres, template axes (+y up, +z forward, +x the subject's left).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from ..core.errors import BadInputError
from ..core.head import Head
from ..io import kit
from ..meshops.geometry import checked_points, kabsch
from .collisions import resolve_collisions
from .model import KIT_VERTS, InteriorModel


def _checked_skin(skin_mm) -> np.ndarray:
    return checked_points(skin_mm, kit.SKIN_VERTS, "skin_mm", "complete heads need the ICT skin topology")


def fit_identity(model: InteriorModel, skin_mm, *, ridge: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ridge fit of a skin on the kit's identity modes.

    skin_mm: (11248, 3) mm on the template's topology. Returns (w (100,) float64, residual
    (11248, 3) float64 mm = skin - (neutral + sum_i w_i mode_i)). ``ridge`` (mm^2) defaults to
    ``model.ridge`` (RIDGE). BadInputError (key 'skin_mm') for another shape or NaN / inf.
    """
    v = _checked_skin(skin_mm)
    lam = model.ridge if ridge is None else float(ridge)
    if not lam >= 0:
        raise BadInputError("must be a number >= 0", key="ridge")
    r = (v - model.neutral[: kit.SKIN_VERTS]).ravel()
    s = model.basis_s
    w = model.basis_vt.T @ ((s / (s * s + lam)) * (model.basis_u.T @ r.astype(np.float32)))
    fitted = model.basis_u @ (s * (model.basis_vt @ w)).astype(np.float32)
    return w, (r - fitted).reshape(-1, 3)


def complete_head(model: InteriorModel, skin_mm, *, ridge: float | None = None, resolve: bool = True) -> Head:
    """The given skin with the kit's interior fitted to it (see the module docstring).

    ``resolve``: move each eyeball back along its gaze axis, and the teeth with the gums and
    tongue back along -z, just far enough that no eyelid / lip vertex is more than
    RESOLVE_TARGET_MM inside them (``Head.retreat_mm`` says how far each went).
    BadInputError (key 'skin_mm') for a skin of another topology or with NaN / inf.
    """
    skin = _checked_skin(skin_mm)
    w, residual = fit_identity(model, skin, ridge=ridge)
    verts = np.empty((KIT_VERTS, 3))
    verts[: kit.SKIN_VERTS] = skin
    # Deformable interior: linear model + residual carried over from the seam.
    lin = model.neutral[model.def_index] + (w.astype(np.float32) @ model.def_modes).reshape(-1, 3)
    verts[model.def_index] = lin + model.transfer @ residual
    # Rigid pieces: Kabsch from their neutral shape to their linear-model position.
    rigid = {}
    for g in model.rigid:
        h = g.h0 + np.tensordot(w, g.hk, 1)
        centroid = g.centroid + w @ g.dbar
        r = kabsch(h)
        verts[g.index] = g.centred @ r.T + centroid
        rigid[g.name] = (r, centroid - r @ g.centroid)
    # Twins sit on their skin vertex exactly.
    verts[model.twins] = skin[model.twin_skin]
    retreat, push = resolve_collisions(model, verts, rigid) if resolve else ({}, 0.0)
    dist = np.linalg.norm(residual, axis=1)
    return Head(verts=verts, components=model.components, weights=w, skin_residual_mm=float(dist.mean()),
                skin_residual_max_mm=float(dist.max()), rigid=rigid, retreat_mm=retreat, lip_push_mm=push)


def kit_head(model: InteriorModel, weights) -> np.ndarray:
    """(26719, 3) mm: the kit's own linear model at identity ``weights`` (100,), every vertex
    (the reference complete_head is measured against). Reads the 100 identity files again on
    first use (the model keeps only the modes it needs) and keeps them (64 MB)."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (kit.N_IDENTITIES,):
        raise BadInputError(f"has shape {w.shape}, expected ({kit.N_IDENTITIES},)", key="weights")
    return model.neutral + np.tensordot(w, _full_modes(model.folder), 1)


@functools.lru_cache(maxsize=1)
def _full_modes(folder: Path) -> np.ndarray:
    """(100, 26719, 3) mm: the kit's identity modes on every vertex."""
    neutral = kit.read_neutral(folder).verts
    return kit.identity_vertices(folder, KIT_VERTS) * kit.CM_TO_MM - neutral

