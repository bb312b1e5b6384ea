"""Compare texture sources on issue 20's measures, each beside its real-real floor.

    python benchmarks/texture_sources.py --data data/albedo300 --heldout data/albedo-held100 \
        --source param=runs/tex-param-gan:runs/tex-upscaler-detail \
        --source rgb=models/texture-gan:models/texture-upscaler --source procedural \
        --out benchmarks/results/texture_sources.json --crops docs/textures-crops.png

A source is ``NAME=GAN:UPSCALER`` (a texture GAN and an x8 upscaler, with its detail synthesizer
if it has one) or ``procedural`` (facegen data albedo's painter, set seed 2: neither the
training seed 0 nor the held-out seed 1). Per source:

Every source's maps are rounded to 8-bit sRGB first, as they are stored (the real maps are); the
procedural maps at 128 px go through the very function that made the sets' training stacks
(facegen.texture.albedoset.stack_item: the float painting shrunk in linear light, rounded once),
so they and the floors' maps differ only in which people they show. A GAN source with an x8
stage is measured the same way: its shipped full-size maps (x8 stage, seams blended, 8-bit)
shrunk by stack_item, not the generator's output before the stage, which lacks the detail the
stacks hold (its finest band at 128 px is 10 dB under the real maps').

* at the GAN's resolution (128 px tiles): Fréchet
  distance and KID of the 116-d atlas features, region CIELAB Fréchet, tone coverage,
  nearest-training ratio, out-of-gamut share (texture/evaluate.py, texture/skinparams.py);
* at full resolution (1024 px tiles, --full maps, seams blended as sampling does): patch
  Fréchet / KID per region, high-frequency energy per region over the held-out maps', the
  out-of-gamut share, the seam ratio; the time per full-size atlas (median, one thread);
* the x8 stage on --upscaler-maps held-out maps: PSNR against bicubic, HF energy ratio.

Floors: as many training maps as the source has, against the same held-out maps, drawn
--floor-draws times; the floor is the median over the draws, with p5..p95 and the share of draws
below the source (0.5: like training maps). At 48 maps one draw of the atlas Fréchet distance
ranges 101..1174 (p5..p95) on these sets: the skin tone is one number copied into about 40 L*
dimensions, so its mean term dominates (texture/evaluate.py). The full-resolution patch
measures use the first --full maps of each set.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import cpu_name  # noqa: E402

CROP = 160


def crop_boxes(template, tile_px: int = 1024) -> dict:
    """(row, col) top-left of CROP x CROP crops of lips, the right eye, the right cheek and the forehead."""
    from facegen.texture.evaluate import full_region_masks, region_masks

    full = full_region_masks(template, tile_px)
    reg = region_masks(template, tile_px)

    def centre(mask, side=None):
        r, c = np.nonzero(mask)
        if side is not None:
            keep = c < c.mean() if side == "right" else c >= c.mean()
            r, c = r[keep], c[keep]
        return int(np.clip(r.mean() - CROP // 2, 0, tile_px - CROP)), int(np.clip(c.mean() - CROP // 2, 0, 2 * tile_px - CROP))

    return {"lips": centre(full["lips"]), "eye": centre(full["eyes"], "right"),
            "cheek": centre(reg.masks["cheeks"], "right"), "forehead": centre(reg.masks["forehead"])}


def crops_picture(rows: dict, boxes: dict, path) -> None:
    from facegen.io.images import write_image
    from facegen.render import draw_text
    from facegen.texture.pixels import to_srgb8

    gap = 4
    label_w = 150
    lines = []
    for name, img in rows.items():
        enc = to_srgb8(img)
        tiles = [enc[r: r + CROP, c: c + CROP] for r, c in boxes.values()]
        row = np.full((CROP, label_w + len(tiles) * (CROP + gap), 3), 255, np.uint8)
        for k, t in enumerate(tiles):
            row[:, label_w + k * (CROP + gap): label_w + k * (CROP + gap) + CROP] = t
        row = draw_text(row, name, 6, CROP // 2 + 5, 14, color=(0, 0, 0))  # (y is the text's baseline)
        lines += [row, np.full((gap, row.shape[1], 3), 255, np.uint8)]
    head = np.full((24, lines[0].shape[1], 3), 255, np.uint8)
    for k, n in enumerate(boxes):
        head = draw_text(head, n, label_w + k * (CROP + gap) + 4, 18, 14, color=(0, 0, 0))
    write_image(path, np.concatenate([head] + lines[:-1]))


def _f(x, nd=2):
    return f"{x:.{nd}f}"


def _pair(d, a="generated_vs_heldout", b="floor_train_vs_heldout", nd=2):
    spread = f" ({_f(d['floor_p5'], nd)}..{_f(d['floor_p95'], nd)})" if "floor_p5" in d else ""
    pct = f", above {100 * d['generated_percentile']:.0f} % of floor draws" if "generated_percentile" in d else ""
    return f"{_f(d[a], nd)} | {_f(d[b], nd)}{spread} | {_f(d[a] / d[b], 1) if d[b] > 0 else '-'}x{pct}"


def measures_table(q: dict) -> str:
    """The issue's measures of one source, each beside its floor (markdown rows)."""
    fr = q["full_res"]
    rows = ["| measure | value | real-real floor, median (p5..p95) | ratio |", "|---|---|---|---|",
            f"| Fréchet, 116-d atlas features (128 px) | {_pair(q['fid_features'])} |",
            f"| KID, atlas features | {_pair(q['kid_features'], nd=3)} |",
            f"| Fréchet, region mean CIELAB | {_pair(q['fid_region_lab'])} |"]
    for r, v in fr["patch_frechet"].items():
        rows.append(f"| patch Fréchet, {r} (64 px high-pass, 1024 px tiles) | {_f(v['generated'])} | {_f(v['floor'])} | "
                    f"{_f(v['generated'] / v['floor'], 1) if v['floor'] > 0 else '-'}x |")
    for r, v in fr["patch_kid"].items():
        rows.append(f"| patch KID, {r} | {_f(v['generated'], 3)} | {_f(v['floor'], 3)} | |")
    for r in fr["hf_ratio"]:
        rows.append(f"| high-frequency energy / held-out, {r} | {_f(fr['hf_ratio'][r])} | {_f(fr['hf_ratio_floor'][r])} | |")
    g = q["gamut_low"]
    rows.append(f"| out-of-gamut skin texels (128 px; full size) | {_f(100 * g['out_of_gamut_share'])} % "
                f"({_f(100 * q['gamut_full']['out_of_gamut_share'])} %) | 0.00 % | |")
    m = q["nearest_train"]
    rows.append(f"| nearest training map, median generated / held-out | {_f(m['median_ratio'])} | 1 | |")
    t = q["tones"]
    rows.append(f"| tone bins covered (ITA, training {t['train_range_deg'][0]:.0f}..{t['train_range_deg'][1]:.0f} deg) | "
                f"{_f(t['coverage'])} (ITA {t['generated_range_deg'][0]:.0f}..{t['generated_range_deg'][1]:.0f}) | 1 | |")
    if "upscaler" in q:
        u = q["upscaler"]
        rows.append(f"| x8 stage on {u['maps']} held-out maps: PSNR vs bicubic | {_f(u['psnr_model_db'])} dB vs "
                    f"{_f(u['psnr_bicubic_db'])} dB ({u['psnr_gain_db']:+.2f}) | | |")
        rows.append(f"| x8 stage: high-frequency energy / real | {_f(u['hf_ratio_model'])} (bicubic "
                    f"{_f(u['hf_ratio_bicubic'])}) | | |")
    rows.append(f"| seams after blending / neighbour jump | {_f(q['seams_full']['ratio'])} | | |")
    rows.append(f"| one full-size atlas, median s (threads: {q['threads']}) | {q['seconds_per_full_atlas']} | | |")
    return "\n".join(rows)


