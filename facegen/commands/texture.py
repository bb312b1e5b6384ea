"""The texture side's commands: `facegen data albedo`, `data import-albedo`, `train texture`,
`train upscaler`, `eval texture` and the `texture` group with `texture sample` (docs/textures.md).

They sit beside the shape commands in the data, train and eval groups; :func:`register` puts
them there (facegen.commands does it for the real CLI).
"""

from __future__ import annotations

import json

import click

from .common import SRC_HELP, user_errors, write_json


def _train_size(value: int) -> int | None:
    return None if value == 0 else value


@click.command("albedo")
@click.option("--count", type=click.IntRange(min=1), required=True, help="Number of maps N.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Set seed S.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Albedo set folder to create.")
@click.option("--size", type=click.IntRange(min=16), default=1024, show_default=True,
              help="Tile size in px: atlases are 2 x SIZE wide, SIZE high.")
@click.option("--train-size", type=click.IntRange(min=0), default=128, show_default=True,
              help="Also store all maps at this tile size in train_<px>.npy for GAN training (0: none).")
@click.option("--no-detail", is_flag=True, help="Leave out pores, freckles and moles.")
@click.option("--overwrite", is_flag=True, help="Replace an existing set at --out.")
@click.option("--picture", type=click.Path(dir_okay=False), help="Also write a PNG sheet of the first 4 maps and heads.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def data_albedo(count, seed, out, size, train_size, no_detail, overwrite, picture, src):
    """Make N procedural albedo atlases (chromophore skin model; docs/textures.md).

    Map i depends only on (seed, i): a larger --count extends a smaller one.

    \b
    Examples:
      facegen data albedo --count 300 --seed 0 --out data/albedo
      facegen data albedo --count 8 --size 256 --train-size 64 --out data/albedo-small
    """
    from ..template import load_template
    from ..texture import AlbedoOptions, albedo_picture, write_albedo_set

    template = load_template(src)
    options = AlbedoOptions(detail=not no_detail)
    ds = write_albedo_set(template, count, seed, out, tile_px=size, options=options, overwrite=overwrite,
                          train_px=_train_size(train_size))
    click.echo(f"wrote {len(ds)} albedo atlases of {2 * size}x{size} to {out}"
               + (f" (+ train_{train_size}.npy)" if train_size else ""))
    if picture:
        from ..io.images import write_image

        write_image(picture, albedo_picture(template, seed, tuple(range(min(4, count))), options=options))
        click.echo(f"wrote {picture}")


@click.command("import-albedo")
@click.argument("folder", type=click.Path())
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Albedo set folder to create.")
@click.option("--size", type=click.IntRange(min=4), help="Required tile size in px (default: that of the first map).")
@click.option("--train-size", type=click.IntRange(min=0), default=128, show_default=True,
              help="Also store all maps at this tile size in train_<px>.npy (0: none).")
@click.option("--overwrite", is_flag=True, help="Replace an existing set at --out.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def data_import_albedo(folder, out, size, train_size, overwrite, src):
    """Import a studio's albedo atlases (every .png / .exr / .tif / .tiff in FOLDER).

    Each map must be RGB or RGBA, in the template's UV layout (two UDIM tiles side by side,
    width = 2 x height), all the same size. Integer images are sRGB; float images (EXR) are
    linear. A bad file is refused, naming it, and nothing is written.

    \b
    Examples:
      facegen data import-albedo scans/albedo --out data/studio-albedo
      facegen data import-albedo scans/albedo --size 2048 --out data/studio-albedo
    """
    from ..template import load_template
    from ..texture.albedo_import import import_albedo

    template = load_template(src)
    ds = import_albedo(folder, out, template, tile_px=size, overwrite=overwrite, train_px=_train_size(train_size))
    click.echo(f"imported {len(ds)} albedo atlases of {2 * ds.tile_px}x{ds.tile_px} to {out}")


@click.command("texture")
@click.option("--data", type=click.Path(), required=True, help="Albedo set (facegen data albedo / import-albedo).")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Run / model folder, e.g. models/NAME.")
@click.option("--height", type=click.IntRange(min=8), default=128, show_default=True,
              help="GAN tile size (atlas HEIGHT x 2 HEIGHT); the set must have (or be shrunk to) it.")
@click.option("--latent", type=click.IntRange(min=2), default=128, show_default=True, help="z and w size.")
@click.option("--mapping-layers", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--channel-base", type=click.IntRange(min=8), default=2048, show_default=True)
@click.option("--channel-max", type=click.IntRange(min=4), default=128, show_default=True)
@click.option("--kimg", type=click.FloatRange(min=0, min_open=True), default=500.0, show_default=True,
              help="Stop after this many thousand real images.")
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), help="Stop after this much wall time.")
@click.option("--batch-size", type=click.IntRange(min=2), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=0.0025, show_default=True)
@click.option("--gamma", type=click.FloatRange(min=0), default=0.5, show_default=True, help="R1 weight.")
@click.option("--ada/--no-ada", default=True, show_default=True, help="Adaptive discriminator augmentation.")
@click.option("--ada-target", type=click.FloatRange(0, 1), default=0.6, show_default=True)
@click.option("--ada-kimg", type=click.FloatRange(min=0, min_open=True), default=100.0, show_default=True,
              help="Thousand images for p to move by 1.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--mean-base", is_flag=True,
              help="Generate maps as the training maps' mean plus what the network adds (docs/textures.md).")
@click.option("--low-rank", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --mean-base: low frequencies only from the training maps' K principal modes, "
                   "the network adding detail above them (docs/textures.md).")
@click.option("--low-sigma", type=click.FloatRange(min=0, min_open=True), default=2.0, show_default=True,
              help="Blur (texels) splitting low from high frequencies for --low-rank.")
@click.option("--fill-outside", is_flag=True,
              help="skin-params: decoded texels off the UV islands get the map's mean island colour.")
@click.option("--coef-prior", is_flag=True,
              help="With --low-rank: draw the modes' coefficients from a kernel density over the training maps' own "
                   "(the synthesis conditioned on them) instead of learning them (docs/textures.md).")
@click.option("--coef-bandwidth", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=0.3,
              show_default=True, help="--coef-prior: the kernel's width, in the coefficients' standard deviations.")
@click.option("--output", type=click.Choice(["rgb", "skin-params"]), default="rgb", show_default=True,
              help="What G makes: sRGB atlases, or skin-model parameter maps (melanin, hemoglobin, hair, "
                   "residual; colour by texture/skinparams.py), the maps fitted per texel for training.")
@click.option("--decode-scale", type=click.IntRange(min=1), default=1, show_default=True,
              help="skin-params: decode colour at this multiple of --height.")
@click.option("--checkpoint-minutes", type=click.FloatRange(min=0), default=3.0, show_default=True)
@click.option("--sample-minutes", type=click.FloatRange(min=0), default=5.0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--dry-run", is_flag=True, help="Print the resolved options as JSON and stop.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@click.option("--threads", type=click.IntRange(min=1), help="torch threads (default: torch's own choice).")
@user_errors
def train_texture(data, out, height, latent, mapping_layers, channel_base, channel_max, kimg, minutes, batch_size,
                  lr, gamma, ada, ada_target, ada_kimg, seed, mean_base, low_rank, low_sigma, fill_outside, coef_prior, coef_bandwidth,
                  output, decode_scale, checkpoint_minutes, sample_minutes, resume, dry_run, src, threads):
    """Train the StyleGAN2-ADA-style texture generator on an albedo set.

    Writes weights.safetensors + config.json (the EMA generator) every --checkpoint-minutes,
    sample grids in samples/, log.jsonl, and a resumable training state.

    \b
    Examples:
      facegen train texture --data data/albedo --out models/texture-gan --minutes 85
      facegen train texture --data data/albedo --out models/texture-gan --resume --minutes 30
    """
    from ..texture import load_albedo_set
    from ..texture.gan import GanConfig
    from ..texture.train_gan import GanTrainConfig, train_texture_gan

    coef_bank = len(load_albedo_set(data)) if coef_prior else 0
    arch = GanConfig(height=height, width=2 * height, z_dim=latent, w_dim=latent, mapping_layers=mapping_layers,
                     channel_base=channel_base, channel_max=channel_max, mean_base=mean_base, output=output,
                     channels=3 if output == "rgb" else 10, decode_scale=decode_scale, low_rank=low_rank,
                     low_sigma=low_sigma, fill_outside=fill_outside, coef_bank=coef_bank,
                     coef_bandwidth=coef_bandwidth)
    cfg = GanTrainConfig(batch_size=batch_size, lr=lr, kimg=kimg, max_minutes=minutes, r1_gamma=gamma, ada=ada,
                         ada_target=ada_target, ada_kimg=ada_kimg, seed=seed,
                         checkpoint_minutes=checkpoint_minutes, sample_minutes=sample_minutes)
    if dry_run:
        click.echo(json.dumps({"data": data, "out": out, "gan": arch.to_json(), "train": cfg.to_json()}, indent=2))
        return
    if threads:
        import torch

        torch.set_num_threads(threads)
    template = None
    if output == "skin-params":
        from ..template import load_template

        template = load_template(src)
    r = train_texture_gan(data, out, arch, cfg, resume=resume, template=template)
    click.echo(f"step {r.get('step')}, {r.get('kimg')} kimg, augment p {r.get('augment_p', 0):.3f}; model in {out}")


@click.command("upscaler")
@click.option("--data", type=click.Path(), required=True, help="Albedo set with full-size maps.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Run / model folder.")
@click.option("--scale", type=click.Choice(["2", "4", "8"]), default="8", show_default=True)
@click.option("--features", type=click.IntRange(min=4), default=32, show_default=True)
@click.option("--blocks", type=click.IntRange(min=1), default=2, show_default=True, help="RRDB blocks.")
@click.option("--steps", type=click.IntRange(min=1), default=5000, show_default=True)
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), help="Stop after this much wall time.")
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--crop", type=click.IntRange(min=8), default=256, show_default=True, help="High-resolution crop, px.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=2e-4, show_default=True)
@click.option("--hf-weight", type=click.FloatRange(min=0), default=1.0, show_default=True,
              help="Weight of the high-pass L1 term.")
