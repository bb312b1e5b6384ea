"""Complete heads: the ICT-FaceKit's interior (sockets, gums and tongue, teeth, eyeballs, eye
layers, eyelashes) placed on any skin of the template's topology.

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
4. Collisions (``resolve=True``): each eyeball moves back along its gaze axis, and the teeth
   with the gums and tongue move in the mid-sagittal plane (never forward), just far enough that
   no eyelid / lip vertex is more than RESOLVE_TARGET_MM inside them (the kit's own neutral has
   its lid margins 0.59 mm inside the sclera; decoded faces up to 2.7 mm).

Everything is millimetres, template axes (+y up, +z forward, +x the subject's left).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..core.errors import BadInputError
from ..core.head import Component, Head
from ..io import kit
from ..meshops.geometry import kabsch

KIT_VERTS = 26719
KIT_POLYS = 26384
INTERIOR_VERTS = KIT_VERTS - kit.SKIN_VERTS  # 15,471
# Ridge weight (mm^2) of fit_identity. Measured on 200 decoded faces (docs/interior.md): the error
# of predicting the held-out rings around the lips and eyelids from a fit on the rest of the skin
# is flat up to 10 (0.571 -> 0.574 mm) and grows beyond (0.618 at 100, 0.873 at 1000); 1.0 keeps
# the fit practically unregularized on skins the model can express while bounding w on odd ones.
RIDGE = 1.0
# An interior vertex within this distance of a skin vertex in the kit's neutral is that skin
# vertex (measured: 365 interior vertices lie under 1e-4 mm, none between 1e-3 and 1e-2 mm).
TWIN_MM = 1e-3
# Residual carry-over: Gaussian weights exp(-(d / sigma)^2) from the seam and twin skin vertices,
# cut at 3 sigma; per-component sigma (mm) below, None = the linear model only.
CUTOFF_SIGMAS = 3.0
# Collision resolution (complete_head(resolve=True)): an eyeball retreats along its gaze axis, the
# teeth with the gums and tongue retreat backwards (-z of the upper teeth), until no eyelid / lip
# vertex is deeper than this inside (the kit's own neutral has its lid margins 0.59 mm inside).
RESOLVE_TARGET_MM = 0.25
MAX_RETREAT_MM = 4.0
PUSH_PASSES = 6
LIP_CLEARANCE_MM = 0.1  # where lips are pushed out of a tooth, they end this far outside it
RESOLVE_ITERATIONS = 12
# The lip push's exact inside test looks only at lip vertices whose shell depth is above
# RESOLVE_TARGET_MM - LIP_SCREEN_MM: over 200 decoded heads the shell depth was at most 0.023 mm
# below the exact depth of a vertex inside a tooth, so the rest cannot be deeper than the target.
LIP_SCREEN_MM = 0.25
SHELL_SPACING_MM = 0.2  # surface sampling of the rigid pieces for the fast depth test
BOUND_SLACK_MM = 0.1  # how much more than the piece's own move a sampled depth may change by


@dataclass(frozen=True)
class _Spec:
    name: str
    verts: tuple[int, int]  # own vertices, inclusive (the kit's README table)
    polys: tuple[int, int]  # polygons, inclusive
    material: str
    rigid: bool = False
    sigma_mm: float | None = None  # residual carry-over radius; None: no carry-over


# The kit's sub-meshes (README "Face Model Topology"), as facegen's components.
SPECS: tuple[_Spec, ...] = (
    _Spec("skin", (0, 11247), (0, 11143), "skin"),
    _Spec("mouth_socket", (11248, 13293), (11144, 13225), "sockets", sigma_mm=4.0),
    _Spec("eye_socket_left", (13294, 13677), (13226, 13629), "sockets", sigma_mm=4.0),
    _Spec("eye_socket_right", (13678, 14061), (13630, 14033), "sockets", sigma_mm=4.0),
    _Spec("gums_tongue", (14062, 17038), (14034, 17005), "teeth_gums"),
    _Spec("teeth_upper", (17039, 19246), (17006, 19249), "teeth_gums", rigid=True),
    _Spec("teeth_lower", (19247, 21450), (19250, 21495), "teeth_gums", rigid=True),
    _Spec("eyeball_left", (21451, 23020), (21496, 23093), "eyes", rigid=True),
    _Spec("eyeball_right", (23021, 24590), (23094, 24691), "eyes", rigid=True),
    _Spec("lacrimal_fluid_left", (24591, 24794), (24692, 24854), "lacrimal_fluid", sigma_mm=6.0),
    _Spec("lacrimal_fluid_right", (24795, 24998), (24855, 25017), "lacrimal_fluid", sigma_mm=6.0),
    _Spec("eye_blend_left", (24999, 25022), (25018, 25032), "eye_blend", sigma_mm=6.0),
    _Spec("eye_blend_right", (25023, 25046), (25033, 25047), "eye_blend", sigma_mm=6.0),
    _Spec("eye_occlusion_left", (25047, 25198), (25048, 25175), "eye_occlusion", sigma_mm=6.0),
    _Spec("eye_occlusion_right", (25199, 25350), (25176, 25303), "eye_occlusion", sigma_mm=6.0),
    _Spec("eyelashes_left", (25351, 26034), (25304, 25843), "eyelashes", sigma_mm=6.0),
    _Spec("eyelashes_right", (26035, 26718), (25844, 26383), "eyelashes", sigma_mm=6.0),
)
# Sclera / iris split of each eyeball (polygons, inclusive): the iris takes the right half of the
# eyes image, the sclera the left (both use the kit's tile 1001).
IRIS_POLYS = {"eyeball_left": (22296, 23093), "eyeball_right": (23894, 24691)}
TEETH_SPLIT_POLY = 17006  # gums and tongue (tile 1003) before, teeth (tile 1004) from here


def material_uv(material: str, uv: np.ndarray, iris: np.ndarray | None = None) -> np.ndarray:
    """Kit UDIM coordinates (N, 2) -> the material image's coordinates (origin bottom-left).

    skin: (u / 2, v) (the albedo atlas, tiles 1001 | 1002); sockets: tile 1002, (u - 1, v);
    teeth_gums: tiles 1003 | 1004 side by side, ((u - 2) / 2, v); eyes: sclera (tile 1001) in the
    left half, iris (the same tile, ``iris`` True) in the right, (u / 2 [+ 0.5], v);
    eye_occlusion, eyelashes, eye_blend, lacrimal_fluid: their own tile, (u - floor(u), v).
    """
    uv = np.asarray(uv, dtype=np.float64)
    u, v = uv[:, 0], uv[:, 1]
    if material == "skin":
        u2 = u * 0.5
    elif material == "sockets":
        u2 = u - 1.0
    elif material == "teeth_gums":
        u2 = (u - 2.0) * 0.5
    elif material == "eyes":
        u2 = u * 0.5 + (0.0 if iris is None else np.where(iris, 0.5, 0.0))
    else:
        u2 = u - np.floor(np.min(u))
    return np.stack([u2, v], 1)


@dataclass(frozen=True, eq=False)
class _Rigid:
    name: str
    index: np.ndarray  # (n,) vertex indices
    centred: np.ndarray  # (n, 3) neutral minus its centroid
    centroid: np.ndarray  # (3,)
    h0: np.ndarray  # (3, 3) sum centred^T centred
    hk: np.ndarray  # (100, 3, 3) sum centred^T mode_k
    dbar: np.ndarray  # (100, 3) mean of mode_k


@dataclass(frozen=True, eq=False)
class InteriorModel:
    """Everything complete_head needs, built once per kit folder (:func:`load_interior_model`).

    neutral:      (26719, 3) float64 the kit's neutral, mm
    components:   the 17 components (SPECS order), skin first
    ridge:        fit_identity's ridge weight, mm^2
    seam_polys:   (158,) kit polygons outside the skin that use skin vertices
    seam_verts:   (158,) the skin vertices they use
    twins:        (365,) interior vertices that coincide with a skin vertex in the kit
    twin_skin:    (365,) that skin vertex
    eye_centres:  {'left'|'right': (3,)} eyeball rotation centres (sphere fit), neutral, mm
    eye_axes:     {'left'|'right': (3,)} unit gaze axes (centre -> iris centre), neutral
    """

    folder: Path
    neutral: np.ndarray
    components: tuple[Component, ...]
    ridge: float
    seam_polys: np.ndarray
    seam_verts: np.ndarray
    twins: np.ndarray
    twin_skin: np.ndarray
    eye_centres: dict
    eye_axes: dict
    # the fit: SVD of the skin basis (33744, 100) = U diag(s) Vt
    basis_u: np.ndarray = field(repr=False)  # float32
    basis_s: np.ndarray = field(repr=False)
    basis_vt: np.ndarray = field(repr=False)
    # deformable interior vertices: linear modes and residual carry-over
    def_index: np.ndarray = field(repr=False)
    def_modes: np.ndarray = field(repr=False)  # (100, n_def * 3) float32
    transfer: sp.csr_matrix = field(repr=False)  # (n_def, 11248)
    rigid: tuple[_Rigid, ...] = field(repr=False)

    def component(self, name: str) -> Component:
        for c in self.components:
            if c.name == name:
                return c
        raise BadInputError(f"unknown component '{name}', expected one of {[c.name for c in self.components]}")

    @property
    def materials(self) -> tuple[str, ...]:
        """Material names in first-use order."""
        return tuple(dict.fromkeys(c.material for c in self.components))


# --------------------------------------------------------------------------- building


def load_interior_model(src: str | os.PathLike | None = None) -> InteriorModel:
    """The interior model of the kit found as facegen.io.kit.find_kit(src) finds it (cached)."""
    return _interior_model(kit.find_kit(src))


@functools.lru_cache(maxsize=2)
def _interior_model(folder: Path) -> InteriorModel:
    from ..core.blas import one_thread

    # One BLAS thread: the SVD's last bits depend on the thread count, and the float32 basis
    # would carry them into every head (assets must not depend on the worker).
    with one_thread():
        return _build_interior_model(folder)


def _build_interior_model(folder: Path) -> InteriorModel:
    mesh = kit.read_neutral(folder)
    neutral = np.asarray(mesh.verts, dtype=np.float64)
    if len(neutral) != KIT_VERTS or len(mesh.polys) != KIT_POLYS or mesh.uvs is None:
        raise BadInputError(
            f"the kit's neutral has {len(neutral)} vertices and {len(mesh.polys)} polygons"
            f"{'' if mesh.uvs is not None else ' and no UVs'}; complete heads need the full ICT-FaceKit "
            f"({KIT_VERTS} and {KIT_POLYS})",
            path=folder / "generic_neutral_mesh.obj",
        )
    polys, poly_uvs, uvs = mesh.polys, mesh.poly_uvs, mesh.uvs

    # Identity modes over all vertices (mm), read once.
    modes = kit.identity_vertices(folder, KIT_VERTS) * kit.CM_TO_MM - neutral

    components = _components(polys, poly_uvs, uvs, folder, neutral)
    skin_n = kit.SKIN_VERTS

    # Seam: polygons outside the skin that use skin vertices.
    outside = np.arange(kit.SKIN_POLYS, KIT_POLYS)
    touches = ((polys[outside] >= 0) & (polys[outside] < skin_n)).any(1)
    seam_polys = outside[touches]
    sp_ = polys[seam_polys]
    seam_verts = np.unique(sp_[(sp_ >= 0) & (sp_ < skin_n)])

    # Twins: interior vertices on top of a skin vertex.
    skin_tree = cKDTree(neutral[:skin_n])
    dist, nearest = skin_tree.query(neutral[skin_n:])
    twins = np.nonzero(dist < TWIN_MM)[0] + skin_n
    in_rigid = np.zeros(KIT_VERTS, bool)
    for spec in SPECS:
        if spec.rigid:
            in_rigid[spec.verts[0] : spec.verts[1] + 1] = True
    twins = twins[~in_rigid[twins]]  # a rigid piece keeps its shape (none of the kit's are twins)
    twin_skin = nearest[twins - skin_n].astype(np.int64)

    # Skin basis SVD.
    a = modes[:, :skin_n].reshape(kit.N_IDENTITIES, -1).T  # (33744, 100)
    u, s, vt = np.linalg.svd(a, full_matrices=False)

    # Deformable interior vertices, their modes, the residual carry-over.
    def_rows, sigmas = [], []
    for spec in SPECS:
        if spec.name == "skin" or spec.rigid:
            continue
        idx = np.arange(spec.verts[0], spec.verts[1] + 1)
        def_rows.append(idx)
        sigmas.append(np.full(len(idx), np.nan if spec.sigma_mm is None else spec.sigma_mm))
    def_index = np.concatenate(def_rows)
    sigma = np.concatenate(sigmas)
    # The two big bases in float32: their products are memory-bound, and 1e-7 relative of a few
    # cm is far below a micrometre.
    def_modes = np.ascontiguousarray(modes[:, def_index].reshape(kit.N_IDENTITIES, -1), dtype=np.float32)
    u = np.ascontiguousarray(u, dtype=np.float32)
    sources = np.unique(np.concatenate([seam_verts, twin_skin]))
    transfer = _transfer_matrix(neutral, def_index, sigma, sources, skin_n)

    rigid = []
    for spec in SPECS:
        if spec.rigid:
            idx = np.arange(spec.verts[0], spec.verts[1] + 1)
            x0 = neutral[idx]
            c0 = x0.mean(0)
            xc = x0 - c0
            dk = modes[:, idx]  # (100, n, 3)
            rigid.append(_Rigid(name=spec.name, index=idx, centred=xc, centroid=c0, h0=xc.T @ xc,
                                hk=np.einsum("ni,knj->kij", xc, dk), dbar=dk.mean(1)))

    centres, axes = {}, {}
    for side in ("left", "right"):
        comp = next(c for c in components if c.name == f"eyeball_{side}")
        centres[side], axes[side] = _eye_frame(neutral, polys, comp, IRIS_POLYS[comp.name])

    for arr in (neutral, u, s, vt, def_modes, def_index, seam_polys, seam_verts, twins, twin_skin):
        arr.flags.writeable = False
    return InteriorModel(
        folder=folder, neutral=neutral, components=components, ridge=RIDGE, seam_polys=seam_polys,
        seam_verts=seam_verts, twins=twins, twin_skin=twin_skin, eye_centres=centres, eye_axes=axes,
        basis_u=u, basis_s=s, basis_vt=vt, def_index=def_index, def_modes=def_modes, transfer=transfer,
        rigid=tuple(rigid),
    )


def _components(polys, poly_uvs, uvs, folder, neutral) -> tuple[Component, ...]:
    from ..io.obj import triangulate
    from ..meshops.normals import unit_normals

    out = []
    for spec in SPECS:
        p0, p1 = spec.polys
        v0, v1 = spec.verts
        idx = np.arange(p0, p1 + 1)
        pp = polys[idx]
        used = pp[pp >= 0]
        own = (used >= v0) & (used <= v1)
        if spec.name == "skin" or spec.name.endswith("socket") or "_socket_" in spec.name:
            own |= used < kit.SKIN_VERTS  # sockets share the skin's seam vertices
        if not own.all():
            raise BadInputError(f"polygons {p0}-{p1} ({spec.name}) use vertices outside {v0}-{v1}: "
                                "not the ICT-FaceKit topology", path=folder / "generic_neutral_mesh.obj")
        pu = poly_uvs[idx]
        corner = pu >= 0
        iris = None
        if spec.name in IRIS_POLYS:
            i0, i1 = IRIS_POLYS[spec.name]
            iris_poly = (idx >= i0) & (idx <= i1)
            iris = np.broadcast_to(iris_poly[:, None], pu.shape)[corner]
        # One UV per used corner (the sclera and iris of an eye share kit UVs but not image UVs).
        img = material_uv(spec.material, uvs[pu[corner]], iris)
        key = pu[corner] * 2 + (0 if iris is None else iris.astype(np.int64))
        uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        local = np.full(pu.shape, -1, dtype=np.int64)
        local[corner] = inverse.ravel()
        rest = None
        if spec.rigid:
            rest = unit_normals(neutral[v0 : v1 + 1], triangulate(pp) - v0)
        out.append(Component(name=spec.name, material=spec.material, poly_index=idx, polys=pp,
                             uvs=img[first], poly_uvs=local, vertex_range=spec.verts, rigid=spec.rigid,
                             rest_normals=rest))
    for c in out:
        for arr in (c.poly_index, c.polys, c.uvs, c.poly_uvs) + ((c.rest_normals,) if c.rigid else ()):
            arr.flags.writeable = False
    return tuple(out)


def _transfer_matrix(neutral, def_index, sigma, sources, n_skin) -> sp.csr_matrix:
    """(n_def, n_skin) rows of Gaussian weights on the source skin vertices, normalized to sum
    to 1 where they sum to more (near the seam: an average), left as they are elsewhere (a fade)."""
    tree = cKDTree(neutral[sources])
    rows, cols, vals = [], [], []
    for k, (vi, sg) in enumerate(zip(def_index, sigma)):
        if not np.isfinite(sg):
            continue
        near = tree.query_ball_point(neutral[vi], CUTOFF_SIGMAS * sg)
        if not near:
            continue
        near = np.asarray(near)
        d = np.linalg.norm(neutral[sources[near]] - neutral[vi], axis=1)
        w = np.exp(-((d / sg) ** 2))
        w /= max(w.sum(), 1.0)
        rows.append(np.full(len(near), k))
        cols.append(sources[near])
        vals.append(w)
    if not rows:
        return sp.csr_matrix((len(def_index), n_skin))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(def_index), n_skin))


def _eye_frame(neutral, polys, comp: Component, iris_polys) -> tuple[np.ndarray, np.ndarray]:
    """Rotation centre (sphere fit to the sclera behind the cornea) and gaze axis (towards the
    centroid of the iris disc) of one eyeball, neutral."""
    i0, i1 = iris_polys
    sclera_polys = comp.poly_index[comp.poly_index < i0]
    sclera = np.unique(polys[sclera_polys][polys[sclera_polys] >= 0])
    x = neutral[sclera]
    front = x[:, 2] > np.percentile(x[:, 2], 60)
    back = x[~front]
    a = np.c_[2 * back, np.ones(len(back))]
    sol = np.linalg.lstsq(a, (back**2).sum(1), rcond=None)[0]
    centre = sol[:3]
    iris = np.unique(polys[i0 : i1 + 1][polys[i0 : i1 + 1] >= 0])
    xi = neutral[iris]
    radius = np.sqrt(sol[3] + centre @ centre)
    disc = xi[np.linalg.norm(xi - centre, axis=1) > radius]  # the iris disc, in front of the ball
    axis = disc.mean(0) - centre
    return centre, axis / np.linalg.norm(axis)


# --------------------------------------------------------------------------- fitting


def _checked_skin(skin_mm, key: str = "skin_mm") -> np.ndarray:
    from ..meshops.geometry import checked_points

    return checked_points(skin_mm, kit.SKIN_VERTS, key, "complete heads need the ICT skin topology")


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
    retreat, near_lips = _resolve(model, verts, rigid) if resolve else ({}, None)
    push = _push_lips_out(model, verts, near_lips) if resolve else 0.0
    dist = np.linalg.norm(residual, axis=1)
    return Head(verts=verts, components=model.components, weights=w, skin_residual_mm=float(dist.mean()),
                skin_residual_max_mm=float(dist.max()), rigid=rigid, retreat_mm=retreat, lip_push_mm=push)


@dataclass(frozen=True, eq=False)
class _Shell:
    """A rigid piece's closed surface, densely sampled, in the kit's neutral frame."""

    tree: cKDTree
    points: np.ndarray
    normals: np.ndarray  # outward

    def depth(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed depth of each point (neutral frame) along the nearest sample's outward normal
        (> 0 inside, -inf farther than CUTOFF_NEAR_MM from the surface) and that normal."""
        _, j = self.tree.query(local, distance_upper_bound=CUTOFF_NEAR_MM)
        ok = j < len(self.points)
        out = np.full(len(local), -np.inf)
        normal = np.zeros((len(local), 3))
        jj = j[ok]
        out[ok] = ((self.points[jj] - local[ok]) * self.normals[jj]).sum(1)
        normal[ok] = self.normals[jj]
        return out, normal