def procedural_maps(template, seed: int, count: int, n_full: int, tile_px: int = 1024, low_px: int = 128):
    """The procedural source: items 0..max(count, n_full)-1 of set ``seed`` painted at ``tile_px``.
    (low, full, seconds): low (N, low_px, 2 low_px, 3) uint8 sRGB made as the sets' stacks are
    (stack_item of the float painting), the first ``n_full`` maps at full size as stored (8-bit,
    decoded to linear), and the seconds each of those took to paint."""
    from facegen.texture import from_srgb8, make_albedo, to_srgb8
    from facegen.texture.albedoset import stack_item

    lows, full, times = [], [], []
    for i in range(max(count, n_full)):
        t = time.perf_counter()
        img = make_albedo(template, seed, i, tile_px=tile_px)
        if i < n_full:
            times.append(time.perf_counter() - t)
            full.append(from_srgb8(to_srgb8(img)))
        lows.append(stack_item(img, low_px))
    return np.stack(lows), full, times


def gan_source(spec: str):
    from facegen.texture.sample import load_texture_gan, load_upscaler

    gan, _, up = spec.partition(":")
    return load_texture_gan(gan), (load_upscaler(up) if up else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--heldout", required=True)
    ap.add_argument("--source", action="append", required=True, help="NAME=GAN:UPSCALER or procedural")
    ap.add_argument("--count", type=int, default=200, help="GAN maps at 128 px (procedural: --procedural-count)")
    ap.add_argument("--procedural-count", type=int, default=48)
    ap.add_argument("--full", type=int, default=16, help="full-size maps per source (and floor)")
    ap.add_argument("--upscaler-maps", type=int, default=8)
    ap.add_argument("--floor-draws", type=int, default=128, help="training subsets drawn for each floor")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/texture_sources.json"))
    ap.add_argument("--tables", type=Path, help="markdown tables of every measure per source (for the cards)")
    ap.add_argument("--crops", type=Path, help="1:1 crops of lips, eye, cheek, forehead per source + held-out")
    args = ap.parse_args()

    from facegen.template import load_template
    from facegen.texture import from_srgb8, load_albedo_set, to_srgb8
    from facegen.texture.albedoset import stack_item
    from facegen.texture.evaluate import (
        full_res_features,
        full_res_report,
        seam_report,
        texture_report,
        upscaler_report,
    )
    from facegen.texture.sample import sample_albedo, sample_encoded, single_thread
    from facegen.texture.skin import srgb_to_linear
    from facegen.texture.skinparams import gamut_report

    template = load_template()
    train_set, held_set = load_albedo_set(args.data), load_albedo_set(args.heldout)
    train = from_srgb8(np.asarray(train_set.stack(128)))
    held = from_srgb8(np.asarray(held_set.stack(128)))
    n_full = args.full
    t0 = time.time()
    held_feats = full_res_features((held_set.image(i) for i in range(n_full)), template)
    train_feats = full_res_features((train_set.image(i) for i in range(n_full)), template)
    held_gamut = gamut_report(held, template)
    print(f"real maps' features: {time.time() - t0:.0f} s", flush=True)
    result = {"command": "python benchmarks/texture_sources.py " + " ".join(sys.argv[1:]), "cpu": cpu_name(),
              "floors": {"gamut_heldout": held_gamut,
                         "full_res_train_vs_heldout": full_res_report(train_feats, train_feats, held_feats)},
              "sources": {}}
    crops = {}
    for spec in args.source:
        name, _, rest = spec.partition("=")
        t0 = time.time()
        full_maps, times = [], []
        # every source as it is stored and shipped, 8-bit sRGB at 128 px, decoded as the stacks are
        # (float maps score apart on the finest band energies from quantization alone)
        if name == "procedural":
            low8, full_maps, times = procedural_maps(template, 2, args.procedural_count, n_full)
            up = None
        else:
            G, up = gan_source(rest)
            if up is None:
                low8 = to_srgb8(sample_albedo(G, args.count, 0))
            else:  # the shipped full-size maps, shrunk as the sets' stacks are (as the procedural maps are)
                lows = []
                for i in range(args.count):
                    t = time.perf_counter()
                    enc = sample_encoded(G, 1, 0, start=i, upscaler=up, template=template)[0]
                    times.append(time.perf_counter() - t)
                    shipped = from_srgb8(to_srgb8(srgb_to_linear(enc)))
                    lows.append(stack_item(shipped, 128))
                    if i < n_full:
                        full_maps.append(shipped)
                low8 = np.stack(lows)
        low = from_srgb8(low8)
        crops[name] = full_maps[0]
        q = texture_report(template, low, train, held, generated_full=np.stack(full_maps), seed=0,
                           floor_draws=args.floor_draws)
        q["gamut_low"] = gamut_report(low, template)
        q["gamut_full"] = gamut_report(np.stack(full_maps), template)
        feats = full_res_features(full_maps, template)
        q["full_res"] = full_res_report(feats, train_feats, held_feats)
        q["seconds_per_full_atlas"] = round(statistics.median(times), 3)
        q["threads"] = 1 if name != "procedural" else torch.get_num_threads()
        if up is not None:
            with single_thread():
                q["upscaler"] = upscaler_report(up, [held_set.image(i, linear=False).astype(np.float32) / 255.0
                                                     for i in range(args.upscaler_maps)], template)
        q["seams_full"] = seam_report(template, np.stack(full_maps[:8]))
        result["sources"][name] = {"spec": spec, **q}
        print(f"{name}: {time.time() - t0:.0f} s", json.dumps({k: q[k] for k in ("fid_features", "fid_region_lab")}),
              flush=True)
    crops["held-out"] = held_set.image(0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.tables:
        args.tables.write_text("\n\n".join(f"## {n}\n\n{measures_table(q)}" for n, q in result["sources"].items())
                               + "\n")
    if args.crops:
        crops_picture(crops, crop_boxes(template), args.crops)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