@click.option("--gan-weight", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="Relativistic GAN loss weight (from half-way); 0 trains for PSNR only.")
@click.option("--max-images", type=click.IntRange(min=1), default=64, show_default=True,
              help="Maps held in memory.")
@click.option("--layout-fraction", type=click.FloatRange(0, 1), default=0.08, show_default=True,
              help="Share of the output texels kept in the layout detail map (the mean fine detail of "
                   "the set's maps at each texel); 0 for none, e.g. when maps do not share one UV layout.")
@click.option("--init", "init", help="Start from this upscaler's weights (same architecture).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--checkpoint-minutes", type=click.FloatRange(min=0), default=3.0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--dry-run", is_flag=True, help="Print the resolved options as JSON and stop.")
@user_errors
def train_upscaler_cmd(data, out, scale, features, blocks, steps, minutes, batch_size, crop, lr, hf_weight,
                       gan_weight, max_images, layout_fraction, init, seed, checkpoint_minutes, resume, dry_run):
    """Train the compact ESRGAN-style upscaler on degraded crops of an albedo set.

    \b
    Examples:
      facegen train upscaler --data data/albedo --out models/texture-upscaler --minutes 85
      facegen train upscaler --data data/albedo --out runs/up4 --scale 4 --steps 2000
    """
    from ..texture.train_upscaler import UpscalerTrainConfig, train_upscaler
    from ..texture.upscaler import UpscalerConfig

    arch = UpscalerConfig(scale=int(scale), features=features, blocks=blocks)
    cfg = UpscalerTrainConfig(batch_size=batch_size, crop=crop, lr=lr, steps=steps, max_minutes=minutes,
                              hf_weight=hf_weight, gan_weight=gan_weight, max_images=max_images,
                              layout_fraction=layout_fraction, init=init, seed=seed,
                              checkpoint_minutes=checkpoint_minutes)
    if dry_run:
        click.echo(json.dumps({"data": data, "out": out, "upscaler": arch.to_json(), "train": cfg.to_json()},
                              indent=2))
        return
    r = train_upscaler(data, out, arch, cfg, resume=resume)
    click.echo(f"step {r.get('step')}, L1 {r.get('l1', float('nan')):.4f}; model in {out}")


@click.command("texture")
@click.option("--model", "model_name", help="Texture GAN (default: the shipped texture-gan).")
@click.option("--upscaler", "upscaler_name", help="Upscaler (default: the shipped texture-upscaler if present).")
@click.option("--no-upscaler", is_flag=True, help="Skip the upscaler measures and upscaling.")
@click.option("--data", type=click.Path(), required=True, help="The GAN's training albedo set.")
@click.option("--heldout", type=click.Path(), required=True, help="An albedo set not trained on.")
@click.option("--count", type=click.IntRange(min=2), default=200, show_default=True, help="Generated maps.")
@click.option("--upscaler-maps", type=click.IntRange(min=1), default=8, show_default=True,
              help="Held-out full-size maps for the upscaler measures.")
@click.option("--full-maps", type=click.IntRange(min=0), default=16, show_default=True,
              help="Full-size maps per set for the patch, per-region energy and gamut measures (0: skip; needs "
                   "the upscaler).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--json", "json_out", type=click.Path(dir_okay=False), help="Also write the figures here as JSON.")
@click.option("--picture", type=click.Path(dir_okay=False),
              help="Also write a PNG: generated atlases beside training ones.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def eval_texture(model_name, upscaler_name, no_upscaler, data, heldout, count, upscaler_maps, full_maps, seed,
                 json_out, picture, src):
    """Fidelity, coverage, memorization, upscaler and seam measures (docs/textures.md).

    \b
    Examples:
      facegen eval texture --data data/albedo --heldout data/albedo-heldout --json texture_eval.json
    """
    import numpy as np

    from ..core.errors import BadInputError, MissingInputError
    from ..io.modelstore import resolve_model
    from ..template import load_template
    from ..texture import from_srgb8, load_albedo_set
    from ..texture.evaluate import seam_report, shipped_samples, texture_report
    from ..texture.sample import DEFAULT_UPSCALER, load_texture_gan, load_upscaler, sample_albedo

    template = load_template(src)
    G = load_texture_gan(model_name)
    up = None
    if not no_upscaler:
        if upscaler_name is None:
            try:
                resolve_model(None, DEFAULT_UPSCALER)
            except MissingInputError:  # no default upscaler installed: GAN-resolution measures only
                upscaler_name = False
        if upscaler_name is not False:
            up = load_upscaler(upscaler_name)
    train_set, held_set = load_albedo_set(data), load_albedo_set(heldout)
    px = G.cfg.out_height
    train = from_srgb8(np.asarray(train_set.stack(px)))
    held = from_srgb8(np.asarray(held_set.stack(px)))
    if len(held) < 2:
        raise BadInputError("needs at least 2 held-out maps", path=heldout)
    from ..texture.pixels import to_srgb8

    # as stored and shipped: 8-bit sRGB (the real maps are; float maps differ in the finest bands).
    # With an x8 stage the atlas measures see the shipped full-size maps shrunk as the sets' stacks
    # are: the generator's own output lacks the detail the stage adds, which the stacks hold.
    gen_full, gen_raw, held_full = None, None, None
    if up is not None:
        gen, full, raw = shipped_samples(G, up, template, count, seed, px, keep_full=max(min(count, 16), full_maps))
        gen_full, gen_raw = np.stack(full), np.stack(raw)
        held_full = [held_set.image(i, linear=False).astype(np.float32) / 255.0
                     for i in range(min(upscaler_maps, len(held_set)))]
    else:
        gen = from_srgb8(to_srgb8(sample_albedo(G, count, seed)))
    r = texture_report(template, gen, train, held, generated_full=gen_full, upscaler=up,
                       heldout_full_srgb=held_full, seed=seed)
    if gen_raw is not None:
        r["seams_raw"] = seam_report(template, gen_raw)
    from ..texture.evaluate import full_res_features, full_res_report
    from ..texture.skinparams import gamut_report

    r["gamut"] = {"generated": gamut_report(gen, template), "heldout": gamut_report(held, template)}
    n_full = min(full_maps, len(held_set), len(train_set), 0 if gen_full is None else len(gen_full))
    from ..texture.evaluate import PATCH

    # patches need tiles of at least 4 patches; the held-out maps must be the generated maps' size
    if n_full >= 2 and gen_full.shape[1] >= 4 * PATCH and held_set.tile_px == gen_full.shape[1]:
        held_f = full_res_features((held_set.image(i) for i in range(n_full)), template)
        train_f = full_res_features((train_set.image(i) for i in range(n_full)), template)
        r["full_res"] = full_res_report(full_res_features(gen_full[:n_full], template), train_f, held_f)
        r["gamut"]["generated_full"] = gamut_report(gen_full[:n_full], template)
    # floors: the median over draws of as many training maps (p5..p95; the generated maps' percentile)
    for label, key, fmt in (("Frechet (features)  ", "fid_features", ".2f"), ("Frechet (region Lab)", "fid_region_lab", ".2f"),
                            ("KID (features)      ", "kid_features", ".3f")):
        m = r[key]
        click.echo(f"{label}  generated {m['generated_vs_heldout']:{fmt}}   floor {m['floor_train_vs_heldout']:{fmt}} "
                   f"(p5..p95 {m['floor_p5']:{fmt}}..{m['floor_p95']:{fmt}}; generated at the "
                   f"{100 * m['generated_percentile']:.0f}th percentile of the draws)")
    if "full_res" in r:
        fr = r["full_res"]
        for name in fr["patch_frechet"]:
            pf, pk = fr["patch_frechet"][name], fr["patch_kid"][name]
            click.echo(f"patches {name:<6}        Frechet {pf['generated']:.2f} (floor {pf['floor']:.2f}), KID "
                       f"{pk['generated']:.3f} (floor {pk['floor']:.3f}), HF energy / held-out "
                       f"{fr['hf_ratio'][name]:.2f} (floor {fr['hf_ratio_floor'][name]:.2f}, want 0.8..1.2)")
    g = r["gamut"]
    click.echo(f"out-of-gamut skin     generated {100 * g['generated']['out_of_gamut_share']:.2f} %, held-out "
               f"{100 * g['heldout']['out_of_gamut_share']:.2f} % (want <= 1 %; delta E > {g['heldout']['threshold_delta_e']:g})")
    t = r["tones"]
    click.echo(f"tones (ITA)           coverage {t['coverage']:.2f}; train {t['train_range_deg'][0]:.0f}..{t['train_range_deg'][1]:.0f} deg, "
               f"generated {t['generated_range_deg'][0]:.0f}..{t['generated_range_deg'][1]:.0f} deg")
    m = r["nearest_train"]
    click.echo(f"nearest training map  median generated {m['generated']['median']:.2f}, held-out "
               f"{m['heldout']['median']:.2f} (ratio {m['median_ratio']:.2f}, want >= 1)")
    s = r["seams"]
    click.echo(f"seams                 jump {s['seam_jump']:.2f} vs neighbours {s['neighbour_jump']:.2f} "
               f"(ratio {s['ratio']:.2f}, want <= 1.5)")
    if "seams_raw" in r:
        click.echo(f"seams before blending ratio {r['seams_raw']['ratio']:.2f} (the networks' own output)")
    if "upscaler" in r:
        u = r["upscaler"]
        click.echo(f"upscaler              PSNR {u['psnr_model_db']:.2f} dB vs bicubic {u['psnr_bicubic_db']:.2f} dB "
                   f"(gain {u['psnr_gain_db']:.2f}, want >= -2.5); HF energy ratio {u['hf_ratio_model']:.2f} "
                   f"(bicubic {u['hf_ratio_bicubic']:.2f}, want 0.8..1.2)")
    if json_out:
        write_json(json_out, {"model": str(G.source), "upscaler": str(getattr(up, "source", "")) or None,
                               "data": str(data), "heldout": str(heldout), **r})
    if picture:
        from ..io.images import write_image
        from ..texture.pixels import to_srgb8
        from ..texture.runs import image_grid

        k = min(4, len(train), len(gen))
        write_image(picture, image_grid(np.concatenate([to_srgb8(train[:k]), to_srgb8(gen[:k])]), k, gap=4))
        click.echo(f"wrote {picture}")


@click.group("texture")
def texture():
    """Random albedo atlases from the texture GAN and upscaler (docs/textures.md)."""

@texture.command("sample")
@click.option("--count", type=click.IntRange(min=1), required=True, help="Number of atlases N.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed S; atlas i depends only on (S, i).")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for the atlases.")
@click.option("--model", "model_name", help="Texture GAN folder or name (default: texture-gan).")
@click.option("--upscaler", "upscaler_name", help="Upscaler folder or name (default: texture-upscaler).")
@click.option("--no-upscaler", is_flag=True, help="Write the GAN's resolution, not upscaled.")
@click.option("--exr", is_flag=True, help="Also write linear half-float EXR files.")
@click.option("--psi", type=click.FloatRange(0, 1), default=1.0, show_default=True,
              help="Truncation: below 1 gives more average maps.")
@click.option("--no-seam-blend", is_flag=True,
              help="Keep the networks' output as is (default: colour made continuous across UV seams).")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def texture_sample(count, seed, out, model_name, upscaler_name, no_upscaler, exr, psi, no_seam_blend, src):
    """Write N albedo atlases (8-bit sRGB PNG, optionally EXR) and samples.json.

    \b
    Examples:
      facegen texture sample --count 10 --seed 0 --out out/albedo
      facegen texture sample --count 100 --seed 3 --out out/albedo --exr --psi 0.8
      facegen texture sample --count 4 --out out/low --no-upscaler --model runs/texture-gan
    """
    from ..texture.sample import load_texture_gan, load_upscaler, write_texture_samples

    G = load_texture_gan(model_name)
    up = None if no_upscaler else load_upscaler(upscaler_name)
    template = None
    if not no_seam_blend:
        from ..core.errors import BadInputError
        from ..template import load_template

        template = load_template(src)
        trained_for = (G.model_config.get("template") or {}).get("hash")
        if trained_for and trained_for != template.hash:
            raise BadInputError(f"this GAN makes atlases for template {trained_for}, not the ICT template "
                                f"{template.hash}: pass --no-seam-blend", path=G.source / "config.json",
                                key="template")
    files = write_texture_samples(G, count, seed, out, upscaler=up, exr=exr, psi=psi, template=template)
    click.echo(f"wrote {count} atlases ({len(files)} files) to {out}")


@click.command("texture-detail")
@click.option("--data", type=click.Path(), required=True, help="Albedo set with full-size maps (the training set).")
@click.option("--upscaler", "upscaler_name",
              help="The x8 upscaler the detail completes (default: none, bicubic + the layout map).")
@click.option("--out", type=click.Path(file_okay=False), required=True,
              help="New upscaler folder: the upscaler with its fitted detail synthesizer.")
@click.option("--maps", type=click.IntRange(min=2), default=32, show_default=True, help="Full-size maps fitted.")
@click.option("--hair-px", type=click.IntRange(min=0), default=64, show_default=True,
              help="Condition the detail on the maps' hair opacity, fitted at this tile size (skin parameters); "
                   "0: on the layout alone.")
@click.option("--source-scale", type=click.Choice(["1", "2", "4"]), default="1", show_default=True,
              help="Bicubic base only: the input holds what the map shrunk this much further holds (2 for a "
                   "skin-parameter generator decoding at twice its size), and the detail covers those scales too.")
@click.option("--regions", is_flag=True,
              help="Region-aware noise: face, lips, eyes, scalp and neck each get tiles shaped to their own "
                   "detail's spectrum and distribution (docs/textures.md).")
@click.option("--layout-gain", is_flag=True,
              help="Bicubic base only: the layout map follows each map's own contrast (a per-texel linear function "
                   "of the input's colour) instead of adding the training maps' mean.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace an existing folder at --out.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def train_detail_cmd(data, upscaler_name, out, maps, hair_px, source_scale, regions, layout_gain, seed, overwrite,
                     src):
    """Fit the x8 stage's detail synthesizer (texture/detail.py) to an albedo set's full-size maps.

    
    Examples:
      facegen train texture-detail --data data/albedo300 --upscaler models/texture-upscaler --out runs/tex-up-detail
    """
    import time
    from pathlib import Path

    import numpy as np

    from ..core.errors import BadInputError
    from ..texture import load_albedo_set
    from ..texture.detail import attach_detail, fit_detail, save_bicubic_detail
    from ..texture.sample import load_upscaler

    if Path(out).exists() and not overwrite:
        raise BadInputError("exists; pass --overwrite to replace it", path=out)
    t0 = time.time()
    dataset = load_albedo_set(data)
    up = load_upscaler(upscaler_name) if upscaler_name else None
    hair = None
    template = None
    if hair_px or regions:
        from ..template import load_template

        template = load_template(src)
    if hair_px:
        from ..texture.skinparams import skin_param_stack

        stack = skin_param_stack(dataset, hair_px, template)
        hair = (np.clip(np.asarray(stack[:maps, 2]), -1, 1) + 1) * 0.5
    model = fit_detail(dataset, up, maps=maps, hair_maps=hair, seed=seed, source_scale=int(source_scale),
                       template=template if regions else None, layout_gain=layout_gain)
    extra = {"data": str(data), "maps": min(maps, len(dataset)), "hair_px": hair_px, "seed": seed,
             "energy_calibration": round(model.calibration, 4), "band_gains": list(model.band_gains),
             "source_scale": int(source_scale), "regions": bool(regions), "layout_gain": bool(layout_gain),
             "seconds": round(time.time() - t0, 1),
             "dataset": {k: dataset.meta.get(k) for k in ("source", "count", "tile_px")}}
    if up is None:
        save_bicubic_detail(model, out, extra)
    else:
        attach_detail(up.source, model, out, extra)
    click.echo(f"fitted the detail synthesizer on {min(maps, len(dataset))} maps in {time.time() - t0:.0f} s; "
               f"upscaler + detail in {out}")


def register(root: click.Group) -> None:
    """Add the texture commands to ``root``: to its ``data``, ``train`` and ``eval`` groups, and
    the ``texture`` group itself."""
    for name in ("data", "train", "eval"):
        if name not in root.commands:
            raise RuntimeError(f"facegen CLI has no '{name}' group to extend")
    for group, command in (("data", data_albedo), ("data", data_import_albedo), ("train", train_texture),
                           ("train", train_upscaler_cmd), ("train", train_detail_cmd), ("eval", eval_texture)):
        root.commands[group].add_command(command)
    root.add_command(texture)
