"""How the latency of one vertex-drag edit (thesis eq. 2.7) grows with the template's vertex count.

    .venv/bin/python benchmarks/edit_scaling.py --out benchmarks/results/edit_scaling.json \
        [--repeats 10] [--threads 2] [--sizes decimated,template,subdivided] \
        [--solvers local,local_new_face,adam] [--fc block] [--part-dims 14,13,17,10,10,12,5,47] [--note TEXT]

The Editing issue asks for latency that grows at most linearly with the vertex count (the
thesis: 1.5 s at 3x the vertices). Measured here on three versions of the ICT template:
- ``decimated``: level 1 of the template's own mesh hierarchy (quadric edge collapse, ~0.5x
  vertices, triangles; it is not mirror symmetric, so the handle pair is a vertex and the
  vertex nearest its reflection, given as two plain handles);
- ``template``: the ICT skin itself (11,248 vertices, quads);
- ``subdivided``: one level of linear quad subdivision (edge midpoints and face centres,
  ~4x vertices); the original vertices keep their indices, and the mesh stays symmetric.
Each size gets a part VAE of the default model's architecture with random weights (latency
depends on the layer sizes, sparse matrices and, for the block FC, on which coarse vertices
each block covers: not on trained values): by default the block first layer (``--fc block``,
10 mm band) with the default model's sub-latent sizes (``--part-dims``); ``--fc dense
--part-dims 8,8,8,8,8,8,8,8`` is the thesis's (the shipped model's) decoder. The mesh
hierarchies are cached under ~/.cache/facegen by content hash (the time to get them is
reported, with whether they came from the cache). One edit is ``facegen.shape.edit.edit``: a
mirrored handle pair at the left mouth corner moved by (1.5, 1.0, 2.0) mm, only the mouth
part's sub-latent free, per solver of ``--solvers``: ``local`` (the face's activations and
Jacobian kept between calls, as in a drag), ``local_new_face`` (those emptied before every
edit), ``adam`` (50 iterations), ``lm``. Times are of the whole edit call; after one warm-up per
size, sizes and solvers are interleaved across repeats (machine speed drifts). Reported per
solver: median / min ms per size, ms per 1k vertices, a least-squares fit ms = a + b * n_verts,
the log-log growth exponent, whether each latency ratio is at most the vertex-count ratio, and
the mouth mask's supports per level.

On a machine whose cores are busy, use ``--threads 1``: with 2 threads each parallel op waits
for a time slice, and every size then takes the same ~25 s per edit.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from common import machine_info  # noqa: E402
from scipy.spatial import cKDTree

from facegen.meshops.hierarchy import WHOLE, cache_key, cache_path, hierarchy_for_template, part_hierarchies
from facegen.shape.edit import EditOptions, Handle, edit, fast_editor
from facegen.shape.partvae import ShapeModelConfig, build_model
from facegen.template import _assemble, load_template, poly_parts
from facegen.template.parts import Parts

LANDMARK = "mouth_corner_left"
DISPLACEMENT = (1.5, 1.0, 2.0)
REFLECT = np.array([-1.0, 1.0, 1.0])
SIZES = ("decimated", "template", "subdivided")


# ---- derived templates -------------------------------------------------------------------

def _corner_edges(polys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (face, corner i): corner i's index, the next corner's, and whether corner i exists."""
    n = (polys >= 0).sum(1)
    corner = np.arange(polys.shape[1])[None, :]
    valid = corner < n[:, None]
    nxt = np.take_along_axis(polys, (corner + 1) % n[:, None], axis=1)
    return polys, nxt, valid


