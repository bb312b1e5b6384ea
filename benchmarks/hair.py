"""Hair cards over many generated heads: skin penetration, scalp coverage and growth time per style.

    python benchmarks/hair.py --heads 200 --out benchmarks/results/hair.json

Heads: `facegen sample --seed 0` heads 0 .. N-1 of the shipped shape model (decoded skins). Per
style (facegen.hair.styles.STYLES) and head, the cards are grown as every asset grows them
(facegen.hair.cards.grow_cards with the style's fixed reference vertices), then:

- depth: every card vertex's depth inside the skin, exact (facegen.hair.cards.skin_depths:
  closest point on the skin triangles, side from the interpolated normal); the target is 0 card
  points more than 0.5 mm inside, over all heads;
- coverage (the first --coverage-heads heads): the share of the scalp's pixels (the style's hair
  region, rendered alone) that the cards hide, in the front and side views (256 px), with the
  renderer of the thumbnails;
- grow_ms: the growth itself (one thread).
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

LIMIT_MM = 0.5


def coverage(skin, tris, region, cards, card_tris) -> dict[str, float]:
    """Share of the scalp pixels hidden by the cards, per view (scalp red, cards green, rest blue)."""
    from facegen.render import Camera, render

    n_skin = len(skin)
    verts = np.concatenate([skin, cards])
    bounds = np.stack([skin.min(0), skin.max(0)])
    colors = np.zeros((len(verts), 3))
    colors[:n_skin][region] = (1, 0, 0)
    colors[:n_skin][~region] = (0, 0, 1)
    colors[n_skin:] = (0, 1, 0)
    out = {}
    for view in ("front", "side"):
        cam = Camera(view=view, width=256, height=256)
        bare = render(skin, tris, colors[:n_skin], cam, bounds=bounds)
        dressed = render(verts, np.concatenate([tris, card_tris + n_skin]), colors, cam, bounds=bounds)

        def cls(img):
            img = img.astype(np.float64)
            return np.where(img.max(-1) - img.min(-1) > 30, img.argmax(-1), -1)  # -1: background

        scalp = cls(bare) == 0
        out[view] = round(float((cls(dressed)[scalp] == 1).mean()) if scalp.any() else 0.0, 4)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=200)
    ap.add_argument("--coverage-heads", type=int, default=10)
    ap.add_argument("--model", default="shape-ict")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/hair.json"))
    args = ap.parse_args()

    import torch

    from facegen.hair.cards import grow_cards, hair_region, hair_topology, skin_depths
    from facegen.hair.styles import STYLES
    from facegen.io.obj import triangulate
    from facegen.shape.load import load_shape_model, model_template
    from facegen.shape.sample import sample_latents

    torch.set_num_threads(1)
    template = model_template(args.model)
    shape = load_shape_model(args.model, template)
    z = sample_latents(shape, 0, list(range(args.heads)))
    with torch.no_grad():
        skins = shape.decode(torch.as_tensor(z, dtype=torch.float32)).numpy().astype(np.float64)
    tris = np.asarray(template.tris)
    rows = []
    for name, st in STYLES.items():
        start = time.perf_counter()
        topo = hair_topology(template, st)
        topo_s = time.perf_counter() - start
        region = hair_region(template, st)
        card_tris = triangulate(topo.polys)
        worst, over, grow, covs = [], 0, [], []
        for i, skin in enumerate(skins):
            t = time.perf_counter()
            cards = grow_cards(topo, skin, tris)
            grow.append(1e3 * (time.perf_counter() - t))
            d = skin_depths(cards, skin, tris)
            worst.append(float(d.max()))
            over += int((d > LIMIT_MM).sum())
            if i < args.coverage_heads:
                covs.append(coverage(skin, tris, region, cards, card_tris))
        row = {"style": name, "cards": int(len(topo.root_tris)), "vertices": int(topo.n_verts),
               "triangles": int(len(card_tris)), "topology_s": round(topo_s, 3),
               "points_over_limit": over, "points_checked": int(topo.n_verts * len(skins)),
               "deepest_mm": round(max(worst), 4), "deepest_per_head_median_mm": round(float(np.median(worst)), 4),
               "coverage": {v: round(float(np.mean([c[v] for c in covs])), 4) for v in ("front", "side")},
               "grow_ms": {"median": round(float(np.median(grow)), 2), "max": round(float(np.max(grow)), 2)}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {"command": "python benchmarks/hair.py " + " ".join(sys.argv[1:]), "cpu": cpu_name(),
              "cores": os.cpu_count(), "heads": len(skins), "limit_mm": LIMIT_MM, "styles": rows,
              "met": all(r["points_over_limit"] == 0 for r in rows),
              "note": "deepest_mm < 0 means every card point is outside the skin by at least that much"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}: {'0 points' if result['met'] else 'SOME points'} more than {LIMIT_MM} mm inside")
    return 0 if result["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
