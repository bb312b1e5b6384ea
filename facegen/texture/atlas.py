"""The UV atlas of a template: which surface point each texel shows.

Layout (docs/textures.md): one image holds both UDIM tiles side by side, tile 1001 (the face,
u in [0, 1]) on the left and tile 1002 (head and neck, u in [1, 2]) on the right. The image is
``tile_px`` high and ``2 * tile_px`` wide; texel (row r, column c) has its centre at

    u = (c + 0.5) / tile_px,        v = 1 - (r + 0.5) / tile_px,

so row 0 is the top (v = 1) while OBJ texture coordinates have their origin at the bottom
left. Image rows must be flipped when uploaded to an API whose row 0 is v = 0 (OpenGL).

:func:`texel_map` rasterizes the template's triangles in UV space (a vectorized
bounding-box / barycentric rasterizer in numpy) and records, for every texel, the triangle and
barycentric coordinates of the surface point it shows. Texels up to ``gutter_px`` outside the
islands are mapped to the nearest point of the nearest island's triangle, so colour computed on
the surface extends past island edges (a gutter for mip-mapping and bilinear lookups) without
copying pixels.

What is derived from a template here and in the modules above (texel maps, seam matrices,
texel surfaces, region masks) is kept in memory by ``functools.lru_cache`` on the function of
(template, size, ...): least recently used out, a few entries each. A Template compares by
identity (``eq=False``) and the cache holds a reference to it, so an entry is never taken for
another template.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from ..io.obj import triangulate

if TYPE_CHECKING:
    from ..template import Template

# Texels whose centre lies within this many barycentric units outside a triangle still count as
# inside it, so texels on a shared edge are never dropped by rounding.
_EDGE_EPS = 1e-7
_CHUNK_TEXELS = 1 << 16  # texels per rasterized block of triangles: its float64 temporaries stay in cache
_INTERPOLATE_TEXELS = 1 << 16


@dataclass(frozen=True, eq=False)
class TexelMap:
    """Where each texel of an atlas lies on the template's surface.

    tile_px:   atlas height; the width is 2 * tile_px
    index:     (N,) int64 flat indices (row * width + column) of the mapped texels
    tri:       (N,) int32 triangle of ``template.tris`` each mapped texel shows
    bary:      (N, 3) float32 barycentric coordinates in that triangle (sum 1, >= 0)
    inside:    (N,) bool, True for texels whose centre lies in an island, False for the gutter
    positions: (N, 3) float32 surface points on the template's mean shape, mm
    texel_mm:  (N,) float32 side of the texel's footprint on the surface, mm (from its
               triangle's 3D area over UV area)
    """

    tile_px: int
    index: np.ndarray
    tri: np.ndarray
    bary: np.ndarray
    inside: np.ndarray
    positions: np.ndarray
    texel_mm: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.tile_px, 2 * self.tile_px

    def interpolate(self, tris: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Barycentric interpolation of per-vertex ``values`` (V,) or (V, C) at the mapped texels.

        tris: (T, 3) the template's triangles. Returns (N,) or (N, C) float32.
        """
        corners = tris[self.tri]  # (N, 3)
        v = np.asarray(values, dtype=np.float32)
        if v.ndim == 1:
            return (v[corners] * self.bary).sum(1)
        # In blocks of texels: the (N, 3, C) corner values at once would be hundreds of MB.
        out = np.empty((len(corners), v.shape[1]), dtype=np.float32)
        for s in range(0, len(corners), _INTERPOLATE_TEXELS):
            e = s + _INTERPOLATE_TEXELS
            out[s:e] = np.einsum("nk,nkc->nc", self.bary[s:e], v[corners[s:e]])
        return out

    def scatter(self, values: np.ndarray, fill) -> np.ndarray:
        """Place per-texel ``values`` (N, C) into an (H, W, C) image filled elsewhere with ``fill``."""
        h, w = self.shape
        values = np.asarray(values)
        img = np.empty((h * w, values.shape[1]), dtype=values.dtype)
        img[:] = fill
        img[self.index] = values
        return img.reshape(h, w, values.shape[1])