def _midpoints(polys: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges of padded polygons: (E, 2) endpoints and the (F, 4) edge id of each corner's
    edge (corner i to corner i + 1; -1 where the corner is padding). New ids start at n_points."""
    a, b, valid = _corner_edges(polys)
    pairs = np.stack([np.minimum(a, b), np.maximum(a, b)], -1)[valid]
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    edge_of = np.full(polys.shape, -1, dtype=np.int64)
    edge_of[valid] = n_points + inverse.ravel()
    return edges, edge_of


def _split_faces(polys: np.ndarray, edge_of: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Each n-gon -> n quads (corner, its edge's midpoint, centre, previous edge's midpoint)."""
    n = (polys >= 0).sum(1)
    out = []
    for i in range(polys.shape[1]):
        has = i < n
        prev = np.take_along_axis(edge_of, ((i - 1) % n)[:, None], axis=1)[:, 0]
        quad = np.stack([polys[:, i], edge_of[:, i], centre, prev], 1)
        out.append(np.where(has[:, None], quad, -2))
    quads = np.stack(out, 1).reshape(-1, 4)  # face-major: a face's children stay together
    return quads[quads[:, 0] != -2]


def subdivide(t):
    """One level of linear (midpoint) subdivision of a template; originals keep their indices.

    Vertices: originals, then edge midpoints, then face centres. An edge midpoint takes the
    lower part id of its two ends, a face centre its face's majority part (``poly_parts``): both
    rules are mirror invariant, so the segmentation stays symmetric. UVs are subdivided alike.
    """
    v, polys = t.n_verts, t.polys
    edges, edge_of = _midpoints(polys, v)
    n_corner = (polys >= 0).sum(1)
    first_centre = v + len(edges)
    centre = first_centre + np.arange(len(polys))
    safe = np.where(polys >= 0, polys, 0)
    centres = (t.verts[safe] * (polys >= 0)[..., None]).sum(1) / n_corner[:, None]
    verts = np.concatenate([t.verts, t.verts[edges].mean(1), centres])
    new_polys = _split_faces(polys, edge_of, centre)

    uv_edges, uv_edge_of = _midpoints(t.poly_uvs, len(t.uvs))
    uv_centre = len(t.uvs) + len(uv_edges) + np.arange(len(polys))
    safe_uv = np.where(t.poly_uvs >= 0, t.poly_uvs, 0)
    uv_centres = (t.uvs[safe_uv] * (t.poly_uvs >= 0)[..., None]).sum(1) / n_corner[:, None]
    uvs = np.concatenate([t.uvs, t.uvs[uv_edges].mean(1), uv_centres])
    new_poly_uvs = _split_faces(t.poly_uvs, uv_edge_of, uv_centre)

    ids = t.part_ids
    part_ids = np.concatenate([ids, np.minimum(ids[edges[:, 0]], ids[edges[:, 1]]), poly_parts(t)])
    parts = Parts(names=t.parts.names, paired=t.parts.paired, part_ids=part_ids.astype(np.int64))
    return _assemble(f"{t.name}-subdivided", verts, new_polys, uvs, new_poly_uvs, parts, dict(t.landmarks))


def decimated(t):
    """Level 1 of the template's mesh hierarchy as a (triangle) template.

    Its vertices are original template vertices (``kept``), so parts and UVs carry over (each
    vertex takes the UV of one of its corners); a landmark moves to the nearest kept vertex.
    """
    h = hierarchy_for_template(t)
    level = h.levels[1]
    kept = h.down[0].indices.astype(np.int64)  # row j of the selection matrix is 1 at kept[j]
    assert np.array_equal(t.verts[kept], level.verts)
    polys = np.concatenate([level.tris, np.full((len(level.tris), 1), -1)], 1)
    uv_of = np.zeros(t.n_verts, dtype=np.int64)
    uv_of[t.polys[t.polys >= 0]] = t.poly_uvs[t.polys >= 0]
    parts = Parts(names=t.parts.names, paired=t.parts.paired, part_ids=t.part_ids[kept])
    near = cKDTree(level.verts)
    landmarks = {name: int(near.query(t.verts[i])[1]) for name, i in t.landmarks.items()}
    return _assemble(f"{t.name}-decimated", level.verts, polys, t.uvs[uv_of[kept]], polys.copy(), parts, landmarks)


def edit_handles(t) -> list[Handle]:
    """A mirrored pair at the left mouth corner: one symmetric handle when the template has a
    mirror map, else the vertex and the vertex nearest its reflection as two handles."""
    v = t.vertex(LANDMARK)
    if t.mirror is not None:
        return [Handle(v, displacement=DISPLACEMENT, symmetric=True)]
    m = int(cKDTree(t.verts).query(t.verts[v] * REFLECT)[1])
    return [Handle(v, displacement=DISPLACEMENT),
            Handle(m, displacement=tuple(float(x) for x in np.asarray(DISPLACEMENT) * REFLECT))]


# ---- one size: template, model, editor ---------------------------------------------------

def _cached(t, factors) -> bool:
    scopes = [WHOLE, *t.parts.names]
    return all(cache_path(cache_key(t.hash, factors, s)).is_file() for s in scopes)


def prepare(name: str, base, seed: int = 0, fc: str = "block", part_dims: tuple[int, ...] | None = None) -> dict:
    t0 = time.perf_counter()
    t = {"template": lambda: base, "subdivided": lambda: subdivide(base), "decimated": lambda: decimated(base)}[name]()
    template_s = time.perf_counter() - t0

    config = ShapeModelConfig(kind="part", part_names=t.parts.names, part_dims=part_dims, decoder_fc=fc)
    cached = _cached(t, config.factors)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    model = build_model(config, t, t.verts, 5.0).eval()  # hierarchies (built or from cache) + network
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast_editor(model)  # kept on the model; edit() uses it
    editor_s = time.perf_counter() - t0

    rng = np.random.default_rng(seed)
    z = (0.5 * rng.normal(size=config.latent_size)).astype(np.float32)
    with torch.no_grad():
        face = model.decode(torch.as_tensor(z)[None])[0]
    if not torch.isfinite(face).all():  # not expected; shrink the random weights if it happens
        with torch.no_grad():
            for p in model.parameters():
                p.mul_(0.1)
        model._fast_editor = None
        fast_editor(model)

    whole = hierarchy_for_template(t, config.factors)
    parts = part_hierarchies(t, config.factors)
    return {
        "name": name, "template": t, "model": model, "z": z, "handles": edit_handles(t),
        "info": {
            "n_verts": int(t.n_verts),
            "n_polys": int(len(t.polys)),
            "quads": int((t.polys[:, 3] >= 0).sum()),
            "symmetric": t.mirror is not None,
            "template_hash": t.hash,
            "hierarchy_sizes": list(whole.sizes),
            "laplacian_nnz": [int(level.laplacian.nnz) for level in whole.levels],
            "part_hierarchy_sizes": {p: list(h.sizes) for p, h in parts.items()},
            "hierarchy_from_cache": cached,
            "template_build_s": round(template_s, 3),
            "model_build_s": round(build_s, 3),  # includes building (or loading) all hierarchies
            "editor_build_s": round(editor_s, 4),
        },
    }


def run_edit(case, options, new_face: bool = False) -> tuple[float, object]:
    if new_face:
        fast_editor(case["model"]).clear_bases()
    t = time.perf_counter()
    result = edit(case["model"], case["template"], case["z"], case["handles"], options)
    return (time.perf_counter() - t) * 1e3, result


def solver_options(name: str, iterations: int) -> tuple[EditOptions, bool]:
    """A --solvers name -> (options, whether the face's caches are emptied before each edit)."""
    if name == "local_new_face":
        return EditOptions(iterations=iterations, solver="local"), True
    return EditOptions(iterations=iterations, solver=name), False


# ---- report ------------------------------------------------------------------------------


def scaling(rows: list[dict]) -> dict:
    """Linear fit, log-log exponent, and the pairwise 'at most linear' check (sizes ascending)."""
    n = np.array([r["n_verts"] for r in rows], float)
    ms = np.array([r["median_ms"] for r in rows], float)
    out = {}
    if len(rows) >= 2:
        b, a = np.polyfit(n, ms, 1)
        out["fit_ms"] = {"a_ms": round(float(a), 2), "b_ms_per_1k_verts": round(float(b) * 1e3, 3)}
        out["loglog_exponent"] = round(float(np.polyfit(np.log(n), np.log(ms), 1)[0]), 3)
        pairs = []
        for i in range(len(rows)):
            for j in range(i + 1, len(rows)):
                vr, lr = n[j] / n[i], ms[j] / ms[i]
                pairs.append({"from": rows[i]["name"], "to": rows[j]["name"], "vertex_ratio": round(vr, 3),
                              "latency_ratio": round(lr, 3), "at_most_linear": bool(lr <= vr)})
        out["pairs"] = pairs
        out["at_most_linear"] = all(p["at_most_linear"] for p in pairs)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "edit_scaling.json")
    parser.add_argument("--repeats", type=int, default=10, help="timed edits per size")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated, from {', '.join(SIZES)}")
    parser.add_argument("--solvers", default="local,local_new_face,adam", help="comma-separated")
    parser.add_argument("--fc", default="block", choices=("block", "dense"), help="the decoder's first layer")
    parser.add_argument("--part-dims", default="14,13,17,10,10,12,5,47",
                        help="sub-latent sizes in the template's part order (the default model's)")
    parser.add_argument("--note", default="", help="free text stored in the JSON (e.g. machine load)")
    args = parser.parse_args()
    names = [s.strip() for s in args.sizes.split(",") if s.strip()]
    if not names or any(s not in SIZES for s in names):
        parser.error(f"--sizes takes names from {', '.join(SIZES)}")
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    known = (*EditOptions.SOLVERS, "local_new_face")
    if not solvers or any(s not in known for s in solvers):
        parser.error(f"--solvers takes names from {', '.join(known)}")
    part_dims = tuple(int(x) for x in args.part_dims.split(",")) if args.part_dims else None

    torch.set_num_threads(args.threads)
    base = load_template()
    cases = []
    for name in names:
        case = prepare(name, base, fc=args.fc, part_dims=part_dims)
        print(f"{name}: {case['info']['n_verts']} vertices, hierarchy {case['info']['hierarchy_sizes']}, "
              f"model built in {case['info']['model_build_s']} s"
              f"{' (hierarchies from cache)' if case['info']['hierarchy_from_cache'] else ''}", flush=True)
        cases.append(case)
    cases.sort(key=lambda c: c["info"]["n_verts"])

    last = {}
    for case in cases:  # warm-up: allocator, MKL, the editor's per-mask caches
        for solver in solvers:
            run_edit(case, *solver_options(solver, args.iterations))
    keys = [(c["name"], s) for c in cases for s in solvers]
    times: dict = {k: [] for k in keys}
    breakdown: dict = {k: {} for k in keys}
    load_before = os.getloadavg()
    for rep in range(args.repeats):
        order = keys[rep % len(keys):] + keys[:rep % len(keys)]  # rotate who goes first
        for key in order:
            case = next(c for c in cases if c["name"] == key[0])
            ms, result = run_edit(case, *solver_options(key[1], args.iterations))
            times[key].append(round(ms, 2))
            last[key] = result
            for k, v in case["model"]._fast_editor.last_timing.items():
                if k.endswith("_s"):
                    breakdown[key].setdefault(k, []).append(v * 1e3)
    load_after = os.getloadavg()

    rows_by_solver: dict = {s: [] for s in solvers}
    for case in cases:
        info = case["info"]
        free = np.zeros(case["model"].config.latent_size, bool)
        free[case["model"].config.part_slices()[case["template"].parts.index("mouth")]] = True
        supports = fast_editor(case["model"]).plan(free).sizes
        for solver in solvers:
            key = (case["name"], solver)
            t, r = times[key], last[key]
            med = statistics.median(t)
            rows_by_solver[solver].append({
                "name": case["name"], **info, "mouth_supports": supports,
                "median_ms": round(med, 2), "min_ms": round(min(t), 2),
                "ms_per_1k_verts": round(med / info["n_verts"] * 1e3, 3),
                "breakdown_median_ms": {k.replace("_s", "_ms"): round(statistics.median(v), 2)
                                        for k, v in breakdown[key].items()},
                "times_ms": t,
                "edit": {"parts": list(r.parts), "handles": [int(x) for x in r.vertices],
                         "residual_mm": round(r.residual, 4), "delta_in_mm": round(r.delta_in, 4),
                         "delta_out_mm": round(r.delta_out, 4), "finite": bool(np.isfinite(r.verts).all())},
            })
    report = {
        "what": f"one eq. 2.7 edit (facegen.shape.edit.edit) per solver: mirrored handle pair at {LANDMARK} moved "
                f"{list(DISPLACEMENT)} mm, the mouth's sub-latent free; random-weight part VAEs ({args.fc} FC, "
                f"sub-latents {args.part_dims}) on the template decimated / as is / subdivided",
        **machine_info(args.threads, load_before, load_after, args.note),
        "repeats": args.repeats,
        "fc": args.fc,
        "part_dims": list(part_dims) if part_dims else None,
        "solvers": {s: {"sizes": rows, "scaling": scaling(rows)} for s, rows in rows_by_solver.items()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(args.out)

    for solver, part in report["solvers"].items():
        print(f"\n{solver}\n{'size':<11}{'verts':>8}{'median ms':>11}{'min ms':>9}{'ms/1k v':>9}{'residual':>10}")
        for r in part["sizes"]:
            print(f"{r['name']:<11}{r['n_verts']:>8}{r['median_ms']:>11.1f}{r['min_ms']:>9.1f}"
                  f"{r['ms_per_1k_verts']:>9.2f}{r['edit']['residual_mm']:>10.3f}")
        s = part["scaling"]
        if s:
            print(f"fit: ms = {s['fit_ms']['a_ms']} + {s['fit_ms']['b_ms_per_1k_verts']} * n_verts / 1000; "
                  f"log-log exponent {s['loglog_exponent']}")
            for p in s["pairs"]:
                print(f"  {p['from']} -> {p['to']}: vertices x{p['vertex_ratio']}, latency x{p['latency_ratio']}"
                      f" ({'at most linear' if p['at_most_linear'] else 'super-linear'})")
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
