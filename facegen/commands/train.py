"""`facegen train shape` and `facegen train export`: the shape model. The texture networks'
commands (train texture, train upscaler) are in commands/texture.py."""

from __future__ import annotations

import click

from .common import SRC_HELP, user_errors


@click.group()
def train():
    """Train models (resumable; checkpoints every few minutes; see the docs below).

    \b
    Docs:
      train shape, train export          docs/shape-model.md
      train texture, train upscaler      docs/textures.md
    """


@train.command("shape")
@click.option("--data", type=click.Path(), required=True, help="Dataset folder (facegen data ict / import).")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Model folder to write, e.g. models/NAME.")
@click.option("--kind", type=click.Choice(["part", "global"]), default="part", show_default=True,
              help="part: the thesis's part-based VAE; global: the CoMA-style baseline, same latent size.")
@click.option("--epochs", type=click.IntRange(min=1), default=70, show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=8e-4, show_default=True)
@click.option("--contrastive", type=click.Choice(["sampled", "all", "none"]),
              help="Locality loss (eq. 2.6): all = every part each step; sampled = one random part per face, "
                   "scaled by the part count (same expectation, 1 extra decode instead of P); none = ablation. "
                   "Default: sampled for --kind part, none for --kind global.")
@click.option("--w-con", type=click.FloatRange(min=0), default=1e-4, show_default=True,
              help="Contrastive weight at epoch 0.")
@click.option("--w-con-growth", type=click.FloatRange(min=0), default=1.1, show_default=True,
              help="Factor on the contrastive weight per epoch.")
@click.option("--reduction", type=click.Choice(["mean", "sum"]), default="sum", show_default=True,
              help="L1 terms as the L1 norms (sums over coordinates) of eq. 2.4 and 2.6, or as means, "
                   "which makes the 1e-3 KL term 3V times as strong (docs/shape-model.md).")
@click.option("--augment", type=click.Choice(["none", "rotate"]), default="none", show_default=True,
              help="rotate: mix each batch face with another training face, mean + cos t (x_i - mean) + "
                   "sin t (x_j - mean), which keeps a Gaussian shape distribution (docs/shape-model.md).")
@click.option("--part-dims", help="Sub-latent size per part by hand, e.g. nose=16,ears=17 (others keep 8).")
@click.option("--latent-budget", type=click.IntRange(min=1),
              help="Split this many latent numbers over the parts, greedily on each part's PCA spectrum of the "
                   "training split; prints and stores the sizes and each part's linear floor (docs/shape-model.md).")
@click.option("--decoder-fc", type=click.Choice(["dense", "block"]), default="dense", show_default=True,
              help="block: each sub-latent feeds only the coarse vertices of its part and a band around it, so the "
                   "first layer's size follows the parts, not the latent.")
@click.option("--fc-band-mm", type=click.FloatRange(min=0), default=10.0, show_default=True,
              help="Band around each part that its block reaches (--decoder-fc block).")
@click.option("--encoder-head-channels", type=click.IntRange(min=1),
              help="Project each encoder's coarsest features to this many channels per vertex before its mu / "
                   "logvar heads (default: no projection), so the heads stay small when sub-latents grow.")
@click.option("--part-mix", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Share of every batch replaced by part-mixed faces: each part from another face of the batch, "
                   "blended across the part boundaries (docs/shape-model.md).")
@click.option("--mix-band-mm", type=click.FloatRange(min=0, min_open=True), default=8.0, show_default=True,
              help="Width of the blend band around each part boundary (--part-mix).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True,
              help="CPU threads (0: all cores). Give 1 to each of two runs sharing 2 cores: OpenMP threads "
                   "that wait on a descheduled sibling make a contended 2-thread run several times slower.")
@click.option("--checkpoint-minutes", type=click.FloatRange(min=0), default=3.0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def train_shape_cmd(data, out, kind, epochs, batch_size, lr, contrastive, w_con, w_con_growth, reduction, augment,
                    part_dims, latent_budget, decoder_fc, fc_band_mm, encoder_head_channels, part_mix, mix_band_mm, seed,
                    threads, checkpoint_minutes, resume, src):
    """Train the part-based graph VAE (or the CoMA-style baseline) on a dataset.

    Under torchrun it trains data-parallel (gloo on CPU, NCCL on GPU) with the same results.

    \b
    Examples:
      facegen train shape --data data/ict1000 --out models/shape-ict
      facegen train shape --data data/ict1000 --out models/shape-ict --resume
      facegen train shape --data data/ict1000 --out runs/coma --kind global
      facegen train shape --data data/ict1000 --out runs/b128 --latent-budget 128 --decoder-fc block --part-mix 0.5
      torchrun --nproc-per-node 2 -m facegen train shape --data data/ict1000 --out runs/ddp
    """
    from ..shape.train import TrainConfig, shape_model_config, train_shape

    if part_dims and latent_budget:
        raise click.UsageError("give --part-dims or --latent-budget, not both")
    if contrastive is None:
        contrastive = "sampled" if kind == "part" else "none"
    config = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, contrastive=contrastive, w_con=w_con,
                         w_con_growth=w_con_growth, reduction=reduction, augment=augment, part_mix=part_mix,
                         mix_band_mm=mix_band_mm, seed=seed, threads=threads, checkpoint_minutes=checkpoint_minutes)
    model_config = shape_model_config(data, kind=kind, part_dims=part_dims, decoder_fc=decoder_fc,
                                      fc_band_mm=fc_band_mm, encoder_head_channels=encoder_head_channels, src=src)
    final = train_shape(data, out, model_config=model_config, config=config, resume=resume, src=src,
                        latent_budget=latent_budget)
    if final:
        click.echo(f"epoch {final['epoch']}: validation error {final['val_mm']:.3f} mm; model in {out}")


@train.command("export")
@click.argument("run", type=click.Path(file_okay=False))
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--half/--full", default=True, show_default=True, help="Store weights as float16 (half the size).")
@click.option("--prior/--no-prior", default=True, show_default=True,
              help="Standardize the latent and fit the sampling prior to the training faces (docs/shape-model.md).")
@click.option("--data", type=click.Path(), help="Dataset for the prior (default: the one the run recorded).")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def train_export(run, out, half, prior, data, src):
    """Copy a finished training run to a model folder for shipping (no optimizer state).

    \b
    Examples:
      facegen train export runs/shape-ict models/shape-ict
      facegen train export runs/coma models/shape-ict-coma --full
    """
    from ..shape.export import export_shape_model

    fitted = export_shape_model(run, out, half=half, prior=prior, data=data, src=src)
    if fitted is None:
        click.echo(f"exported {run} to {out}")
    else:
        click.echo(f"exported {run} to {out} (prior fitted on {fitted['faces']} training faces)")