CUTOFF_NEAR_MM = 8.0


@functools.lru_cache(maxsize=4)
def _shells(model: InteriorModel) -> dict:
    rng = np.random.default_rng(0)
    out = {}
    for g in model.rigid:
        pts, nrm = [], []
        for tri_idx in _bodies(model, g.name):
            t = model.neutral[tri_idx]
            cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            area = 0.5 * np.linalg.norm(cross, axis=1)
            n = np.maximum(1, np.ceil(area / SHELL_SPACING_MM**2)).astype(np.int64)
            which = np.repeat(np.arange(len(t)), n)
            r1, r2 = rng.random(len(which)), rng.random(len(which))
            flip = r1 + r2 > 1
            r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
            tw = t[which]
            pts.append(tw[:, 0] + r1[:, None] * (tw[:, 1] - tw[:, 0]) + r2[:, None] * (tw[:, 2] - tw[:, 0]))
            nrm.append((cross / np.maximum(2 * area, 1e-12)[:, None])[which])
        p = np.concatenate(pts)
        # Big sliding-midpoint leaves: 1.5-2.5x faster queries than the default tree on these
        # dense surface samples (lips facing the concave dental arch visit many leaves).
        tree = cKDTree(p, leafsize=64, balanced_tree=False, compact_nodes=False)
        out[g.name] = _Shell(tree=tree, points=p, normals=np.concatenate(nrm))
    return out


