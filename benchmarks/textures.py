"""Measure the texture GAN and upscaler for their model cards (issue: Textures, "Numbers to reach").

    python benchmarks/textures.py --gan models/texture-gan --upscaler models/texture-upscaler \
        --data data/albedo300 --heldout data/albedo-held100 --out benchmarks/results/textures.json \
        --picture docs/textures-eval.png --upscaler-picture docs/upscaler.png --cards

Quality: `facegen eval texture`'s measures (facegen.texture.evaluate.texture_report) on
--count generated maps. Speed, on this CPU with torch's default threads: GAN samples per
second at its resolution in batches of 16, and the time to upscale one atlas to full size
(tiled), medians over repeats after a warm-up. With --cards, writes MODEL_CARD.md in both
model folders from these figures and the runs' own training records.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import cpu_name  # noqa: E402


def gan_speed(G, batch: int = 16, repeats: int = 5) -> dict:
    from facegen.texture.sample import sample_encoded

    sample_encoded(G, batch, 0)  # warm-up
    times = []
    for r in range(repeats):
        t = time.perf_counter()
        sample_encoded(G, batch, 100 + r, start=r * batch)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"batch": batch, "median_batch_s": round(med, 4), "samples_per_s": round(batch / med, 1),
            "threads": torch.get_num_threads()}


def upscale_speed(G, up, template, repeats: int = 5) -> dict:
    """One full-size atlas from a GAN output: tiled upscaling, then seam blending (warm caches)."""
    from facegen.texture.atlas import blend_seams
    from facegen.texture.sample import item_inputs
    from facegen.texture.upscaler import upscale_tiled

    with torch.no_grad():
        z, noise = item_inputs(G, 0, range(1))
        x = ((G(z, noise=noise) + 1) * 0.5).clamp(0, 1)
        blend_seams(upscale_tiled(up, x, tile=256)[0].permute(1, 2, 0).numpy(), template)
        ups, blends = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            y = upscale_tiled(up, x, tile=256)
            t1 = time.perf_counter()
            blend_seams(y[0].permute(1, 2, 0).numpy(), template)
            ups.append(t1 - t)
            blends.append(time.perf_counter() - t1)
    total = [a + b for a, b in zip(ups, blends)]
    return {"input": list(x.shape[2:]), "output": list(y.shape[2:]), "median_s": round(statistics.median(total), 4),
            "upscale_median_s": round(statistics.median(ups), 4), "blend_median_s": round(statistics.median(blends), 4),
            "threads": torch.get_num_threads()}


def picture(template, train_srgb, gen_srgb, path) -> None:
    """Training atlases (top row) and generated ones (second row), then the template dressed in
    each, front and three-quarter (rows three and four)."""
    from facegen.io.images import write_image
    from facegen.render import Camera, draw_text, render, side_by_side
    from facegen.texture.atlas import preview_colors, preview_mesh
    from facegen.texture.runs import image_grid

    k = min(4, len(train_srgb), len(gen_srgb))
    atlases = image_grid(np.concatenate([train_srgb[:k], gen_srgb[:k]]), k, gap=4)
    verts, tris, corner_uvs = preview_mesh(template, levels=1)
    heads = []
    for row in (train_srgb[:k], gen_srgb[:k]):
        tiles = []
        for img in row:
            colors = preview_colors(len(verts), tris, corner_uvs, img.astype(np.float64) / 255.0)
            tiles.append(side_by_side([render(verts, tris, colors, Camera(view=v, width=128, height=128))
                                       for v in ("front", "three_quarter")], gap=0))
        heads.append(side_by_side(tiles, gap=4))
    width = atlases.shape[1]

    def fit(img):
        h = max(1, round(img.shape[0] * width / img.shape[1]))
        import torch.nn.functional as F

        t = torch.from_numpy(img).permute(2, 0, 1)[None].float()
        return F.interpolate(t, size=(h, width), mode="area")[0].permute(1, 2, 0).round().byte().numpy()

    rows = [atlases] + [fit(h) for h in heads]
    gap = np.full((6, width, 3), 255, np.uint8)
    out = np.concatenate([x for r in rows for x in (r, gap)][:-1])
    out = draw_text(out, "top: training maps / generated maps; below: the template dressed in them", 8, 18, 16,
                    color=(1, 1, 1))
    write_image(path, out)


# Crops (y, x, h, w) of the 2048 x 1024 atlas where the layout's fine lines are: mouth, eye, brow.
UPSCALER_CROPS = ((480, 380, 200, 300), (250, 280, 200, 300), (150, 180, 200, 300))


def upscaler_picture(up, hr_srgb: np.ndarray, path) -> None:
    """Columns bicubic / upscaler / real of a held-out map shrunk x scale, at the UPSCALER_CROPS."""
    from facegen.io.images import write_image
    from facegen.render import draw_text
    from facegen.texture.upscaler import atlas_downscale, bicubic_up, upscale_tiled

    hr = torch.from_numpy(np.ascontiguousarray(hr_srgb.transpose(2, 0, 1), dtype=np.float32))[None]
    low = atlas_downscale(hr, up.cfg.scale)
    with torch.no_grad():
        cols = [bicubic_up(low, up.cfg.scale), upscale_tiled(up, low), hr]
    gap = 4
    rows = []
    for y, x, h, w in UPSCALER_CROPS:
        tiles = [c[0, :, y: y + h, x: x + w].clamp(0, 1).permute(1, 2, 0).numpy() for c in cols]
        rows.append(np.concatenate([t for tile in tiles for t in (tile, np.ones((h, gap, 3)))][:-1], 1))
    blank = np.ones((gap, rows[0].shape[1], 3))
    out = np.round(np.concatenate([r_ for r in rows for r_ in (r, blank)][:-1]) * 255).astype(np.uint8)
    out = np.concatenate([np.full((26, out.shape[1], 3), 255, np.uint8), out])
    out = draw_text(out, f"bicubic / upscaler / real map (held out), shrunk x{up.cfg.scale} and upscaled back", 6, 19, 15)
    write_image(path, out)


def run_record(folder: Path) -> dict:
    cfg = json.loads((folder / "config.json").read_text())
    return {"progress": cfg.get("progress", {}), "train": cfg.get("train", {}), "params": cfg.get("params", {}),
            "data": cfg.get("data", {}), "torch": cfg.get("torch_version"), "gan": cfg.get("gan", {}),
            "upscaler": cfg.get("upscaler", {}), "init": cfg.get("init")}


KIT_NOTICE = ("Trained on procedural albedo maps in the UV layout of the ICT-FaceKit head model "
              "(MIT License, Copyright (c) 2020 USC Institute for Creative Technologies).")


def gan_verdict(r: dict, rec: dict) -> str:
    """The card's verdict, from the numbers."""
    q = r["quality"]
    f, c, t, m = q["fid_features"], q["fid_region_lab"], q["tones"], q["nearest_train"]
    kimg = rec["progress"].get("kimg", 0)
    ff = f["generated_vs_heldout"] / max(f["floor_train_vs_heldout"], 1e-9)
    fc = c["generated_vs_heldout"] / max(c["floor_train_vs_heldout"], 1e-9)
    out = [f"Under-trained: {kimg:.0f} thousand images is a few percent of what a StyleGAN needs."]
    if rec["gan"].get("mean_base"):
        out.append("With the mean base (docs/textures.md) every map has the atlas's layout — lips, brows, eyelids, "
                   "hairline and scalp where the training maps have them — from the first step; what the network "
                   "adds to it is still blotchy.")
    else:
        out.append("The generated maps do not have the atlas's layout — no lips, brows, hairline or beard where "
                   "the atlas has them, a mottled texture instead.")
    out.append(f"The Fréchet distances are {ff:.0f}x and {fc:.0f}x their floors; the maps hit "
               f"{t['coverage']:.0%} of the training set's tone bins.")
    if m["median_ratio"] >= 1:
        out.append(f"Generated maps sit no closer to their nearest training map than held-out ones do (median "
                   f"ratio {m['median_ratio']:.2f})" + ("; with distances this large that says they are unlike "
                                                         "every training map, not that they are novel faces."
                                                         if m["median_ratio"] > 3 else "."))
    else:
        out.append(f"Generated maps sit closer to their nearest training map than held-out ones do (median ratio "
                   f"{m['median_ratio']:.2f}): a sign of memorization.")
    out.append(f"The seam target is met by the seam blending, not by the network ({q['seams_raw']['ratio']:.1f} "
               "before it).")
    out.append("Train it on a GPU (`facegen train texture --resume` continues this run's state if it is kept) "
               "before relying on it; `textures: {source: procedural}` is the alternative meanwhile.")
    return "\n".join(textwrap.wrap(" ".join(out), 100))


