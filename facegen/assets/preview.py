"""An asset's thumbnail: front and three-quarter views of its head with the vertex-colour renderer.

A complete head is previewed with less than it has: translucent films are left out, and what
the views cannot show is decided once on the model's rest shape (a ``PreviewLayout``, built
when the models load), so a thumbnail depends only on its head: the teeth and gums, closed or
inner surfaces mostly hidden behind the lips, are decimated (to PREVIEW_DECIMATE's share of
their vertices); of an eyeball only the sclera's side towards the cameras is drawn (the iris
shell lies under it). Interior parts take the mean colour of their maps at each vertex.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np

from ..core.blas import single_threaded
from ..core.errors import BadInputError
from ..core.head import Component, Material
from ..io.images import read_image_bytes
from .layout import same_components
from .writer import head_normals

if TYPE_CHECKING:
    import scipy.sparse as sp

    from ..template import Template

THUMB_PX = 256
PREVIEW_DECIMATE = {"teeth_upper": 0.2, "teeth_lower": 0.2, "gums_tongue": 0.2, "mouth_socket": 0.2,
                    "eye_socket_left": 0.3, "eye_socket_right": 0.3}
PREVIEW_VIEWS = ("front", "three_quarter")
HAIR = "hair"  # facegen.hair's component (the writers need no name: it is one more component)
PREVIEW_HAIR_STEP = 1  # thumbnails draw every n-th hair card (its poly_index is the card); 2 looked patchy
PREVIEW_EYE_MARGIN = 0.3  # keep sclera triangles facing a camera down to cos = -0.3 (eyes turn a little per head)


@dataclass(frozen=True, eq=False)
class CornerWeights:
    """How a component's vertices read a map of one size.

    own:     (n,) the component's vertices
    pixels:  (P,) flat indices of the map pixels they read
    weights: (n, P) sparse bilinear weights, averaged over each vertex's corners
    """

    own: np.ndarray
    pixels: np.ndarray
    weights: sp.csr_matrix


@dataclass(frozen=True, eq=False)
class PreviewLayout:
    """What a model's thumbnails share (preview_layout).

    components: the components it was built for (head_preview refuses others)
    rest:       (V, 3) the rest positions it was decided on, or None (nothing left out)
    shown:      names of the components drawn with the materials it was built from
    used:       (n,) the head vertices drawn; ``tris`` (T, 3) the triangles on them
    weights:    {(component, map height, width): CornerWeights} of the textured components
                whose material carries its map as an array (the item's own eyes)
    map_colors: {component: (PNG bytes, own vertices, their colours)} of the components whose
                map is given only as PNG (the same for every head: decoded and sampled here)
    """

    components: tuple[Component, ...]
    rest: np.ndarray | None
    shown: tuple[str, ...]
    used: np.ndarray
    tris: np.ndarray
    weights: dict[tuple[str, int, int], CornerWeights]
    map_colors: dict[str, tuple[bytes, np.ndarray, np.ndarray]]


@single_threaded  # the rest-shape decimation and products below, like an item's, on one BLAS thread
def preview_layout(components: Iterable[Component], materials: Sequence[Material],
                   rest: np.ndarray | None = None) -> PreviewLayout:
    """The PreviewLayout of a model's ``components`` with ``materials`` (any head's: what
    differs per head is looked at again by head_preview), decided on ``rest`` (V, 3) mm."""
    comps = tuple(components)
    shown = _shown(comps, materials)
    used, tris = _preview_tris(shown, rest)
    by_name = {m.name: m for m in materials}
    weights: dict[tuple[str, int, int], CornerWeights] = {}
    colors: dict[str, tuple[bytes, np.ndarray, np.ndarray]] = {}
    for comp in shown:
        mat = by_name.get(comp.material)
        if comp.name == "skin" or mat is None or mat.texture_png is None:
            continue
        if mat.image is not None:
            height, width = np.shape(mat.image)[:2]
            weights[(comp.name, height, width)] = corner_weights(comp, height, width)
        else:
            colors[comp.name] = (mat.texture_png, *map_colors(comp, mat))
    return PreviewLayout(comps, rest, tuple(c.name for c in shown), used, tris, weights, colors)


def thumbnail(template: Template, verts: np.ndarray, albedo: np.ndarray, head=None, materials: Sequence[Material] = (), *,
              rest: np.ndarray | None = None, normals: np.ndarray | None = None,
              preview: PreviewLayout | None = None) -> np.ndarray:
    """(THUMB_PX, 2 THUMB_PX, 3) uint8: front and three-quarter views of a skin ``verts`` (V, 3)
    mm in its ``albedo`` (uint8 atlas), framed on the skin; with ``head`` (its complete head)
    the interior too (head_preview: ``preview`` the model's PreviewLayout, else one is built on
    ``rest``; ``normals``: head_normals(head) if at hand)."""
    from ..meshops.normals import vertex_normals
    from ..render import Camera, render, side_by_side
    from ..texture.atlas import vertex_colors

    colors = vertex_colors(template, albedo.astype(np.float64) / 255.0)
    rverts, rtris = verts, template.tris
    if head is not None:
        if normals is None:
            normals = head_normals(head)
        rverts, rtris, colors, normals = head_preview(head, colors, materials, rest=rest, normals=normals,
                                                      preview=preview)
    elif normals is None:
        normals = vertex_normals(rverts, rtris)  # once for both views
    bounds = np.stack([verts.min(0), verts.max(0)])  # frame the skin: the interior lies inside it
    return side_by_side([render(rverts, rtris, colors, Camera(view=v, width=THUMB_PX, height=THUMB_PX),
                                bounds=bounds, normals=normals) for v in PREVIEW_VIEWS], gap=0)


def head_preview(head, skin_colors: np.ndarray, materials: Sequence[Material], *, rest: np.ndarray | None = None,
                 normals: np.ndarray | None = None, preview: PreviewLayout | None = None) -> tuple:
    """(verts, tris, colours, normals or None) of a complete head for the vertex-colour
    renderer, only the vertices drawn: the skin in its albedo, each opaque interior part in its
    map's colours (translucent films are left out), less what the views cannot show on the
    model's rest shape. ``preview``: the model's PreviewLayout; without one (or when the
    materials show other parts than it was built for) that is decided here on ``rest`` (the
    rest positions of every head vertex; None leaves nothing out). ``normals``: (V, 3) of the
    whole head, returned for the vertices drawn."""
    comps = tuple(head.components)
    if preview is not None and not same_components(comps, preview.components):
        raise BadInputError("was built for another model's components", key="preview")
    colors = np.full((len(head.verts), 3), 0.5)
    colors[: len(skin_colors)] = skin_colors
    by_name = {m.name: m for m in materials}
    shown = _shown(comps, materials)
    for comp in shown:
        mat = by_name.get(comp.material)
        if comp.name == "skin" or mat is None:
            continue
        base = np.asarray(mat.base_color[:3], np.float64)
        if mat.texture_png is not None:
            own, mean = _part_colors(comp, mat, preview)
            colors[own] = mean * base
        else:
            lo, hi = comp.vertex_range
            colors[lo : hi + 1] = base
    if preview is not None and preview.shown == tuple(c.name for c in shown):
        used, tris = preview.used, preview.tris
    else:
        used, tris = _preview_tris(shown, preview.rest if preview is not None else rest)
    verts = np.asarray(head.verts)
    return verts[used], tris, colors[used], None if normals is None else np.asarray(normals)[used]


def _shown(components: tuple, materials: Sequence[Material]) -> tuple:
    """The components drawn: the skin, the hair cards (facegen.hair: alpha-masked, drawn in their
    strands' colour) and every other one whose material is opaque."""
    by_name = {m.name: m for m in materials}
    out = []
    for comp in components:
        mat = by_name.get(comp.material)
        if comp.name in ("skin", HAIR) or (mat is not None and mat.alpha_mode == "OPAQUE"):
            out.append(comp)
    return tuple(out)


def _preview_tris(components: tuple, rest: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(the head vertices drawn, the triangles on them) of the components shown,
    PREVIEW_DECIMATE ones decimated on ``rest`` and eyeballs cut to their camera side."""
    from ..interior.model import IRIS_POLYS
    from ..io.obj import triangulate
    from ..meshops.sampling import decimate
    from ..render import view_rotation

    cameras = np.stack([view_rotation(v).T @ [0.0, 0.0, 1.0] for v in PREVIEW_VIEWS])  # towards each camera
    out = []
    for c in components:
        tris = triangulate(c.polys)
        share = PREVIEW_DECIMATE.get(c.name)
        if rest is not None and share is not None:
            used, local = np.unique(tris, return_inverse=True)
            d = decimate(np.asarray(rest)[used], local.reshape(-1, 3), max(4, int(len(used) * share)))
            tris = used[d.kept][d.tris]
        elif c.name == HAIR:  # every PREVIEW_HAIR_STEP-th card
            tris = triangulate(np.asarray(c.polys)[np.asarray(c.poly_index) % PREVIEW_HAIR_STEP == 0])
        elif rest is not None and c.name in IRIS_POLYS:
            sclera = np.asarray(c.polys)[np.asarray(c.poly_index) < IRIS_POLYS[c.name][0]]
            tris = triangulate(sclera)
            x = np.asarray(rest)
            centre = x[np.unique(tris)].mean(0)
            radial = x[tris].mean(1) - centre
            radial /= np.linalg.norm(radial, axis=1, keepdims=True)
            tris = tris[(radial @ cameras.T).max(1) > -PREVIEW_EYE_MARGIN]
        out.append(tris)
    used, local = np.unique(np.concatenate(out), return_inverse=True)
    tris = local.reshape(-1, 3)
    for arr in (used, tris):
        arr.flags.writeable = False
    return used, tris


def _part_colors(comp, mat: Material, preview: PreviewLayout | None) -> tuple[np.ndarray, np.ndarray]:
    """map_colors, from what ``preview`` holds for this component when it fits the map."""
    if preview is not None and mat.image is None:
        kept = preview.map_colors.get(comp.name)
        if kept is not None and kept[0] == mat.texture_png:  # the same PNG: an identity or length check
            return kept[1], kept[2]
    elif preview is not None and mat.image is not None:
        w = preview.weights.get((comp.name, *np.shape(mat.image)[:2]))
        if w is not None:
            return _sampled(w, np.asarray(mat.image))
    return map_colors(comp, mat)


def map_colors(comp, mat: Material) -> tuple[np.ndarray, np.ndarray]:
    """(the component's vertices, their mean colour (n, C) in [0, 1] over their corners' UVs in
    the material's map): ``mat.image`` when it carries the map as an array, else its PNG
    decoded."""
    if mat.image is None and mat.texture_png is None:
        raise BadInputError(f"material '{mat.name}' has no map to sample", key="materials")
    img = np.asarray(mat.image) if mat.image is not None else read_image_bytes(cast(bytes, mat.texture_png))
    return _sampled(corner_weights(comp, img.shape[0], img.shape[1]), img)


def _sampled(w: CornerWeights, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rgb = img.reshape(-1, img.shape[2] if img.ndim == 3 else 1)[w.pixels, :3].astype(np.float64)
    return w.own, w.weights @ (rgb / 255.0)


def corner_weights(comp, height: int, width: int) -> CornerWeights:
    """The bilinear weights with which ``comp``'s vertices read a ``height`` x ``width`` map,
    averaged over each vertex's corners."""
    import scipy.sparse as sp

    from ..texture.atlas import uv_to_pixel

    corners = comp.polys >= 0
    v_idx, uv = comp.polys[corners], comp.uvs[comp.poly_uvs[corners]]
    # uv_to_pixel reads u in units of the image height: scale u by width / height.
    xy = uv_to_pixel(np.stack([uv[:, 0] * width / height, uv[:, 1]], 1), height) - 0.5
    x0 = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, width - 2)
    y0 = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, height - 2)
    fx = np.clip(xy[:, 0] - x0, 0.0, 1.0)
    fy = np.clip(xy[:, 1] - y0, 0.0, 1.0)
    own, row = np.unique(v_idx, return_inverse=True)
    count = np.bincount(row)
    rows = np.tile(row, 4)
    cols = np.concatenate([y0 * width + x0, y0 * width + x0 + 1, (y0 + 1) * width + x0, (y0 + 1) * width + x0 + 1])
    vals = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]) / count[rows]
    pixels, col = np.unique(cols, return_inverse=True)
    return CornerWeights(own, pixels, sp.csr_matrix((vals, (rows, col)), shape=(len(own), len(pixels))))
