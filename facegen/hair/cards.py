"""Hair cards: strips of quads grown from roots on the scalp along a style's flow field.

A style's roots are decided once on the template (``hair_topology``: a skin triangle and
barycentric weights each, area-weighted over the style's hair region, a fixed draw), so every head
of a style has the same cards in the same order (one topology: one layout, its LODs and morph
targets carry over). ``grow_cards`` places them on one head's skin:

1. the root is the barycentric point of the head's own skin triangle, lifted ``lift_mm`` along
   the skin normal there;
2. each next row steps ``length / segments`` along the flow: away from the style's origin (or toward the
   tie point), with ``gravity`` of "down" mixed in, projected onto the scalp's tangent plane at
   the nearest skin vertex, then pushed out along that vertex's normal to at least the row's
   height (``lift + row * layer``) above the skin;
3. the row's two card vertices are the centre +- half the width along the scalp tangent across
   the flow (the width tapers to half at the tip), and are pushed out of the skin the same way
   (twice, to at least MIN_CLEARANCE_MM: the nearest vertex's plane is a fast stand-in for the
   skin, exact on a convex scalp, a little off where it curves inward, by the ears and the nape).

``skin_depths`` is the exact check: the depth of points inside the skin, from the closest point
on the skin's triangles and the interpolated vertex normal there.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core.errors import BadInputError
from ..core.head import Component
from ..meshops.normals import unit_normals
from .styles import MAX_DENSITY, MIN_DENSITY, Style, hairline_height

HAIR_PARTS = ("forehead", "scalp_neck")  # the template parts hair grows on
ATLAS_COLUMNS = 8  # the strand map holds this many card textures side by side
MIN_CLEARANCE_MM = 0.5
EAR_CLEARANCE_MM = 12.0
FOLD_MM = 15.0  # skin this close to an ear is where card points are checked exactly
NEAR_SKIN_MM = 25.0  # a head's skin vertex nearest a card point is searched among those this close on the template  # hair roots keep this far from the ears  # every card vertex ends at least this far outside the skin (by the fast check)


@dataclass(frozen=True, eq=False)
class HairTopology:
    """One style's cards at one density, the same for every head.

    style:      the Style
    density:    the card count's factor
    root_tris:  (C,) skin triangles (template.tris rows) of the roots; ``root_bary`` (C, 3),
                ``root_corners`` (C, 3) those triangles' skin vertices
    tail:       (C,) True for the cards hanging from a tie point (rooted at the tie, not the skin)
    tail_angle: (C,) where a tail card sits around the tie (radians)
    polys:      (F, 4) quads into the hair's own vertices, ``uvs`` (U, 2), ``poly_uvs`` (F, 4)
    refs:       per push-out of grow_cards, the skin vertex each point reads (from the growth on
                the template)
    near_skin:  the skin vertices within NEAR_SKIN_MM of a card point on the template: where the
                final push-outs search
    fold_tris:  the skin triangles within FOLD_MM of the ears: card points near them are checked
                exactly
    """

    style: Style
    density: float
    root_tris: np.ndarray
    root_bary: np.ndarray
    root_corners: np.ndarray
    tail: np.ndarray
    tail_angle: np.ndarray
    polys: np.ndarray
    uvs: np.ndarray
    poly_uvs: np.ndarray
    refs: tuple[np.ndarray, ...] = ()
    near_skin: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    fold_tris: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def n_verts(self) -> int:
        return len(self.root_tris) * 2 * (self.style.segments + 1)

    def component(self, offset: int) -> Component:
        """The hair as a head Component whose vertices start at head vertex ``offset``; its
        ``poly_index`` is each quad's card (cards are what a LOD or a preview thins out)."""
        polys = self.polys + offset
        card = np.arange(len(polys), dtype=np.int64) // self.style.segments
        return Component("hair", "hair", card, polys, self.uvs, self.poly_uvs, (offset, offset + self.n_verts - 1),
                         False)