def _retreat_groups(model: InteriorModel):
    """(rim, rigid pieces tested, extra vertices moved with them, allowed motion)."""
    gums = model.component("gums_tongue").vertex_range
    return (
        ("eyelids_left", ("eyeball_left",), None, "eye_left"),
        ("eyelids_right", ("eyeball_right",), None, "eye_right"),
        ("lips", ("teeth_upper", "teeth_lower"), gums, "sagittal"),
    )


def _resolve(model: InteriorModel, verts: np.ndarray, rigid: dict) -> tuple[dict, np.ndarray | None]:
    """Move each eyeball back along its gaze axis, and the teeth (with the gums and tongue) in
    the mid-sagittal plane but never forward, so no rim vertex is deeper inside them than
    RESOLVE_TARGET_MM; at most MAX_RETREAT_MM. Inequality constraints depth_i + n_i . tau <=
    target, linearized at the nearest shell sample, solved by cyclic projection on the worst one.

    Returns ({rim: retreat mm}, the positions in the lip rim whose shell depth at the teeth's
    final place is above RESOLVE_TARGET_MM - LIP_SCREEN_MM, or None where that place was not
    measured): the only lip vertices _push_lips_out's exact test has to look at."""
    shells = _shells(model)
    rim = _rim_vertices(model, 3)
    pieces = {g.name: g for g in model.rigid}
    out = {}
    near_lips = None
    for rim_name, names, extra, motion in _retreat_groups(model):
        pts = verts[rim[rim_name]]
        if motion == "sagittal":
            r_up = rigid["teeth_upper"][0]
            back, side_axis = -r_up[:, 2], r_up[:, 0]
        else:
            side = motion.split("_")[1]
            back, side_axis = -(rigid[f"eyeball_{side}"][0] @ model.eye_axes[side]), None
        tau = np.zeros(3)
        # Only points that are inside or near the surface at the start can end up inside after a
        # move of at most MAX_RETREAT_MM; the rest are not queried again. Later queries skip the
        # points that cannot matter: a point's depth changes by at most about the distance the
        # piece moved since it was last measured (BOUND_SLACK_MM for the sampled shell), so one
        # whose bound stays at or below ``floor`` cannot be the worst, nor near the lips' target.
        floor = RESOLVE_TARGET_MM - (LIP_SCREEN_MM if rim_name == "lips" else 0.0)
        keep, last, normals, at = {}, {}, {}, {}
        for name in names:
            r, t = rigid[name]
            depth, normal = shells[name].depth((pts - t) @ r)
            keep[name] = np.nonzero(depth > -(MAX_RETREAT_MM if motion == "sagittal" else 0.0) - 0.5)[0]
            last[name], normals[name] = depth[keep[name]], normal[keep[name]]
            at[name] = np.zeros((len(keep[name]), 3))
        measured = None  # (tau, {piece: depth of its kept points, -inf where below floor}) of the last look
        for _ in range(RESOLVE_ITERATIONS):
            worst, worst_n = 0.0, None
            measured = (tau.copy(), {})
            for name in names:
                if not len(keep[name]):
                    continue
                r, t = rigid[name]
                moved = np.linalg.norm(at[name] - tau, axis=1)
                ask = np.nonzero(moved > 0)[0]
                ask = ask[last[name][ask] + moved[ask] + BOUND_SLACK_MM > floor]
                if len(ask):
                    local = (pts[keep[name][ask]] - (t + tau)) @ r  # head = r x0 + t  ->  x0 = r^T (head - t)
                    last[name][ask], normals[name][ask] = shells[name].depth(local)
                    at[name][ask] = tau
                depth = np.where(moved > 0, -np.inf, last[name])
                depth[ask] = last[name][ask]
                measured[1][name] = depth
                k = int(np.argmax(depth))
                if depth[k] > worst:
                    worst, worst_n = float(depth[k]), r @ normals[name][k]
            if worst <= RESOLVE_TARGET_MM:
                break
            step = worst - RESOLVE_TARGET_MM + 0.02
            if side_axis is None:
                tau = tau + step * back  # from below: a rim point's depth falls at most 1:1
            else:
                g = -worst_n + (worst_n @ side_axis) * side_axis  # the exit direction, in the sagittal plane
                if g @ back < 0:  # never forward
                    g = g - (g @ back) * back
                gain = float(g @ -worst_n)
                if gain < 0.05:
                    g, gain = back, max(float(back @ -worst_n), 0.2)
                tau = tau + step * g / gain
            length = float(np.linalg.norm(tau))
            if length > MAX_RETREAT_MM:
                tau *= MAX_RETREAT_MM / length
                break
        if tau.any():
            for name in names:
                r, t = rigid[name]
                verts[pieces[name].index] += tau
                rigid[name] = (r, t + tau)
            if extra is not None:
                verts[extra[0] : extra[1] + 1] += tau
        out[rim_name] = float(np.linalg.norm(tau))
        if rim_name == "lips" and measured is not None and np.array_equal(measured[0], tau):
            near = [keep[name][depth > RESOLVE_TARGET_MM - LIP_SCREEN_MM] for name, depth in measured[1].items()]
            near_lips = np.unique(np.concatenate(near)) if near else np.zeros(0, np.int64)
    return out, near_lips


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
    neutral = kit.read_neutral(folder).verts
    return kit.identity_vertices(folder, KIT_VERTS) * kit.CM_TO_MM - neutral