def uv_to_pixel(uv: np.ndarray, tile_px: int) -> np.ndarray:
    """Atlas UVs (..., 2) -> continuous pixel coordinates (..., 2) as (x, y); texel centres at +0.5."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[..., 0] * tile_px, (1.0 - uv[..., 1]) * tile_px], -1)


def rasterize(tri_px: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Rasterize 2D triangles, keeping for each texel the last triangle that covers its centre.

    tri_px: (T, 3, 2) float64 corner positions in pixels (x right, y down; texel (r, c) has its
            centre at (c + 0.5, r + 0.5))
    Returns (tri (H, W) int32, -1 where uncovered; bary (H, W, 3) float32).
    Degenerate (zero-area) triangles are skipped.
    """
    tri_px = np.asarray(tri_px, dtype=np.float64)
    tri_img = np.full(height * width, -1, dtype=np.int32)
    bary_img = np.zeros((height * width, 3), dtype=np.float32)
    lo = np.ceil(tri_px.min(1) - 0.5 - 1e-9).astype(np.int64)  # first texel whose centre >= min
    hi = np.floor(tri_px.max(1) - 0.5 + 1e-9).astype(np.int64)  # last texel whose centre <= max
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    size = hi - lo + 1  # (T, 2) columns, rows
    a, b, c = tri_px[:, 0], tri_px[:, 1], tri_px[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = (np.abs(area) > 1e-12) & (size > 0).all(1)
    ids = np.nonzero(keep)[0]
    ids = ids[np.argsort(size[ids, 0] * size[ids, 1], kind="stable")]
    start = 0
    while start < len(ids):
        # Grow a chunk of triangles with similar bounding boxes up to the texel budget.
        bw, bh = size[ids[start]]
        stop = start + 1
        while stop < len(ids):
            nw, nh = np.maximum([bw, bh], size[ids[stop]])
            if (stop - start + 1) * nw * nh > _CHUNK_TEXELS:
                break
            bw, bh = nw, nh
            stop += 1
        chunk = ids[start:stop]
        start = stop
        oy, ox = np.mgrid[0:bh, 0:bw]
        px = lo[chunk, 0][:, None] + ox.ravel()[None]  # (C, bw*bh)
        py = lo[chunk, 1][:, None] + oy.ravel()[None]
        cx, cy = px + 0.5, py + 0.5
        ta, tb, tc, tar = a[chunk], b[chunk], c[chunk], area[chunk][:, None]
        # Edge functions, normalized by the signed area: barycentrics of b and c.
        wb = ((cx - ta[:, :1]) * (tc[:, 1:] - ta[:, 1:]) - (cy - ta[:, 1:]) * (tc[:, :1] - ta[:, :1])) / tar
        wc = ((tb[:, :1] - ta[:, :1]) * (cy - ta[:, 1:]) - (tb[:, 1:] - ta[:, 1:]) * (cx - ta[:, :1])) / tar
        wa = 1.0 - wb - wc
        ok = (wa >= -_EDGE_EPS) & (wb >= -_EDGE_EPS) & (wc >= -_EDGE_EPS)
        ok &= (px <= hi[chunk, 0][:, None]) & (py <= hi[chunk, 1][:, None])
        rows, cols = np.nonzero(ok)
        flat = py[rows, cols] * width + px[rows, cols]
        tri_img[flat] = chunk[rows]
        bary_img[flat] = np.clip(np.stack([wa[rows, cols], wb[rows, cols], wc[rows, cols]], 1), 0, 1)
    return tri_img.reshape(height, width), bary_img.reshape(height, width, 3)


def barycentric(points: np.ndarray, tri_px: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of 2D points (N, 2) in triangles (N, 3, 2), unclamped."""
    a, b, c = tri_px[:, 0], tri_px[:, 1], tri_px[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) > 1e-12, den, 1e-12)
    wb = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    wc = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - wb - wc, wb, wc], 1)


def closest_barycentric(points: np.ndarray, tri_px: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of the point of each triangle (N, 3, 2) closest to (N, 2)."""
    w = barycentric(points, tri_px)
    best = w.copy()
    inside = (w >= 0).all(1)
    best_d = np.where(inside, 0.0, np.inf)
    # Outside: the closest point is on one of the three edges.
    for i, j in ((0, 1), (1, 2), (2, 0)):
        p, q = tri_px[:, i], tri_px[:, j]
        e = q - p
        t = np.clip(((points - p) * e).sum(1) / np.maximum((e * e).sum(1), 1e-24), 0.0, 1.0)
        d = ((p + t[:, None] * e - points) ** 2).sum(1)
        better = ~inside & (d < best_d)
        cand = np.zeros_like(w)
        cand[:, i], cand[:, j] = 1.0 - t, t
        best[better] = cand[better]
        best_d = np.where(better, d, best_d)
    return best


def triangle_uvs(template: Template) -> np.ndarray:
    """(T, 3, 2) atlas UVs of each triangle of ``template.tris`` (corner order kept)."""
    return template.uvs[triangulate(template.poly_uvs)]


def triangle_texel_mm(template: Template, tile_px: int) -> np.ndarray:
    """(T,) float32 side of one texel on each triangle's surface, mm: sqrt(3D area / UV area) / tile_px."""
    tri_uv = triangle_uvs(template)
    v = np.asarray(template.verts)[template.tris]
    area3 = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    e1, e2 = tri_uv[:, 1] - tri_uv[:, 0], tri_uv[:, 2] - tri_uv[:, 0]
    area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return (np.sqrt(area3 / np.maximum(area_uv, 1e-12)) / tile_px).astype(np.float32)


def default_gutter(tile_px: int) -> int:
    """Gutter width in texels: 8 at tile 1024, never under 2."""
    return max(2, tile_px // 128)


def texel_map(template: Template, tile_px: int, gutter_px: int | None = None) -> TexelMap:
    """The :class:`TexelMap` of ``template`` at ``tile_px`` (see :func:`build_texel_map`).

    Kept in memory per (template, tile_px, gutter_px); the four most recent are kept.
    """
    gutter_px = default_gutter(tile_px) if gutter_px is None else int(gutter_px)
    return _kept_texel_map(template, int(tile_px), gutter_px)


@functools.lru_cache(maxsize=4)  # a map at tile 1024 holds about 70 MB
def _kept_texel_map(template: Template, tile_px: int, gutter_px: int) -> TexelMap:
    return build_texel_map(template, tile_px, gutter_px)


def build_texel_map(template: Template, tile_px: int, gutter_px: int) -> TexelMap:
    """Rasterize ``template``'s UV layout into a 2 * tile_px by tile_px atlas (uncached).

    Texels covered by no island but within ``gutter_px`` texels of one (Euclidean, in pixels)
    map to the closest point of the triangle of their nearest covered texel.
    """
    if tile_px < 4:
        raise ValueError(f"tile_px must be at least 4, got {tile_px}")
    height, width = tile_px, 2 * tile_px
    tri_uv = triangle_uvs(template)
    tri_px = uv_to_pixel(tri_uv, tile_px)
    tri_img, bary_img = rasterize(tri_px, height, width)
    covered = tri_img >= 0
    if gutter_px > 0:
        dist, (ny, nx) = ndimage.distance_transform_edt(~covered, return_indices=True)
        gutter = ~covered & (dist <= gutter_px)
        gy, gx = np.nonzero(gutter)
        gtri = tri_img[ny[gy, gx], nx[gy, gx]]
        centres = np.stack([gx + 0.5, gy + 0.5], 1).astype(np.float64)
        tri_img[gy, gx] = gtri
        bary_img[gy, gx] = closest_barycentric(centres, tri_px[gtri]).astype(np.float32)
    flat = tri_img.ravel()
    index = np.nonzero(flat >= 0)[0]
    tri = flat[index]
    bary = bary_img.reshape(-1, 3)[index]
    inside = covered.ravel()[index]
    verts = np.asarray(template.verts, dtype=np.float32)
    positions = np.empty((len(tri), 3), dtype=np.float32)
    for s in range(0, len(tri), _INTERPOLATE_TEXELS):  # corners (N, 3, 3) in blocks of texels
        e = s + _INTERPOLATE_TEXELS
        positions[s:e] = np.einsum("nk,nkc->nc", bary[s:e], verts[template.tris[tri[s:e]]])
    texel_mm = triangle_texel_mm(template, tile_px)[tri]
    return TexelMap(tile_px=int(tile_px), index=index, tri=tri, bary=bary, inside=inside,
                    positions=positions, texel_mm=texel_mm)


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an atlas (H, W, C) at atlas UVs (N, 2) -> (N, C) float64.

    Clamps at the image border; UVs follow the layout above (v = 1 is row 0).
    """
    h, w = image.shape[:2]
    xy = uv_to_pixel(uv, h) - 0.5
    x0 = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, h - 2)
    fx = np.clip(xy[:, 0] - x0, 0.0, 1.0)[:, None]
    fy = np.clip(xy[:, 1] - y0, 0.0, 1.0)[:, None]
    img = np.asarray(image)  # gather first, then widen: converting a whole 2k atlas costs more than the lookup

    def at(y, x):
        return img[y, x].astype(np.float64)

    top = at(y0, x0) * (1 - fx) + at(y0, x0 + 1) * fx
    bottom = at(y0 + 1, x0) * (1 - fx) + at(y0 + 1, x0 + 1) * fx
    return top * (1 - fy) + bottom * fy


def vertex_colors(template: Template, image: np.ndarray) -> np.ndarray:
    """Per-vertex colours (V, C) sampled bilinearly from an atlas at each vertex's UVs.

    A vertex on a UV seam has several UVs; their samples are averaged. For previews with the
    vertex-colour renderer (``facegen.render``).
    """
    pairs = _vertex_uv_pairs(template)
    samples = sample_bilinear(image, template.uvs[pairs[:, 1]])
    out = np.stack([np.bincount(pairs[:, 0], weights=samples[:, c], minlength=template.n_verts)
                    for c in range(samples.shape[1])], 1)
    count = np.bincount(pairs[:, 0], minlength=template.n_verts)[:, None]
    return out / np.maximum(count, 1)


@functools.lru_cache(maxsize=4)
def _vertex_uv_pairs(template: Template) -> np.ndarray:
    """(P, 2) the distinct (vertex, uv index) pairs of a template's corners (topology only: a
    row-wise unique of 67k corners took ~50 ms per asset when done every time)."""
    tri_uv_idx = triangulate(template.poly_uvs)
    pairs = np.unique(np.stack([template.tris.ravel(), tri_uv_idx.ravel()], 1), axis=0)
    pairs.flags.writeable = False
    return pairs


def seam_pairs(template: Template, samples_per_edge: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Points on UV seams seen from both sides: (uv_a (S, 2), uv_b (S, 2)).

    A seam edge is a mesh edge shared by two triangles whose UVs for its two vertices differ;
    each such edge is sampled at ``samples_per_edge`` interior points, and the same 3D point is
    located in both triangles' UVs.
    """
    tris = np.asarray(template.tris)
    tri_uv_idx = triangulate(template.poly_uvs)
    uvs = np.asarray(template.uvs, dtype=np.float64)
    i = tris.ravel()
    j = np.roll(tris, -1, axis=1).ravel()
    ui = tri_uv_idx.ravel()
    uj = np.roll(tri_uv_idx, -1, axis=1).ravel()
    # Orient every edge from its lower to its higher vertex index.
    swap = i > j
    lo_uv = np.where(swap, uj, ui)
    hi_uv = np.where(swap, ui, uj)
    key = np.minimum(i, j) * template.n_verts + np.maximum(i, j)
    order = np.argsort(key, kind="stable")
    key, lo_uv, hi_uv = key[order], lo_uv[order], hi_uv[order]
    first = np.nonzero(key[:-1] == key[1:])[0]  # edges with two triangles
    a_lo, a_hi, b_lo, b_hi = lo_uv[first], hi_uv[first], lo_uv[first + 1], hi_uv[first + 1]
    differs = (np.abs(uvs[a_lo] - uvs[b_lo]).max(1) > 1e-9) | (np.abs(uvs[a_hi] - uvs[b_hi]).max(1) > 1e-9)
    a_lo, a_hi, b_lo, b_hi = a_lo[differs], a_hi[differs], b_lo[differs], b_hi[differs]
    t = ((np.arange(samples_per_edge) + 0.5) / samples_per_edge)[None, :, None]
    uv_a = uvs[a_lo][:, None] * (1 - t) + uvs[a_hi][:, None] * t
    uv_b = uvs[b_lo][:, None] * (1 - t) + uvs[b_hi][:, None] * t
    return uv_a.reshape(-1, 2), uv_b.reshape(-1, 2)


def preview_mesh(template: Template, levels: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A finer copy of the template for vertex-colour previews of an atlas.

    Each level splits every triangle into four at its edge midpoints; a midpoint is placed by
    Phong tessellation (Boubekeur and Alexa 2008, blend 0.75) so the surface stays smooth.
    Returns (verts (V', 3) mm, tris (T', 3), corner_uvs (T', 3, 2) atlas UVs of each corner).
    """
    from ..meshops.normals import vertex_normals

    verts = np.asarray(template.verts, dtype=np.float64)
    tris = np.asarray(template.tris, dtype=np.int64)
    corner_uvs = triangle_uvs(template)
    for _ in range(levels):
        normals = vertex_normals(verts, tris).astype(np.float64)
        ends = np.stack([tris, np.roll(tris, -1, axis=1)], -1).reshape(-1, 2)  # edges ab, bc, ca
        key = np.sort(ends, axis=1)
        uniq, inverse = np.unique(key, axis=0, return_inverse=True)
        i, j = uniq[:, 0], uniq[:, 1]
        mid = 0.5 * (verts[i] + verts[j])

        def onto_plane(q, k):
            return q - ((q - verts[k]) * normals[k]).sum(1, keepdims=True) * normals[k]

        phong = 0.5 * (onto_plane(mid, i) + onto_plane(mid, j))
        mid_index = len(verts) + inverse.reshape(-1, 3)  # (T, 3): midpoints of ab, bc, ca
        verts = np.concatenate([verts, 0.25 * mid + 0.75 * phong])
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = mid_index[:, 0], mid_index[:, 1], mid_index[:, 2]
        tris = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
        ua, ub, uc = corner_uvs[:, 0], corner_uvs[:, 1], corner_uvs[:, 2]
        uab, ubc, uca = 0.5 * (ua + ub), 0.5 * (ub + uc), 0.5 * (uc + ua)
        corner_uvs = np.concatenate([np.stack(t, 1) for t in ((ua, uab, uca), (uab, ub, ubc), (uca, ubc, uc),
                                                              (uab, ubc, uca))])
    return verts, tris, corner_uvs


def preview_colors(n_verts: int, tris: np.ndarray, corner_uvs: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Per-vertex colours (V', C) of a :func:`preview_mesh`: the atlas sampled at every triangle
    corner's UVs, averaged per vertex (a vertex on a seam has several)."""
    samples = sample_bilinear(image, corner_uvs.reshape(-1, 2))
    out = np.zeros((n_verts, samples.shape[1]))
    np.add.at(out, tris.ravel(), samples)
    return out / np.maximum(np.bincount(tris.ravel(), minlength=n_verts), 1)[:, None]


@functools.lru_cache(maxsize=4)
def _seam_texels(template: Template, tile_px: int):
    """Seam points of ``seam_pairs`` sampled about every half texel at this size:
    (uv_a, uv_b, flat texel index of each side), kept per (template, size)."""
    # Two samples per edge sit half an edge apart: the longest seam edge in texels sets the density.
    quarter = uv_to_pixel(seam_pairs(template, samples_per_edge=2)[0].reshape(-1, 2, 2), tile_px)
    edge_px = 2.0 * np.linalg.norm(quarter[:, 1] - quarter[:, 0], axis=1).max(initial=1.0)
    n = int(np.clip(np.ceil(4 * edge_px), 4, 64))
    uv_a, uv_b = seam_pairs(template, samples_per_edge=n)
    w = 2 * tile_px
    idx = []
    for uv in (uv_a, uv_b):
        xy = np.floor(uv_to_pixel(uv, tile_px)).astype(np.int64)
        idx.append(np.clip(xy[:, 1], 0, tile_px - 1) * w + np.clip(xy[:, 0], 0, w - 1))
    return uv_a, uv_b, idx[0], idx[1]


@functools.lru_cache(maxsize=8)  # blend_seams uses three sigmas per size
def _seam_kernel(template: Template, tile_px: int, sigma: float):
    """Gaussian weights from the seam texels to every texel within 2.5 sigma of one:
    (band flat indices (B,), K (B, S) CSR, seam texels' rows in the band (S,), and for each
    seam point of each side its seam-texel column (ja, jb)). Kept per (template, size, sigma)."""
    from scipy import sparse
    from scipy.spatial import cKDTree

    w = 2 * tile_px
    _, _, ia, ib = _seam_texels(template, tile_px)
    seams, inverse = np.unique(np.concatenate([ia, ib]), return_inverse=True)
    ja, jb = inverse[: len(ia)], inverse[len(ia):]
    r = 2.5 * sigma
    seam_rc = np.stack(np.divmod(seams, w), 1).astype(np.float64)
    mask = np.zeros((tile_px, w), bool)
    mask.flat[seams] = True
    disk = np.hypot(*np.mgrid[-int(r):int(r) + 1, -int(r):int(r) + 1]) <= r
    band = np.flatnonzero(ndimage.binary_dilation(mask, structure=disk))
    band_rc = np.stack(np.divmod(band, w), 1).astype(np.float64)
    dist = cKDTree(band_rc).sparse_distance_matrix(cKDTree(seam_rc), r, output_type="coo_matrix")
    weights = np.exp(-0.5 * (dist.data / sigma) ** 2)
    # Distance 0 (a seam texel to itself) is not stored by the sparse distance matrix: add it.
    rows = np.concatenate([dist.row, np.searchsorted(band, seams)])
    cols = np.concatenate([dist.col, np.arange(len(seams))])
    vals = np.concatenate([weights, np.ones(len(seams))])
    K = sparse.csr_matrix((vals.astype(np.float32), (rows, cols)), shape=(len(band), len(seams)))
    return band, K, np.searchsorted(band, seams), ja, jb


def blend_seams(image: np.ndarray, template: Template, sigma_px: float | None = None, passes: int = 3) -> np.ndarray:
    """Make an atlas's colour continuous across UV seams, where one surface edge appears in two
    places of the atlas: at every seam point both sides are pulled to their mean, and the
    correction fades out into each island over about 2 sigma (default tile_px / 256 texels).
    Each further pass fixes what the last one left, with half its sigma.

    A network (the texture GAN, the upscaler) sees each island on its own and does not know
    which island edges meet on the surface; procedural maps are continuous by construction and
    barely change. The correction is a normalized Gaussian convolution of the seam points'
    corrections, evaluated only on the texels near a seam (sparse, cached per size).
    image (H, 2H, C) float -> same shape, float32.
    """
    h, w = image.shape[:2]
    sigma = float(sigma_px) if sigma_px else max(1.0, h / 256)
    uv_a, uv_b, _, _ = _seam_texels(template, int(h))
    img = np.array(image, np.float32)
    flat = img.reshape(h * w, -1)
    for k in range(passes):
        band, K, seam_rows, ja, jb = _seam_kernel(template, int(h), max(0.7, sigma / 2 ** k))
        ca, cb = sample_bilinear(img, uv_a), sample_bilinear(img, uv_b)
        mid = 0.5 * (ca + cb)
        n = K.shape[1]
        corr = np.zeros((n, flat.shape[1]), np.float64)
        weight = np.zeros(n, np.float64)
        for j, side in ((ja, ca), (jb, cb)):
            np.add.at(corr, j, mid - side)
            np.add.at(weight, j, 1.0)
        c_band, w_band = K @ corr, K @ weight
        at_seam = np.percentile(w_band[seam_rows], 10)
        fade = np.clip(w_band / max(at_seam, 1e-12), 0.0, 1.0)
        flat[band] += (c_band / np.maximum(w_band, 1e-12)[:, None] * fade[:, None]).astype(np.float32)
    return img