def hair_region(template, style: Style) -> np.ndarray:
    """(V,) bool template vertices hair grows on: the scalp and forehead parts above the
    style's hairline, EAR_CLEARANCE_MM or more from the ears."""
    v = np.asarray(template.verts, dtype=np.float64)
    names = list(template.parts.names)
    part_ok = np.isin(np.asarray(template.part_ids), [names.index(p) for p in HAIR_PARTS if p in names])
    azimuth = np.degrees(np.arctan2(v[:, 0], v[:, 2]))
    region = part_ok & (v[:, 1] >= hairline_height(style, azimuth))
    if "ears" in names:  # no roots in the fold where an ear meets the head (cards would dip into it)
        from scipy.spatial import cKDTree

        ears = v[np.asarray(template.part_ids) == names.index("ears")]
        region &= cKDTree(ears).query(v, distance_upper_bound=EAR_CLEARANCE_MM)[0] > EAR_CLEARANCE_MM
    return region


def hair_topology(template, style: Style, density: float = 1.0) -> HairTopology:
    """The cards of ``style`` at ``density`` on ``template`` (a fixed draw: the same every call)."""
    if not MIN_DENSITY <= density <= MAX_DENSITY:
        raise BadInputError(f"must be between {MIN_DENSITY} and {MAX_DENSITY}, got {density}", key="hair.density")
    tris = np.asarray(template.tris, dtype=np.int64)
    v = np.asarray(template.verts, dtype=np.float64)
    inside = hair_region(template, style)[tris].all(1)
    if not inside.any():
        raise BadInputError(f"the template has no scalp for the hairstyle '{style.name}'", key="hair.style")
    cand = np.nonzero(inside)[0]
    area = np.linalg.norm(np.cross(v[tris[cand, 1]] - v[tris[cand, 0]], v[tris[cand, 2]] - v[tris[cand, 0]]), axis=1)
    rng = np.random.default_rng([0x4841, len(style.name), sum(map(ord, style.name)), int(round(density * 1000))])
    n_scalp = max(1, int(round(style.cards * density)))
    root_tris = cand[rng.choice(len(cand), n_scalp, p=area / area.sum())]
    bary = rng.dirichlet((2.0, 2.0, 2.0), n_scalp)
    n_tail = int(round(style.tail * density)) if style.tie is not None else 0
    root_tris = np.concatenate([root_tris, np.zeros(n_tail, np.int64)])
    bary = np.concatenate([bary, np.full((n_tail, 3), 1 / 3)])
    tail = np.r_[np.zeros(n_scalp, bool), np.ones(n_tail, bool)]
    tail_angle = np.r_[np.zeros(n_scalp), rng.uniform(0, 2 * np.pi, n_tail)]
    s = style.segments
    n = len(root_tris)
    # card c, row r, side k (0 left, 1 right): vertex c * 2 (s + 1) + 2 r + k
    base = (np.arange(n) * 2 * (s + 1))[:, None] + 2 * np.arange(s)[None, :]
    polys = np.stack([base, base + 2, base + 3, base + 1], -1).reshape(-1, 4)  # counter-clockwise seen from outside
    col = np.arange(n) % ATLAS_COLUMNS
    u0, u1 = col / ATLAS_COLUMNS, (col + 1) / ATLAS_COLUMNS
    rows = np.arange(s + 1) / s  # v = 0 at the root, 1 at the tip
    grid = np.empty((n, s + 1, 2, 2))
    grid[:, :, 0, 0] = u0[:, None] + 0.5 / 256
    grid[:, :, 1, 0] = u1[:, None] - 0.5 / 256
    grid[:, :, :, 1] = np.clip(rows, 0.5 / 256, 1 - 0.5 / 256)[None, :, None]
    corners = tris[root_tris]
    uvs = grid.reshape(-1, 2)
    for a in (polys, root_tris, bary, corners, tail, tail_angle, uvs):
        a.flags.writeable = False
    topo = HairTopology(style, float(density), root_tris, bary, corners, tail, tail_angle, polys, uvs, polys)
    record: list[np.ndarray] = []
    cards = grow_cards(topo, v, tris, search=True, record=record)
    from scipy.spatial import cKDTree

    near_skin = np.nonzero(cKDTree(cards).query(v, distance_upper_bound=NEAR_SKIN_MM)[0] <= NEAR_SKIN_MM)[0]
    fold_tris = np.zeros(0, np.int64)
    names = list(template.parts.names)
    if "ears" in names:
        ears = v[np.asarray(template.part_ids) == names.index("ears")]
        close = cKDTree(ears).query(v, distance_upper_bound=FOLD_MM)[0] <= FOLD_MM
        fold_tris = np.nonzero(close[tris].any(1))[0]
    for a in (*record, near_skin, fold_tris):
        a.flags.writeable = False
    return dataclasses.replace(topo, refs=tuple(record[: style.segments]), near_skin=near_skin, fold_tris=fold_tris)


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.where(n > 1e-12, n, 1.0)