# --------------------------------------------------------------------------- collisions


def winding_numbers(points: np.ndarray, tris_xyz: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Generalized winding number of a closed triangle mesh at each point (van Oosterom and
    Strackee's solid angle): about 1 inside, 0 outside. points (N, 3), tris_xyz (T, 3, 3)."""
    points = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(points))
    step = max(1, chunk // max(len(tris_xyz), 1))
    for s in range(0, len(points), step):
        p = points[s : s + step, None, :]
        a, b, c = (tris_xyz[None, :, k] - p for k in range(3))  # (n, T, 3)
        la, lb, lc = (np.sqrt((x * x).sum(-1)) for x in (a, b, c))
        bxc = np.stack([b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1], b[..., 2] * c[..., 0] - b[..., 0] * c[..., 2],
                        b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0]], -1)
        det = (a * bxc).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[s : s + step] = np.arctan2(det, den).sum(1) / (2 * np.pi)
    return out


def closest_points(points: np.ndarray, tris_xyz: np.ndarray) -> np.ndarray:
    """(N, 3) the nearest point of the triangles (T, 3, 3) to each point (exact, Ericson's
    closest-point regions), vectorized over all pairs."""
    p = np.asarray(points, dtype=np.float64)[:, None, :]
    a, b, c = (tris_xyz[None, :, k] for k in range(3))
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) > 1e-30, denom, 1e-30)
    v, w = vb / denom, vc / denom
    closest = a + ab * v[..., None] + ac * w[..., None]  # interior region
    eps = 1e-30

    def edge(mask, start, vec, t):
        nonlocal closest
        closest = np.where(mask[..., None], start + vec * np.clip(t, 0, 1)[..., None], closest)

    edge((vc <= 0) & (d1 >= 0) & (d3 <= 0), a, ab, d1 / np.where(np.abs(d1 - d3) > eps, d1 - d3, eps))
    edge((vb <= 0) & (d2 >= 0) & (d6 <= 0), a, ac, d2 / np.where(np.abs(d2 - d6) > eps, d2 - d6, eps))
    bc = c - b
    t_bc = (d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) > eps, (d4 - d3) + (d5 - d6), eps)
    edge((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b, bc, t_bc)
    closest = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, closest)
    closest = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, closest)
    closest = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, closest)
    nearest = np.linalg.norm(closest - p, axis=-1).argmin(1)
    return closest[np.arange(len(nearest)), nearest]


