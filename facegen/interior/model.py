"""The interior model: the ICT-FaceKit's sub-meshes as facegen's components, and everything
complete_head needs, built once per kit folder (load_interior_model).

Building reads the kit's neutral and its 100 identity modes and keeps: the SVD of the skin
basis (the fit), the deformable interior's modes and its residual carry-over matrix (Gaussian
weights from the seam), the seam and twin vertices, each rigid piece's Kabsch terms (its
cross-covariance is linear in the identity weights), and the eyeballs' centres and gaze axes.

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
from ..core.head import Component
from ..io import kit

KIT_VERTS = 26719
KIT_POLYS = 26384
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


@dataclass(frozen=True)
class PartSpec:
    """One of the kit's sub-meshes as a facegen component, and how complete_head places it."""

    name: str
    verts: tuple[int, int]  # own vertices, inclusive (the kit's README table)
    polys: tuple[int, int]  # polygons, inclusive
    material: str
    rigid: bool = False
    sigma_mm: float | None = None  # residual carry-over radius; None: no carry-over


# The kit's sub-meshes (README "Face Model Topology"), as facegen's components.
SPECS: tuple[PartSpec, ...] = (
    PartSpec("skin", (0, 11247), (0, 11143), "skin"),
    PartSpec("mouth_socket", (11248, 13293), (11144, 13225), "sockets", sigma_mm=4.0),
    PartSpec("eye_socket_left", (13294, 13677), (13226, 13629), "sockets", sigma_mm=4.0),
    PartSpec("eye_socket_right", (13678, 14061), (13630, 14033), "sockets", sigma_mm=4.0),
    PartSpec("gums_tongue", (14062, 17038), (14034, 17005), "teeth_gums"),
    PartSpec("teeth_upper", (17039, 19246), (17006, 19249), "teeth_gums", rigid=True),
    PartSpec("teeth_lower", (19247, 21450), (19250, 21495), "teeth_gums", rigid=True),
    PartSpec("eyeball_left", (21451, 23020), (21496, 23093), "eyes", rigid=True),
    PartSpec("eyeball_right", (23021, 24590), (23094, 24691), "eyes", rigid=True),
    PartSpec("lacrimal_fluid_left", (24591, 24794), (24692, 24854), "lacrimal_fluid", sigma_mm=6.0),
    PartSpec("lacrimal_fluid_right", (24795, 24998), (24855, 25017), "lacrimal_fluid", sigma_mm=6.0),
    PartSpec("eye_blend_left", (24999, 25022), (25018, 25032), "eye_blend", sigma_mm=6.0),
    PartSpec("eye_blend_right", (25023, 25046), (25033, 25047), "eye_blend", sigma_mm=6.0),
    PartSpec("eye_occlusion_left", (25047, 25198), (25048, 25175), "eye_occlusion", sigma_mm=6.0),
    PartSpec("eye_occlusion_right", (25199, 25350), (25176, 25303), "eye_occlusion", sigma_mm=6.0),
    PartSpec("eyelashes_left", (25351, 26034), (25304, 25843), "eyelashes", sigma_mm=6.0),
    PartSpec("eyelashes_right", (26035, 26718), (25844, 26383), "eyelashes", sigma_mm=6.0),
)
# Sclera / iris split of each eyeball (polygons, inclusive): the iris takes the right half of the
# eyes image, the sclera the left (both use the kit's tile 1001).
IRIS_POLYS = {"eyeball_left": (22296, 23093), "eyeball_right": (23894, 24691)}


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
class RigidPiece:
    """A rigid piece's Kabsch terms: its cross-covariance with the linear model at identity
    weights w is ``h0 + sum_k w_k hk[k]`` and its centroid ``centroid + w @ dbar``."""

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
    rigid: tuple[RigidPiece, ...] = field(repr=False)

    def component(self, name: str) -> Component:
        for c in self.components:
            if c.name == name:
                return c
        raise BadInputError(f"unknown component '{name}', expected one of {[c.name for c in self.components]}")

    @property
    def materials(self) -> tuple[str, ...]:
        """Material names in first-use order."""
        return tuple(dict.fromkeys(c.material for c in self.components))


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
            rigid.append(RigidPiece(name=spec.name, index=idx, centred=xc, centroid=c0, h0=xc.T @ xc,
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
        own = (c.rest_normals,) if c.rigid and c.rest_normals is not None else ()
        for arr in (c.poly_index, c.polys, c.uvs, c.poly_uvs, *own):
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