def grow_cards(topo: HairTopology, skin_verts, skin_tris, *, search: bool = False,
               record: list | None = None) -> np.ndarray:
    """(topo.n_verts, 3) mm: the cards of ``topo`` on the skin (skin_verts (V, 3) mm, skin_tris
    the template's triangles).

    Each push-out of a card's centre row reads a skin vertex near the point: the one the same
    point had nearest when the cards were grown on the template (``topo.refs``: a fixed choice, no
    search per head), or with ``search`` (or no refs) the nearest by a k-d tree; ``record``
    collects those choices. The card vertices' final push-outs always search."""
    st = topo.style
    skin = np.asarray(skin_verts, dtype=np.float64)
    tris = np.asarray(skin_tris, dtype=np.int64)
    normals = unit_normals(skin, tris)
    refs = iter(topo.refs if topo.refs and not search else ())
    subset = topo.near_skin if len(topo.near_skin) and not search else np.arange(len(skin))
    tree = None

    def push_out(p: np.ndarray, height, fixed: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(p moved out along a near skin vertex's normal to ``height`` above it, that vertex)."""
        nonlocal tree
        near = next(refs, None) if fixed else None
        if near is None:
            if tree is None:
                from scipy.spatial import cKDTree

                tree = cKDTree(skin[subset])
            near = subset[tree.query(p)[1]]
        if record is not None:
            record.append(np.asarray(near, np.int64))
        h = np.einsum("ij,ij->i", p - skin[near], normals[near])
        return p + np.maximum(0.0, height - h)[:, None] * normals[near], near

    corners = topo.root_corners
    root = np.einsum("ij,ijk->ik", topo.root_bary, skin[corners])
    n_root = _unit(np.einsum("ij,ijk->ik", topo.root_bary, normals[corners]))
    near = corners[np.arange(len(corners)), topo.root_bary.argmax(1)]  # the root's nearest corner, near enough
    down = np.array([0.0, -1.0, 0.0])
    tail = topo.tail
    if st.tie is not None:
        tie = np.asarray(st.tie, dtype=np.float64)
        # tail cards hang from a ring around the tie, their "normal" pointing out of the ring
        a = topo.tail_angle[tail]
        ring = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], 1)
        root[tail] = tie + 6.0 * ring
        n_root[tail] = ring
    seg = np.where(tail, st.tail_length_mm, st.length_mm)[:, None] / st.segments
    rows = [root + st.lift_mm * n_root]
    row_normals = [n_root]
    for r in range(1, st.segments + 1):
        p = rows[-1]
        if st.tie is not None:
            flow = _unit(tie - p)
            flow[tail] = _unit(down + 0.15 * n_root[tail])
        else:
            flow = _unit(_unit(p - np.asarray(st.origin)) + st.gravity * down)
        n_here = normals[near]  # the skin vertex nearest the row before (from its push-out)
        tangent = _unit(flow - np.einsum("ij,ij->i", flow, n_here)[:, None] * n_here)
        step = np.where(tail[:, None], flow, tangent) * seg
        if st.tie is not None:  # the scalp cards stop at the tie instead of passing it
            left = np.linalg.norm(tie - p, axis=1)[:, None]
            step = np.where(tail[:, None], step, step * np.minimum(1.0, left / seg))
        p, near = push_out(p + step, st.lift_mm + r * st.layer_mm)
        rows.append(p)
        row_normals.append(np.where(tail[:, None], n_root, normals[near]))
    centre = np.stack(rows, 1)  # (C, S + 1, 3)
    along = np.gradient(centre, axis=1)
    side = _unit(np.cross(np.stack(row_normals, 1), along))
    width = st.width_mm * (1.0 - 0.5 * np.arange(st.segments + 1) / st.segments)
    half = 0.5 * width[None, :, None] * side
    cards = np.stack([centre - half, centre + half], 2).reshape(-1, 3)
    height = np.tile(np.repeat(st.lift_mm + np.arange(st.segments + 1) * st.layer_mm, 2), len(topo.root_tris))
    height = np.maximum(MIN_CLEARANCE_MM, 0.5 * height)
    # The card vertices themselves against this head's own nearest vertices (a search: where a head
    # differs most from the template, at the nape and shoulders under long hair, a fixed choice
    # can be several mm off); the second pass settles a vertex the first pushed toward a bump.
    cards, near = push_out(cards, height, fixed=False)
    h = np.einsum("ij,ij->i", cards - skin[near], normals[near])
    cards = cards + np.maximum(0.0, height - h)[:, None] * normals[near]
    if len(topo.fold_tris):
        # Where the skin folds (behind the ears) a vertex's plane is no stand-in for it: those
        # card points are measured against the fold's triangles exactly and moved out along the
        # normal there to MIN_CLEARANCE_MM.
        fold = np.zeros(len(skin), bool)
        fold[tris[topo.fold_tris]] = True
        pick = np.nonzero(fold[near])[0]
        if len(pick):
            depth, n = _closest(cards[pick], skin, tris[topo.fold_tris], normals)
            cards[pick] += np.maximum(0.0, depth + MIN_CLEARANCE_MM)[:, None] * n
    return cards