def gan_card(r: dict, rec: dict, folder: Path, note: str = "") -> str:
    q, s = r["quality"], r["speed"]
    f, c, t, m, se = q["fid_features"], q["fid_region_lab"], q["tones"], q["nearest_train"], q["seams"]
    p = rec["progress"]
    size = (folder / "weights.safetensors").stat().st_size / 1e6
    base = "; mean base (`--mean-base`)" if rec["gan"].get("mean_base") else ""
    return f"""# texture-gan: StyleGAN2-ADA-style albedo atlas generator

Random albedo atlases (both UDIM tiles of the ICT skin side by side) at 256 x 128, upscaled by
`texture-upscaler` to 2048 x 1024. Architecture and training: docs/textures.md.

| | |
|---|---|
| data | `facegen data albedo --count 300 --seed 0` (procedural, chromophore skin model), shrunk to 128 px per tile |
| generator | {rec['params'].get('generator', 0):,} parameters (mapping 4 x 128, synthesis 4x8 .. 128x256, channels <= 128{base}); discriminator {rec['params'].get('discriminator', 0):,} |
| recipe | batch {rec['train'].get('batch_size')}, Adam lr {rec['train'].get('lr')}, betas (0, 0.99), R1 gamma {rec['train'].get('r1_gamma')} every {rec['train'].get('r1_interval')}, style mixing {rec['train'].get('style_mixing')}, EMA {rec['train'].get('ema_kimg')} kimg, ADA target {rec['train'].get('ada_target')} ({rec['train'].get('ada_kimg')} kimg speed) |
| training | {p.get('kimg', 0):.1f} kimg ({p.get('step', 0)} steps) in {p.get('seconds', 0) / 60:.0f} min on this 2-core CPU ({r['cpu']}), torch {rec['torch']}{note or ', one thread'}; final ADA p {p.get('augment_p', 0):.3f} |
| weights | `weights.safetensors` (the EMA generator), {size:.1f} MB float32 |

## Numbers (`benchmarks/textures.py`, results in `benchmarks/results/textures.json`)

{q['counts']['generated']} generated maps, {q['counts']['train']} training maps, {q['counts']['heldout']} held-out maps (`facegen data albedo --count 100 --seed 1`), at 256 x 128.

| measure | generated | floor (training vs held-out) |
|---|---|---|
| Fréchet distance, 116-d atlas features | {f['generated_vs_heldout']:.2f} | {f['floor_train_vs_heldout']:.2f} |
| Fréchet distance, region mean CIELAB (forehead, cheeks, lips, scalp) | {c['generated_vs_heldout']:.2f} | {c['floor_train_vs_heldout']:.2f} |

| measure | value | target |
|---|---|---|
| skin-tone coverage (ITA bins of the training set also hit) | {t['coverage']:.2f}; ITA training {t['train_range_deg'][0]:.0f}..{t['train_range_deg'][1]:.0f} deg, generated {t['generated_range_deg'][0]:.0f}..{t['generated_range_deg'][1]:.0f} deg | covers the training range |
| nearest training map, median distance: generated / held-out | {m['generated']['median']:.2f} / {m['heldout']['median']:.2f} (ratio {m['median_ratio']:.2f}) | ratio >= 1 (no memorization) |
| UV seam colour jump / neighbour jump (upscaled maps, as shipped: seams blended) | {se['ratio']:.2f} ({se['seam_jump']:.2f} / {se['neighbour_jump']:.2f}); the networks' own output {q['seams_raw']['ratio']:.1f} | <= 1.5 |
| GAN samples per second, 256 x 128, batches of {s['gan']['batch']} | {s['gan']['samples_per_s']:.1f} ({s['gan']['threads']} threads) | >= 16 |

Tone histograms (10-degree ITA bins): `tones` in the results file. Picture: docs/textures-eval.png.

## Verdict

{gan_verdict(r, rec)}

## Licence

{KIT_NOTICE}
"""


