"""Where the regional layers of a procedural map go: per-vertex distances to the template's
features (brows, lips, eyes, cheeks) and soft part indicators, from its landmarks and parts.

Built once per template (:func:`region_geometry`, kept by ``functools.lru_cache``; a Template
compares by identity, and the cache holds it, so an entry never outlives or mistakes its
template). The texels of an atlas get these channels interpolated in
:mod:`facegen.texture.surface`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..core.errors import BadInputError

if TYPE_CHECKING:
    from ..template import Template

# Landmarks and parts the regional layers are placed with.
_BROWS = (("brow_right_inner", "brow_right_inner_mid", "brow_right_middle", "brow_right_outer_mid", "brow_right_outer"),
          ("brow_left_inner", "brow_left_inner_mid", "brow_left_middle", "brow_left_outer_mid", "brow_left_outer"))
_EYES = (("eye_right_outer_corner", "eye_right_upper_outer", "eye_right_upper_inner", "eye_right_inner_corner",
          "eye_right_lower_inner", "eye_right_lower_outer"),
         ("eye_left_inner_corner", "eye_left_upper_inner", "eye_left_upper_outer", "eye_left_outer_corner",
          "eye_left_lower_outer", "eye_left_lower_inner"))
_LIPS = ("mouth_corner_right", "lip_upper_right_outer", "lip_upper_right_inner", "lip_upper_middle",
         "lip_upper_left_inner", "lip_upper_left_outer", "mouth_corner_left", "lip_lower_left_outer",
         "lip_lower_left_inner", "lip_lower_middle", "lip_lower_right_inner", "lip_lower_right_outer")
_INNER_LIPS = ("inner_mouth_corner_right", "inner_lip_upper_right", "inner_lip_upper_middle", "inner_lip_upper_left",
               "inner_mouth_corner_left", "inner_lip_lower_left", "inner_lip_lower_middle", "inner_lip_lower_right")
_OTHER_MARKS = ("nose_base", "nostril_right_outer", "nostril_left_outer", "chin", "jaw_right_1", "jaw_left_1",
                "jaw_right_3", "jaw_left_3")
_PARTS = ("nose", "ears", "forehead", "scalp_neck")
_FAR = 1e3  # mm: "not near this feature"


@dataclass(frozen=True, eq=False)
class RegionGeometry:
    """Per-vertex distances and soft part indicators (V, C) float32, and head constants (mm).

    Channel order: see CHANNELS. Triangles: area (T,) mm², centroid (T, 3), reach (T,) the
    largest centroid-corner distance, and a KD-tree over the centroids (for placing spots).
    """

    CHANNELS = ("brow_dy", "brow_dh", "brow_t", "lip_sd", "lip_inner_d", "eye_d", "eye_dy", "cheek_d",
                "nose", "ears", "face", "forehead")
    vertex: np.ndarray
    tri_area: np.ndarray
    tri_centroid: np.ndarray
    tri_reach: np.ndarray
    tri_tree: object
    head_center_z: float
    ear_top_y: float
    ear_bottom_y: float
    brow_y: float
    nose_base_y: float
    mouth_corner_y: float
    mouth_corner_x: float
    chin_y: float
    sideburn_y: float


def _catmull_rom(points: np.ndarray, closed: bool, per_segment: int = 8) -> np.ndarray:
    """Uniform Catmull-Rom curve through control points (K, D) -> (M, D)."""
    p = np.asarray(points, dtype=np.float64)
    if closed:
        ext = np.concatenate([p[-1:], p, p[:2]])
        n_seg = len(p)
    else:
        ext = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
        n_seg = len(p) - 1
    s = np.linspace(0, 1, per_segment, endpoint=False)[:, None]
    out = []
    for i in range(n_seg):
        p0, p1, p2, p3 = ext[i], ext[i + 1], ext[i + 2], ext[i + 3]
        out.append(0.5 * (2 * p1 + (p2 - p0) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s ** 2
                          + (3 * p1 - p0 - 3 * p2 + p3) * s ** 3))
    if not closed:
        out.append(p[-1:])
    return np.concatenate(out)


def _closest_on_polyline(points: np.ndarray, line: np.ndarray):
    """For points (V, D) and a polyline (K, D): distance (V,), arc parameter in [0, 1] (V,),
    offset point - closest (V, D)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len2 = np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(np.einsum("vsd,sd->vs", points[:, None] - a[None], ab) / seg_len2, 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    d2 = ((points[:, None] - closest) ** 2).sum(-1)
    best = d2.argmin(1)
    rows = np.arange(len(points))
    seg_len = np.sqrt(seg_len2)
    cum = np.concatenate([[0], np.cumsum(seg_len)])
    arc = (cum[best] + t[rows, best] * seg_len[best]) / cum[-1]
    offset = points - closest[rows, best]
    return np.sqrt(d2[rows, best]), arc, offset


def _inside_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd test of 2D points (V, 2) against a closed polygon (K, 2)."""
    x, y = points[:, :1], points[:, 1:]
    xi, yi = poly[None, :, 0], poly[None, :, 1]
    xj, yj = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    crosses = (yi > y) != (yj > y)
    at = (xj - xi) * (y - yi) / np.where(yj != yi, yj - yi, 1e-12) + xi
    return ((crosses & (x < at)).sum(1) % 2) == 1


def _smooth_indicator(mask: np.ndarray, adjacency: sp.csr_matrix, iterations: int) -> np.ndarray:
    """Diffuse a 0/1 vertex indicator over the mesh (half-step uniform Laplacian smoothing)."""
    deg = np.maximum(np.asarray(adjacency.sum(1)).ravel(), 1)
    x = mask.astype(np.float64)
    for _ in range(iterations):
        x = 0.5 * x + 0.5 * (adjacency @ x) / deg
    return x


@functools.lru_cache(maxsize=4)
def region_geometry(template: Template) -> RegionGeometry:
    """The :class:`RegionGeometry` of ``template``; it needs the 68 Multi-PIE landmarks and the
    parts nose, ears, forehead and scalp_neck (BadInputError names what is missing)."""
    names = [n for group in (*_BROWS, *_EYES) for n in group] + list(_LIPS) + list(_INNER_LIPS) + list(_OTHER_MARKS)
    missing = [n for n in names if n not in template.landmarks]
    if missing:
        raise BadInputError(
            f"procedural albedo places its regions with the 68 Multi-PIE landmarks; the template lacks "
            f"{', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}")
    missing_parts = [p for p in _PARTS if p not in template.parts.names]
    if missing_parts:
        raise BadInputError(f"procedural albedo needs the parts {', '.join(_PARTS)}; the template lacks "
                            f"{', '.join(missing_parts)}")
    v = np.asarray(template.verts, dtype=np.float64)
    lm = {n: v[template.landmarks[n]] for n in names}
    n_verts = len(v)
    front = v[:, 2]

    # Brows: a smooth curve through the five landmarks of each side, inner to outer.
    brow = np.full((n_verts, 3), [_FAR, _FAR, 0.0])
    best = np.full(n_verts, np.inf)
    for side in _BROWS:
        curve = _catmull_rom(np.array([lm[n] for n in side]), closed=False)
        d, arc, off = _closest_on_polyline(v, curve)
        take = (d < best) & (front > 40.0)
        best = np.where(take, d, best)
        dh = np.sqrt(np.maximum(d * d - off[:, 1] ** 2, 0.0))
        brow[take] = np.stack([off[:, 1], dh, arc], 1)[take]

    # Lips: signed distance to the outer lip contour in the frontal (x, y) projection.
    lips = _catmull_rom(np.array([lm[n] for n in _LIPS])[:, :2], closed=True)
    d, _, _ = _closest_on_polyline(v[:, :2], np.concatenate([lips, lips[:1]]))
    sd = np.where(_inside_polygon(v[:, :2], lips), -d, d)
    lip_front = min(lm[n][2] for n in _LIPS) - 12.0
    lip_sd = np.where(front > lip_front, sd, _FAR)
    inner = _catmull_rom(np.array([lm[n] for n in _INNER_LIPS]), closed=True)
    d, _, _ = _closest_on_polyline(v, np.concatenate([inner, inner[:1]]))
    lip_inner_d = np.where(front > lip_front, d, _FAR)

    # Eyes: distance to the lid contour (the skin's open edge) and height above it.
    eye_d = np.full(n_verts, _FAR)
    eye_dy = np.zeros(n_verts)
    for side in _EYES:
        contour = _catmull_rom(np.array([lm[n] for n in side]), closed=True)
        d, _, off = _closest_on_polyline(v, np.concatenate([contour, contour[:1]]))
        take = (d < eye_d) & (front > 50.0)
        eye_d = np.where(take, d, eye_d)
        eye_dy = np.where(take, off[:, 1], eye_dy)

    # Cheek centres: on the cheekbone below the outer eye, nearest surface vertex.
    cheek_d = np.full(n_verts, _FAR)
    for s in ("right", "left"):
        guess = np.mean([lm[f"eye_{s}_lower_outer"], lm[f"eye_{s}_outer_corner"], lm[f"jaw_{s}_3"],
                         lm[f"nostril_{s}_outer"]], axis=0)
        centre = v[np.argmin(((v - guess) ** 2).sum(1))]
        cheek_d = np.minimum(cheek_d, np.linalg.norm(v - centre, axis=1))

    adj = template.adjacency
    pid = template.part_ids
    part = {n: pid == template.parts.names.index(n) for n in _PARTS}
    nose = _smooth_indicator(part["nose"], adj, 6)
    ears = _smooth_indicator(part["ears"], adj, 2)
    face = _smooth_indicator(~part["scalp_neck"] & ~part["ears"], adj, 8)
    forehead = _smooth_indicator(part["forehead"], adj, 6)
    ear_v = v[part["ears"]]
    corners = v[template.tris]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    centroid = corners.mean(1)
    return RegionGeometry(
        vertex=np.stack([brow[:, 0], brow[:, 1], brow[:, 2], lip_sd, lip_inner_d, eye_d, eye_dy, cheek_d,
                         nose, ears, face, forehead], 1).astype(np.float32),
        tri_area=area,
        tri_centroid=centroid,
        tri_reach=np.linalg.norm(corners - centroid[:, None], axis=2).max(1),
        tri_tree=cKDTree(centroid),
        head_center_z=float(ear_v[:, 2].mean()),
        ear_top_y=float(ear_v[:, 1].max()),
        ear_bottom_y=float(ear_v[:, 1].min()),
        brow_y=float(np.mean([lm[n][1] for side in _BROWS for n in side])),
        nose_base_y=float(lm["nose_base"][1]),
        mouth_corner_y=float(0.5 * (lm["mouth_corner_right"][1] + lm["mouth_corner_left"][1])),
        mouth_corner_x=float(0.5 * (lm["mouth_corner_left"][0] - lm["mouth_corner_right"][0])),
        chin_y=float(lm["chin"][1]),
        sideburn_y=float(0.5 * (lm["jaw_right_1"][1] + lm["jaw_left_1"][1])),
    )
