"""Levels of detail: triangles kept and surface distance of each LOD to LOD 0, over many heads.

    python benchmarks/lods.py --heads 20 --out benchmarks/results/lods.json

Heads: the kit's neutral and random identities of the kit's linear model (w ~ N(0, 1) on its 100
modes, seed 0), each completed with the interior (facegen.interior.complete_head), the same way
every generated head is. Per head and LOD k (facegen.assets.layout.lod_layouts):

- mean_mm: the mean distance of LOD 0's surface to LOD k's, two-sided: LOD 0's vertices against
  LOD k's triangles and points spread over LOD k's triangles (their centroids and edge midpoints)
  against LOD 0's, each side weighted by its points' count; max_mm and p95_mm of the first side;
- for the skin alone, and for the whole head (skin + interior).

Targets (issue 22): mean 0.5 / 1.0 / 2.0 mm for k = 1 / 2 / 3.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from common import cpu_name  # noqa: E402

TARGETS_MM = {1: 0.5, 2: 1.0, 3: 2.0}


def lod_tris(components) -> np.ndarray:
    from facegen.io.obj import triangulate

    return np.concatenate([triangulate(np.asarray(c.polys)) for c in components])


def two_sided(fine_v, fine_t, coarse_v, coarse_t) -> tuple[float, float, float]:
    """(mean two-sided, max fine -> coarse, p95 fine -> coarse) mm."""
    from facegen.meshops.lodchain import surface_distances

    used = np.unique(fine_t)
    d1 = surface_distances(fine_v[used], coarse_v, coarse_t)
    tri = coarse_v[coarse_t]
    probes = np.concatenate([tri.mean(1), 0.5 * (tri[:, 0] + tri[:, 1]), 0.5 * (tri[:, 1] + tri[:, 2])])
    d2 = surface_distances(probes, fine_v, fine_t)
    mean = float((d1.sum() + d2.sum()) / (len(d1) + len(d2)))
    return mean, float(d1.max()), float(np.percentile(d1, 95))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=20, help="the neutral and heads - 1 random identities")
    ap.add_argument("--src", help="the ICT-FaceKit folder (default: as facegen finds it)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/lods.json"))
    args = ap.parse_args()

    from facegen.assets.layout import LOD_RATIOS, MAX_LODS, lod_layouts
    from facegen.interior import complete_head, load_interior_model
    from facegen.io import kit

    model = load_interior_model(args.src)
    start = time.perf_counter()
    lods = lod_layouts(model.components, model.neutral, MAX_LODS)
    build_s = time.perf_counter() - start
    basis = kit.read_identity_basis(model.folder)
    rng = np.random.default_rng(0)
    skins = [model.neutral[: kit.SKIN_VERTS]]
    for _ in range(args.heads - 1):
        w = rng.standard_normal(len(basis.modes))
        skins.append(basis.neutral + np.tensordot(w, basis.modes, 1))
    full_t = lod_tris(model.components)
    skin_t = lod_tris(model.components[:1])
    levels = []
    for lod in lods:
        t = lod_tris(lod.components)
        skin = lod.components[0]
        levels.append({"level": lod.level, "ratio_asked": LOD_RATIOS[lod.level - 1], "vertices": int(len(lod.used)),
                       "triangles": int(len(t)), "triangle_share": round(len(t) / len(full_t), 4),
                       "skin_triangle_share": round(len(skin.polys) / len(skin_t), 4),
                       "interior_triangle_share": round((len(t) - len(skin.polys)) / (len(full_t) - len(skin_t)), 4),
                       "per_component_triangles": {c.name: int(len(c.polys)) for c in lod.components},
                       "heads": []})
    for i, skin in enumerate(skins):
        head = complete_head(model, skin)
        v = np.asarray(head.verts)
        for lod, row in zip(lods, levels):
            lv = v[lod.used]
            t = lod_tris(lod.components)
            whole = two_sided(v, full_t, lv, t)
            sk = two_sided(v, skin_t, lv, lod_tris(lod.components[:1]))
            row["heads"].append({"head": i, "mean_mm": round(whole[0], 4), "max_mm": round(whole[1], 3),
                                 "p95_mm": round(whole[2], 3), "skin_mean_mm": round(sk[0], 4),
                                 "skin_max_mm": round(sk[1], 3)})
        print(f"head {i}: " + ", ".join(f"LOD{r['level']} {r['heads'][-1]['mean_mm']:.3f} mm" for r in levels),
              flush=True)
    for row in levels:
        means = [h["mean_mm"] for h in row["heads"]]
        row["mean_mm"] = {"mean": round(float(np.mean(means)), 4), "max_over_heads": round(float(np.max(means)), 4)}
        row["skin_mean_mm"] = round(float(np.mean([h["skin_mean_mm"] for h in row["heads"]])), 4)
        row["target_mm"] = TARGETS_MM[row["level"]]
        row["met"] = bool(row["mean_mm"]["max_over_heads"] <= row["target_mm"])
    result = {"command": "python benchmarks/lods.py " + " ".join(sys.argv[1:]), "cpu": cpu_name(),
              "cores": os.cpu_count(), "heads": len(skins), "lod0_triangles": int(len(full_t)),
              "lod_layouts_s": round(build_s, 2), "levels": levels,
              "note": "lod_layouts_s: building the levels (decimation from the kit's neutral once, then cached in "
                      "$FACEGEN_CACHE/lods; a cached build is the layouts alone)"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for row in levels:
        print(f"LOD{row['level']}: {row['triangle_share']:.3f} of the triangles, mean {row['mean_mm']['mean']:.3f} mm "
              f"(worst head {row['mean_mm']['max_over_heads']:.3f}, target {row['target_mm']}) "
              f"{'met' if row['met'] else 'MISSED'}")
    print(f"wrote {args.out}")
    return 0 if all(r["met"] for r in levels) else 1


if __name__ == "__main__":
    sys.exit(main())