def upscaler_verdict(u: dict, up_cfg: dict) -> str:
    """The card's verdict, from the numbers."""
    gain, hf = u.get("psnr_gain_db", float("nan")), u.get("hf_ratio_model", float("nan"))
    psnr_ok, hf_ok = gain >= 1.0, 0.8 <= hf <= 1.2
    out = []
    if psnr_ok and hf_ok:
        out.append("Both quality targets are met.")
    elif psnr_ok:
        out.append(f"The PSNR target is met ({gain:+.2f} dB over bicubic); the high-frequency energy target is "
                   f"missed ({hf:.2f} of the real maps', target 0.8-1.2).")
    elif hf_ok:
        out.append(f"The energy target is met ({hf:.2f}); the PSNR target is missed ({gain:+.2f} dB, target +1).")
    else:
        out.append(f"Both quality targets are missed: {gain:+.2f} dB over bicubic (target +1) and "
                   f"{hf:.2f} of the real maps' high-frequency energy (target 0.8-1.2).")
    if up_cfg.get("layout_texels"):
        out.append("What the network gains over bicubic is mostly the layout detail map: lip, eyelid and brow lines "
                   "and island borders lie at the same texels in every map, so their sharp edges are predictable "
                   "from where a texel is, though not from the 256 x 128 input.")
    if not hf_ok:
        out.append("The rest of the maps' fine detail (pores, freckles, moles) lies below the input's resolution and "
                   "differs from map to map: an output holding the real maps' energy with detail it cannot predict "
                   "loses about 2 dB against bicubic (`benchmarks/upscale_bound.py`), so the energy target and the "
                   "PSNR target pull against each other on these maps (docs/textures.md).")
    out.append("The speed target is met." if u.get("speed_ok", True) else "The speed target is missed.")
    return "\n".join(textwrap.wrap(" ".join(out), 100))


