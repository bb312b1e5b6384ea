"""How the default segmentation (parts.yaml) was made, and how to make it again.

The parts are drawn as polygons on the kit's face UV tile (u, v in [0, 1], which is close to
a frontal unwrap: see docs/parts.md), for the subject's right half; the left half is their
mirror image. Head-and-neck tile vertices are scalp and neck, except the two small islands
behind the ears, which are ear. The result is then made exactly mirror-symmetric, stray
islands join their neighbours, and ragged boundaries are smoothed by a majority vote.

    python -m facegen.template.segment --src ../shared/ICT-FaceKit --out facegen/template/parts.yaml

parts.yaml is the source of truth; edit it by hand or change the polygons here and rerun.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.sparse.csgraph import connected_components

from ..io import kit
from . import adjacency, ict_skin_mesh, mirror_map
from .parts import Parts, save_parts

PART_ORDER = ("forehead", "eyes", "ears", "nose", "cheeks", "mouth", "chin", "scalp_neck")
PAIRED = {"eyes", "ears", "cheeks"}

# Right half of the face tile, u <= 0.5 (u = 0.52 reaches over the midline). Earlier
# entries win where polygons overlap. Landmark UVs for reference: brows v 0.80-0.81,
# eye corners v 0.71-0.72, nose tip v 0.61, nostrils v 0.54, mouth corners (0.39, 0.44),
# lower lip v 0.36, chin (0.5, 0.28), jaw 0-5 from (0.14, 0.71) to (0.28, 0.30).
UV_POLYGONS: dict[str, list[tuple[float, float]]] = {
    "nose": [(0.52, 0.77), (0.465, 0.77), (0.455, 0.69), (0.445, 0.655), (0.425, 0.615), (0.40, 0.575),
             (0.395, 0.545), (0.415, 0.528), (0.45, 0.525), (0.52, 0.525)],
    "eyes": [(0.465, 0.79), (0.40, 0.797), (0.33, 0.797), (0.27, 0.785), (0.235, 0.76), (0.23, 0.715),
             (0.25, 0.68), (0.30, 0.655), (0.37, 0.648), (0.43, 0.66), (0.46, 0.69)],
    "mouth": [(0.52, 0.525), (0.45, 0.525), (0.415, 0.528), (0.38, 0.52), (0.345, 0.49), (0.325, 0.44),
              (0.335, 0.385), (0.37, 0.35), (0.42, 0.335), (0.52, 0.33)],
    "chin": [(0.52, 0.33), (0.42, 0.335), (0.37, 0.35), (0.335, 0.385), (0.30, 0.35), (0.275, 0.30),
             (0.29, 0.245), (0.36, 0.215), (0.52, 0.20)],
    "ears": [(-0.1, 0.44), (0.105, 0.44), (0.105, 0.70), (-0.1, 0.70)],
    "cheeks": [(0.105, 0.44), (0.105, 0.725), (0.17, 0.735), (0.23, 0.72), (0.30, 0.66), (0.46, 0.66),
               (0.46, 0.5), (0.36, 0.40), (0.31, 0.26), (0.25, 0.27), (0.19, 0.345), (0.165, 0.44)],
    "forehead": [(0.17, 0.72), (0.23, 0.72), (0.27, 0.785), (0.33, 0.797), (0.40, 0.797), (0.465, 0.79),
                 (0.465, 0.77), (0.52, 0.77), (0.52, 1.01), (0.22, 1.01), (0.17, 0.85)],
}
EAR_ISLAND_MAX_UVS = 200  # head-tile UV islands smaller than this are the backs of the ears


def inside_polygon(points: np.ndarray, polygon) -> np.ndarray:
    """Even-odd test. points (N, 2), polygon (M, 2) -> (N,) bool."""
    poly = np.asarray(polygon, dtype=np.float64)
    x, y = points[:, 0], points[:, 1]
    result = np.zeros(len(points), dtype=bool)
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0)):
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = (x2 - x1) * (y - y1) / (y2 - y1) + x1
        result ^= crosses & (x < x_at)
    return result


def vertex_uvs(polys: np.ndarray, poly_uvs: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """One UV per vertex, preferring the face tile where a vertex sits on the tile seam."""
    out = np.full((polys.max() + 1, 2), np.inf)
    for k in range(polys.shape[1]):
        ok = polys[:, k] >= 0
        uv = uvs[poly_uvs[ok, k]]
        v = polys[ok, k]
        better = uv[:, 0] < out[v, 0]
        out[v[better]] = uv[better]
    return out


def _uv_islands(poly_uvs: np.ndarray, n_uvs: int) -> np.ndarray:
    from . import adjacency as _adj

    _, labels = connected_components(_adj(poly_uvs, n_uvs), directed=False)
    return labels


def segment(mesh, mirror: np.ndarray, adj) -> np.ndarray:
    """Per-vertex part ids (indices into PART_ORDER) for the ICT skin."""
    n = len(mesh.verts)
    uv = vertex_uvs(mesh.polys, mesh.poly_uvs, mesh.uvs)
    face_tile = uv[:, 0] < 1
    half = np.stack([np.minimum(uv[:, 0], 1 - uv[:, 0]), uv[:, 1]], 1)
    ids = np.full(n, PART_ORDER.index("scalp_neck"))
    done = ~face_tile
    for name, polygon in UV_POLYGONS.items():
        hit = ~done & inside_polygon(half, polygon)
        ids[hit] = PART_ORDER.index(name)
        done |= hit
    labels = _uv_islands(mesh.poly_uvs, len(mesh.uvs))
    sizes = np.bincount(labels[np.unique(mesh.poly_uvs)], minlength=labels.max() + 1)
    for island in np.nonzero((sizes > 0) & (sizes < EAR_ISLAND_MAX_UVS))[0]:
        members = np.isin(mesh.poly_uvs, np.nonzero(labels == island)[0]).any(1)
        verts = np.unique(mesh.polys[members])
        ids[verts[~face_tile[verts]]] = PART_ORDER.index("ears")
    right = mesh.verts[:, 0] <= 0
    ids[~right] = ids[mirror[~right]]
    ids = _smooth(ids, adj, mirror, right)
    return _join_islands(ids, adj, mirror, right)


def _neighbour_vote(ids: np.ndarray, adj) -> tuple[np.ndarray, np.ndarray]:
    onehot = np.zeros((len(ids), len(PART_ORDER)))
    onehot[np.arange(len(ids)), ids] = 1
    votes = adj @ onehot
    return votes.argmax(1), votes.max(1) / np.maximum(votes.sum(1), 1)


def _smooth(ids, adj, mirror, right, rounds: int = 3):
    for _ in range(rounds):
        best, share = _neighbour_vote(ids, adj)
        flip = right & (share > 0.6) & (best != ids)
        ids = ids.copy()
        ids[flip] = best[flip]
        ids[~right] = ids[mirror[~right]]
    return ids


def _join_islands(ids, adj, mirror, right, rounds: int = 20):
    for _ in range(rounds):
        changed = False
        for k, name in enumerate(PART_ORDER):
            idx = np.nonzero(ids == k)[0]
            _, comp = connected_components(adj[idx][:, idx], directed=False)
            keep = np.argsort(np.bincount(comp))[::-1][: 2 if name in PAIRED else 1]
            stray = idx[~np.isin(comp, keep)]
            if stray.size:
                onehot = np.zeros((len(ids), len(PART_ORDER)))
                onehot[np.arange(len(ids)), ids] = 1
                onehot[:, k] = 0
                votes = adj[stray] @ onehot
                ids = ids.copy()
                ids[stray] = votes.argmax(1)
                changed = True
        ids[~right] = ids[mirror[~right]]
        if not changed:
            break
    return ids


def build_parts(src=None) -> Parts:
    folder = kit.find_kit(src)
    mesh = ict_skin_mesh(folder)
    mirror, _ = mirror_map(mesh.verts)
    if mirror is None:
        raise RuntimeError("the kit's skin is not mirror-symmetric; cannot segment")
    ids = segment(mesh, mirror, adjacency(mesh.polys, len(mesh.verts)))
    return Parts(names=PART_ORDER, paired=tuple(n in PAIRED for n in PART_ORDER), part_ids=ids)


HEADER = """facegen default part segmentation of the ICT-FaceKit skin (vertices 0-11247).
Made by `python -m facegen.template.segment` (see that module and docs/parts.md); edit freely.
Order = order of the model's 8-dim sub-latents. Paired parts are two mirror-image pieces."""


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", help="ICT-FaceKit folder")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    parts = build_parts(args.src)
    save_parts(args.out, parts, HEADER)
    for k, name in enumerate(parts.names):
        print(f"{name:12s} {int((parts.part_ids == k).sum()):6d} vertices")


if __name__ == "__main__":
    main()