def point_triangle_distance(points: np.ndarray, tris_xyz: np.ndarray) -> np.ndarray:
    """(N,) distance from each point to the nearest of the triangles (T, 3, 3), exact."""
    return np.linalg.norm(closest_points(points, tris_xyz) - np.asarray(points, dtype=np.float64), axis=1)


@functools.lru_cache(maxsize=4)
def _rim_vertices(model: InteriorModel, rings: int) -> dict:
    """Skin vertices within ``rings`` polygon rings of each opening's seam:
    {'eyelids_left', 'eyelids_right', 'lips'} -> (n,) int64."""
    skin_n = kit.SKIN_VERTS
    adj = _skin_adjacency(model)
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
def _bodies(model: InteriorModel, name: str) -> tuple[np.ndarray, ...]:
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
    rim = _rim_vertices(model, rings)
    out = {}
    for key, rim_name, pieces in _PAIRS:
        idx = rim[rim_name]
        out[key] = (idx, _inside(model, v, v[idx], pieces)[0])
    return out


def _inside(model: InteriorModel, v: np.ndarray, pts: np.ndarray, pieces) -> tuple[np.ndarray, np.ndarray]:
    """For points (n, 3) and the closed bodies of ``pieces`` in the head ``v``: (depth (n,), 0
    outside; exit (n, 3), the nearest surface point of the body each point is deepest in)."""
    depth = np.zeros(len(pts))
    exit_ = pts.copy()
    for piece in pieces:
        for tri_idx in _bodies(model, piece):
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