def upscaler_card(r: dict, rec: dict, folder: Path, note: str = "") -> str:
    u, s = r["quality"].get("upscaler", {}), r["speed"]
    p, cfg = rec["progress"], rec["upscaler"]
    size = (folder / "weights.safetensors").stat().st_size / 1e6
    u = {**u, "speed_ok": s["upscale"]["median_s"] <= 1.0}
    layout = ""
    if cfg.get("layout_texels"):
        h, w = cfg["layout"]
        layout = (f"| layout detail | the mean fine detail of the 300 training maps at each of the "
                  f"{cfg['layout_texels']:,} texels where it is largest ({rec['train'].get('layout_fraction', 0):.0%} "
                  f"of the {h * cfg['scale']} x {w * cfg['scale']} atlas), times a learned per-texel gain |\n")
    init = ""
    if rec.get("init"):
        ip = rec["init"].get("progress", {})
        init = (f", started from {rec['init'].get('from')} ({ip.get('step', 0):,} steps, "
                f"{ip.get('seconds', 0) / 60:.0f} min)")
    return f"""# texture-upscaler: ESRGAN-style x8 albedo upscaler

Takes `texture-gan`'s 256 x 128 atlases to 2048 x 1024 (1024 px per UDIM tile) in three x2
pixel-shuffle stages on a residual-in-residual dense trunk, plus a detail map of the atlas's
layout; tiled inference with enough context that tiles leave no seams. Architecture,
degradations and loss: docs/textures.md.

| | |
|---|---|
| data | `facegen data albedo --count 300 --seed 0` (procedural, 2048 x 1024), up to {rec['train'].get('max_images')} maps in memory, {rec['train'].get('crop')}-px crops |
| network | {rec['params'].get('upscaler', 0):,} parameters |
{layout}| recipe | L1 + {rec['train'].get('hf_weight')} x high-pass L1, Adam {rec['train'].get('lr')}, batch {rec['train'].get('batch_size')}, no GAN phase |
| training | {p.get('step', 0):,} steps in {p.get('seconds', 0) / 60:.0f} min on this 2-core CPU ({r['cpu']}), torch {rec['torch']}{init}{note} |
| weights | `weights.safetensors`, {size:.2f} MB float32 |

## Numbers (`benchmarks/textures.py`, results in `benchmarks/results/textures.json`)

On {u.get('maps', '?')} held-out maps (`--seed 1`) shrunk x8 in linear light and upscaled back:

| measure | upscaler | bicubic | target |
|---|---|---|---|
| PSNR (8-bit sRGB) | {u.get('psnr_model_db', float('nan')):.2f} dB | {u.get('psnr_bicubic_db', float('nan')):.2f} dB | >= bicubic + 1 dB |
| high-frequency energy / the real map's | {u.get('hf_ratio_model', float('nan')):.2f} | {u.get('hf_ratio_bicubic', float('nan')):.2f} | 0.8 .. 1.2 |
| one atlas, 256 x 128 -> 2048 x 1024: tiled upscaling + seam blending | {s['upscale']['median_s']:.2f} s ({s['upscale']['upscale_median_s']:.2f} + {s['upscale']['blend_median_s']:.2f}; {s['upscale']['threads']} threads) | | <= 1 s |

## Verdict

{upscaler_verdict(u, cfg)}

## Licence

{KIT_NOTICE}
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gan", default="models/texture-gan")
    ap.add_argument("--upscaler", default="models/texture-upscaler")
    ap.add_argument("--data", required=True)
    ap.add_argument("--heldout", required=True)
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--upscaler-maps", type=int, default=8)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/textures.json"))
    ap.add_argument("--picture", type=Path)
    ap.add_argument("--upscaler-picture", type=Path, help="bicubic / upscaler / real crops of a held-out map")
    ap.add_argument("--cards", action="store_true", help="write MODEL_CARD.md in both model folders")
    ap.add_argument("--cards-only", action="store_true", help="rewrite the cards from an existing --out file")
    ap.add_argument("--gan-note", default="", help="for the GAN card's training row, e.g. ', beside ...'")
    ap.add_argument("--upscaler-note", default="", help="for the upscaler card's training row")
    args = ap.parse_args()
    if args.cards_only:
        result = json.loads(args.out.read_text())
        write_cards(args, result)
        return

    from facegen.template import load_template
    from facegen.texture import from_srgb8, load_albedo_set, to_srgb8
    from facegen.texture.evaluate import seam_report, texture_report, upscaled_samples
    from facegen.texture.sample import load_texture_gan, load_upscaler, sample_albedo

    template = load_template()
    G, up = load_texture_gan(args.gan), load_upscaler(args.upscaler)
    speed = {"gan": gan_speed(G), "upscale": upscale_speed(G, up, template)}
    print(json.dumps(speed))
    train_set, held_set = load_albedo_set(args.data), load_albedo_set(args.heldout)
    px = G.cfg.out_height
    train = from_srgb8(np.asarray(train_set.stack(px)))
    held = from_srgb8(np.asarray(held_set.stack(px)))
    gen = sample_albedo(G, args.count, 0)
    gen_full, gen_raw = upscaled_samples(G, up, template, 16, 0)
    held_full = [held_set.image(i, linear=False).astype(np.float32) / 255.0
                 for i in range(min(args.upscaler_maps, len(held_set)))]
    quality = texture_report(template, gen, train, held, generated_full=gen_full, upscaler=up,
                             heldout_full_srgb=held_full, seed=0)
    quality["seams_raw"] = seam_report(template, gen_raw)
    if "upscaler" in quality:
        quality["upscaler"]["maps"] = len(held_full)
    result = {"command": "python benchmarks/textures.py " + " ".join(sys.argv[1:]), "cpu": cpu_name(),
              "gan": str(args.gan), "upscaler": str(args.upscaler), "speed": speed, "quality": quality}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: quality[k] for k in ("fid_features", "fid_region_lab", "seams")}))
    print(json.dumps(quality.get("upscaler")))
    if args.picture:
        picture(template, to_srgb8(train[:4]), to_srgb8(gen[:4]), args.picture)
    if args.upscaler_picture and held_full:
        upscaler_picture(up, held_full[min(3, len(held_full) - 1)], args.upscaler_picture)
    if args.cards:
        write_cards(args, result)
    print(f"wrote {args.out}")


def write_cards(args, result: dict) -> None:
    gan, up = Path(args.gan), Path(args.upscaler)
    (gan / "MODEL_CARD.md").write_text(gan_card(result, run_record(gan), gan, args.gan_note))
    (up / "MODEL_CARD.md").write_text(upscaler_card(result, run_record(up), up, args.upscaler_note))


if __name__ == "__main__":
    main()