def skin_depths(points, skin_verts, skin_tris, *, candidates: int = 12) -> np.ndarray:
    """(N,) how far each point lies inside the skin, mm (<= 0 outside): the closest point on the
    skin's triangles (exact among the ``candidates`` nearest by centroid), the side from the
    vertex normals interpolated there."""
    skin = np.asarray(skin_verts, dtype=np.float64)
    tris = np.asarray(skin_tris, dtype=np.int64)
    return _closest(np.asarray(points, dtype=np.float64), skin, tris, unit_normals(skin, tris), candidates)[0]


def _closest(p: np.ndarray, skin: np.ndarray, tris: np.ndarray, normals: np.ndarray,
             candidates: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(depth (N,) as skin_depths, unit normal (N, 3) at each point's closest skin point)."""
    from scipy.spatial import cKDTree

    from ..meshops.geometry import closest_point_barycentric

    xyz = skin[tris]
    k = min(candidates, len(tris))
    _, near = cKDTree(xyz.mean(1)).query(p, k=k)
    near = np.asarray(near).reshape(len(p), k)
    flat = near.reshape(-1)
    q = np.repeat(p, k, axis=0)
    w = closest_point_barycentric(q, xyz[flat, 0], xyz[flat, 1], xyz[flat, 2])
    c = np.einsum("ij,ijk->ik", w, xyz[flat])
    dist = np.linalg.norm(c - q, axis=1).reshape(len(p), k)
    best = dist.argmin(1)
    pick = np.arange(len(p)) * k + best
    n = _unit(np.einsum("ij,ijk->ik", w[pick], normals[tris[flat[pick]]]))
    side = np.einsum("ij,ij->i", p - c[pick], n)
    d = dist[np.arange(len(p)), best]
    return np.where(side < 0, d, -d), n
