"""Complete heads (facegen.interior): seam gap, fit quality, collisions and cost per asset.

    OMP_NUM_THREADS=1 python benchmarks/interior.py --out benchmarks/results/interior.json

(a) seam gap between the skin and the sockets over decoded heads (shared vertices: 0);
(b) fit quality: interior error against the kit's own interior on kit identities
    (w ~ N(0, 1), facegen.data.ict.identity_weights(0, range(n))), and the skin residual of the
    fit on decoded faces (sample_faces(load_shape_model(), n, seed=0));
(c) collisions on the decoded heads: eyelid / lip vertices inside an eyeball / a tooth (exact
    winding-number test, facegen.interior.penetration.penetrations), with and without resolution;
(d) cost per asset on one thread: fit + placement, the interior maps, the bigger writer,
    against writing the skin-only asset.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import cpu_name, summary_ms  # noqa: E402

torch.set_num_threads(1)


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def stats(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    return {"mean": round(float(x.mean()), 4), "median": round(float(np.median(x)), 4),
            "p95": round(float(np.percentile(x, 95)), 4), "max": round(float(x.max()), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--identities", type=int, default=50)
    ap.add_argument("--decoded", type=int, default=200)
    ap.add_argument("--timing-items", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/interior.json"))
    args = ap.parse_args()

    from facegen.assets.layout import head_layout, skin_layout
    from facegen.assets.preview import preview_layout, thumbnail
    from facegen.assets.writer import head_normals, write_asset, write_head_asset
    from facegen.data.ict import identity_weights
    from facegen.interior import complete_head, kit_head, load_interior_model, textures
    from facegen.interior.collisions import LIP_CLEARANCE_MM, MAX_RETREAT_MM, RESOLVE_TARGET_MM, shells
    from facegen.interior.expressions import expression_deltas, head_expression_deltas
    from facegen.interior.model import KIT_VERTS
    from facegen.interior.penetration import penetrations
    from facegen.io import kit
    from facegen.io.obj import read_obj_vertices
    from facegen.meshops.geometry import kabsch
    from facegen.shape.load import load_shape_model
    from facegen.shape.sample import sample_faces
    from facegen.template import load_template

    load_before = os.getloadavg()
    res: dict = {"cpu": cpu_name(), "cpu_count": os.cpu_count(), "threads": 1, "torch": torch.__version__,
                 "date": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S%z")}
    folder = kit.find_kit()

    # ---- one-off costs
    first = {}
    t = time.perf_counter()
    for i in range(kit.N_IDENTITIES):
        read_obj_vertices(folder / f"identity{i:03d}.obj", KIT_VERTS)
    first["read_100_identity_objs_s"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    model = load_interior_model(folder)
    first["load_interior_model_s"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    shells(model)
    first["collision_shells_s"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    textures.interior_materials(model, 0, 0)
    first["interior_maps_first_call_s"] = round(time.perf_counter() - t, 3)
    t = time.perf_counter()
    head_deltas = head_expression_deltas(folder)
    first["head_expression_deltas_s"] = round(time.perf_counter() - t, 3)
    res["first_call"] = first

    # ---- decoded faces
    t = time.perf_counter()
    faces = sample_faces(load_shape_model(), args.decoded, seed=0).astype(np.float64)
    res["decode_s"] = round(time.perf_counter() - t, 2)

    # (a) seam gap
    sockets = [model.component(n) for n in ("mouth_socket", "eye_socket_left", "eye_socket_right")]
    gap = twin_gap = seam_moved = 0.0
    heads = []
    for f in faces:
        h = complete_head(model, f)
        heads.append(h)
        skin = h.verts[: kit.SKIN_VERTS]  # the head's skin as written (the given one, but for lip pushes)
        for c in sockets:
            shared = c.polys[(c.polys >= 0) & (c.polys < kit.SKIN_VERTS)]
            gap = max(gap, float(np.abs(h.verts[shared] - skin[shared]).max()))
            seam_moved = max(seam_moved, float(np.abs(h.verts[shared] - f[shared]).max()))
        twin_gap = max(twin_gap, float(np.abs(h.verts[model.twins] - skin[model.twin_skin]).max()))
    res["a_seam"] = {
        "seam_polygons": int(len(model.seam_polys)), "seam_skin_vertices": int(len(model.seam_verts)),
        "max_gap_mm": gap, "twin_vertices": int(len(model.twins)), "twin_max_gap_mm": twin_gap,
        "seam_moved_by_lip_push_max_mm": round(seam_moved, 4),
        "heads": len(faces), "method": "the socket polygons reference the skin's own vertices; gap = max |head - "
                                       "its skin| over their seam corners and twins; seam_moved: against the "
                                       "given skin (non-zero only where lips were pushed out of the teeth)",
    }

    # (b) fit quality on kit identities
    w_all = identity_weights(0, range(args.identities))
    names = [c.name for c in model.components]
    per = {n: [] for n in names}
    interior, deformable, rigid_err, rigid_best, w_err, interior_resolved = [], [], [], [], [], []
    kit_pen = []
    for w in w_all:
        ref = kit_head(model, w)
        h = complete_head(model, ref[: kit.SKIN_VERTS], resolve=False)
        hr = complete_head(model, ref[: kit.SKIN_VERTS])
        e = np.linalg.norm(h.verts - ref, axis=1)
        interior.append(e[kit.SKIN_VERTS :].mean())
        interior_resolved.append(np.linalg.norm(hr.verts - ref, axis=1)[kit.SKIN_VERTS :].mean())
        deformable.append(e[model.def_index].mean())
        ridx = np.concatenate([g.index for g in model.rigid])
        rigid_err.append(e[ridx].mean())
        best = []
        for g in model.rigid:  # the best any rigid placement can do against the kit's scaled piece
            x0, x1 = model.neutral[g.index], ref[g.index]
            c0, c1 = x0.mean(0), x1.mean(0)
            r = kabsch((x0 - c0).T @ (x1 - c1))
            best.append(np.linalg.norm((x0 - c0) @ r.T + c1 - x1, axis=1))
        rigid_best.append(np.concatenate(best).mean())
        w_err.append(np.abs(h.weights - w).max())
        for c in model.components:
            a, b = c.vertex_range
            per[c.name].append(e[a : b + 1].mean())
        kit_pen.append(penetrations(model, ref))
    res["b_kit_identities"] = {
        "count": args.identities, "weights": "facegen.data.ict.identity_weights(0, range(count)), N(0, 1)",
        "interior_mean_error_mm": stats(interior),
        "interior_mean_error_resolved_mm": stats(interior_resolved),
        "deformable_mean_error_mm": stats(deformable),
        "rigid_mean_error_mm": stats(rigid_err),
        "rigid_best_possible_mean_error_mm": stats(rigid_best),
        "weights_max_abs_error": stats(w_err),
        "per_component_mean_error_mm": {n: round(float(np.mean(v)), 4) for n, v in per.items()},
        "ridge_mm2": model.ridge,
        "note": "resolve=False unless 'resolved'; the kit scales eyeballs (0.90-1.10) and teeth (0.87-1.09) with "
                "identity, which a rigid piece cannot follow",
    }

    # (b) skin residual on decoded faces
    resid = np.array([h.skin_residual_mm for h in heads])
    resid_max = np.array([h.skin_residual_max_mm for h in heads])
    wr = np.array([np.sqrt((h.weights ** 2).mean()) for h in heads])
    res["b_decoded"] = {"count": len(heads), "skin_residual_mean_mm": stats(resid),
                        "skin_residual_max_mm": stats(resid_max), "weights_rms": stats(wr)}

    # (c) collisions
    keys = ("eyelids_left", "eyelids_right", "lips_teeth")

    def collisions(hs) -> dict:
        pens = [penetrations(model, h) for h in hs]
        out = {}
        for k in keys:
            d = np.array([p[k] for p in pens])
            x = np.array([p[k + "_excess"] for p in pens])
            out[k] = {"worst_mm": round(float(d.max()), 3), "share_over_0.5mm": round(float((d > 0.5).mean()), 3),
                      "worst_beyond_kit_neutral_mm": round(float(x.max()), 3),
                      "share_beyond_kit_neutral_over_0.5mm": round(float((x > 0.5).mean()), 3)}
        worst = np.array([max(p[k] for k in keys) for p in pens])
        out["any"] = {"worst_mm": round(float(worst.max()), 3),
                      "share_of_heads_over_0.5mm": round(float((worst > 0.5).mean()), 3)}
        return out

    plain = [complete_head(model, f, resolve=False) for f in faces]
    retreat = {k: stats([h.retreat_mm[k] for h in heads]) for k in heads[0].retreat_mm}
    res["c_collisions"] = {
        "heads": len(faces), "rim": "skin vertices within 3 polygon rings of the eye / mouth seam "
                                    "(170 per eye, 296 lips); pieces: sclera (closed), each tooth (closed)",
        "kit_neutral": {k: round(v, 3) for k, v in penetrations(model, model.neutral).items()
                        if not k.endswith("_excess")},
        "kit_identities_own_interior": {k: {"worst_mm": round(max(p[k] for p in kit_pen), 3),
                                            "share_over_0.5mm": round(float(np.mean([p[k] > 0.5 for p in kit_pen])), 3)}
                                        for k in keys},
        "decoded_unresolved": collisions(plain),
        "decoded_resolved": collisions(heads),
        "retreat_mm": retreat,
        "lip_push_mm": {**stats([h.lip_push_mm for h in heads]),
                        "share_of_heads_pushed": round(float(np.mean([h.lip_push_mm > 0 for h in heads])), 4)},
        "resolve_target_mm": RESOLVE_TARGET_MM, "max_retreat_mm": MAX_RETREAT_MM,
        "lip_clearance_mm": LIP_CLEARANCE_MM,
    }

    # (d) cost per asset, one thread
    template = load_template(folder)
    skin_deltas = expression_deltas(folder)
    albedo = textures.png_bytes(np.full((64, 128, 3), 180, np.uint8))
    n = args.timing_items
    tmp = Path(tempfile.mkdtemp(prefix="facegen-interior-bench-"))
    cost: dict = {}
    fits, fits_plain, maps, eyes_paint, eyes_png = [], [], [], [], []
    w_skin, w_head, w_skin_m, w_head_m, targets_ms, w_head_skin = [], [], [], [], [], []
    thumb_skin, thumb_head = [], []
    albedo_img = np.full((64, 128, 3), 180, np.uint8)
    skin_only_head = lambda v: SimpleNamespace(verts=v, components=(model.components[0],))  # noqa: E731
    # What facegen sample builds once when the models load (facegen.run.heads.add_layouts).
    mats0 = textures.interior_materials(model, 0, 0)
    shared = [m.texture_png for m in mats0 if m.texture_png is not None and m.image is None]
    skin_lay = skin_layout(template)
    head_lay = head_layout(model.components, len(model.neutral), shared_maps=shared)
    skin_part_lay = head_layout((model.components[0],), template.n_verts)
    preview = preview_layout(model.components, mats0, rest=model.neutral)
    for i in range(n):
        f = faces[i]
        fits.append(timed(lambda: complete_head(model, f), 1)[0])
        fits_plain.append(timed(lambda: complete_head(model, f, resolve=False), 1)[0])
        maps.append(timed(lambda: textures.interior_materials(model, 0, i), 1)[0])
        look = textures.sample_look(0, i)
        img = textures.eyes_image(model, look)
        eyes_paint.append(timed(lambda: textures.eyes_image(model, look), 1)[0])
        eyes_png.append(timed(lambda: textures.png_bytes(img, textures.EYES_PNG_LEVEL), 1)[0])
        h = heads[i]
        mats = textures.interior_materials(model, 0, i)
        for sub in ("s", "h", "sm", "hm", "hs"):
            (tmp / f"{sub}{i}").mkdir()
        f32 = f.astype(np.float32)
        thumb_skin.append(timed(lambda: thumbnail(template, f, albedo_img), 1)[0])
        nrm = head_normals(h)  # computed once per asset, counted in the writer (which takes it in facegen sample)
        thumb_head.append(timed(lambda: thumbnail(template, f, albedo_img, h, mats, rest=model.neutral,
                                                  normals=nrm, preview=preview), 1)[0])
        w_skin.append(timed(lambda: write_asset(tmp / f"s{i}", "a", template, f32, albedo, layout=skin_lay), 1)[0])
        w_head.append(timed(lambda: write_head_asset(tmp / f"h{i}", "a", h, albedo, materials=mats, layout=head_lay), 1)[0])
        w_head_skin.append(timed(lambda: write_head_asset(tmp / f"hs{i}", "a", skin_only_head(f), albedo,
                                                         layout=skin_part_lay), 1)[0])
        w_skin_m.append(timed(lambda: write_asset(tmp / f"sm{i}", "a", template, f32, albedo,
                                                  morph_targets=skin_deltas, layout=skin_lay), 1)[0])
        tg = []
        targets_ms.append(timed(lambda: tg.append(h.morph_targets(head_deltas)), 1)[0])
        w_head_m.append(timed(lambda: write_head_asset(tmp / f"hm{i}", "a", h, albedo, materials=mats,
                                                       morph_targets=tg[0], layout=head_lay), 1)[0])
    size = lambda d: sum(p.stat().st_size for p in d.iterdir())  # noqa: E731
    for key, times in (("complete_head_ms", fits), ("complete_head_without_resolve_ms", fits_plain),
                       ("interior_materials_ms", maps), ("eyes_image_ms", eyes_paint), ("eyes_png_ms", eyes_png),
                       ("write_asset_skin_only_ms", w_skin), ("write_head_asset_ms", w_head),
                       ("write_head_asset_skin_component_only_ms", w_head_skin),
                       ("write_asset_skin_only_53_targets_ms", w_skin_m), ("head_morph_targets_ms", targets_ms),
                       ("thumbnail_skin_ms", thumb_skin), ("thumbnail_head_ms", thumb_head),
                       ("write_head_asset_53_targets_ms", w_head_m)):
        cost[key] = summary_ms(times)
    med = lambda k: cost[k]["median_ms"]  # noqa: E731
    interior = med("complete_head_ms") + med("interior_materials_ms")
    thumbs = med("thumbnail_head_ms") - med("thumbnail_skin_ms")
    cost["extra_per_asset_ms"] = round(interior + med("write_head_asset_ms") - med("write_asset_skin_only_ms")
                                       + thumbs, 1)
    cost["extra_per_asset_vs_same_writer_on_skin_ms"] = round(
        interior + med("write_head_asset_ms") - med("write_head_asset_skin_component_only_ms") + thumbs, 1)
    cost["extra_per_asset_with_targets_ms"] = round(
        interior + med("head_morph_targets_ms") + med("write_head_asset_53_targets_ms")
        - med("write_asset_skin_only_53_targets_ms") + thumbs, 1)
    cost["files_mb"] = {"skin_only": round(size(tmp / "s0") / 1e6, 2), "head": round(size(tmp / "h0") / 1e6, 2),
                        "skin_only_53_targets": round(size(tmp / "sm0") / 1e6, 2),
                        "head_53_targets": round(size(tmp / "hm0") / 1e6, 2)}
    cost["note"] = ("medians over items, one item each call; the skin-only baselines write the same 64 x 128 albedo; "
                    "extra = complete_head + interior_materials + write_head_asset - write_asset (the skin-only "
                    "writer) + thumbnail of the head - thumbnail of the skin (facegen.assets.preview.thumbnail, 64 x 128 albedo; layouts built once, as facegen sample does); "
                    "vs_same_writer: minus write_head_asset of the skin component alone instead of write_asset")
    res["d_cost"] = cost
    res["loadavg_before_after"] = [list(load_before), list(os.getloadavg())]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