def _push_lips_out(model: InteriorModel, verts: np.ndarray, near: np.ndarray | None = None) -> float:
    """The last step of collision resolution, for the few heads where moving the teeth back by
    MAX_RETREAT_MM is not enough (lips drawn far behind the fitted teeth): lip vertices still
    deeper than RESOLVE_TARGET_MM inside a tooth (exact test) move out through the tooth's
    nearest surface to LIP_CLEARANCE_MM outside it, their neighbours one and two rings out by
    half and a quarter of the mean move of their moved neighbours, so the lip stays smooth.
    Changes the skin (and the twin vertices on it) in place; returns the largest move, mm.

    ``near``: positions in the lip rim that can be inside at all (from _resolve's shell depths);
    the first pass tests only those, the later ones (after a push) every lip vertex."""
    rim = _rim_vertices(model, 3)["lips"]
    teeth = ("teeth_upper", "teeth_lower")
    adj = _skin_adjacency(model)
    moved = 0.0
    for step in range(PUSH_PASSES):
        pts = verts[rim]
        if step == 0 and near is not None:
            depth, exit_ = np.zeros(len(rim)), pts.copy()
            if len(near):
                depth[near], exit_[near] = _inside(model, verts, pts[near], teeth)
        else:
            depth, exit_ = _inside(model, verts, pts, teeth)
        bad = depth > RESOLVE_TARGET_MM
        if not bad.any():
            break
        out_dir = (exit_[bad] - pts[bad]) / depth[bad, None]
        push = np.zeros((kit.SKIN_VERTS, 3))
        push[rim[bad]] = exit_[bad] - pts[bad] + LIP_CLEARANCE_MM * out_dir
        fixed = np.zeros(kit.SKIN_VERTS, bool)
        fixed[rim[bad]] = True
        for share in (0.5, 0.25):
            count = adj @ fixed.astype(np.float64)
            ring = (count > 0) & ~fixed
            push[ring] = share * (adj @ push)[ring] / count[ring, None]
            fixed |= ring
        verts[: kit.SKIN_VERTS] += push
        moved = max(moved, float(np.linalg.norm(push, axis=1).max()))
    verts[model.twins] = verts[model.twin_skin]
    return moved


@functools.lru_cache(maxsize=4)
def _skin_adjacency(model: InteriorModel) -> sp.csr_matrix:
    from ..template import adjacency

    return adjacency(model.components[0].polys, kit.SKIN_VERTS)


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
    return {k: d for k, (_, d) in penetration_depths(model, model.neutral, rings=rings).items()}
