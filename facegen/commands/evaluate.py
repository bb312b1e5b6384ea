"""`facegen eval recon`, `eval samples` and `eval ablation`: the shape model's measures. The
texture networks' report (eval texture) is in commands/texture.py."""

from __future__ import annotations

import json

import click

from .common import SRC_HELP, user_errors, write_json

MODEL_HELP = "Model folder or name (default: the shipped shape-ict)."


@click.group("eval")
def evaluate():
    """Measure models: reconstruction error, sample realism and diversity."""


@evaluate.command("recon")
@click.option("--model", "model_name", help=MODEL_HELP)
@click.option("--data", type=click.Path(), required=True, help="Dataset folder.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), help="Also write the figures here as JSON.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def eval_recon(model_name, data, json_out, src):
    """Mean per-vertex reconstruction error (mm) on the training and validation splits, per part.

    \b
    Examples:
      facegen eval recon --data data/ict1000
      facegen eval recon --model runs/coma --data data/ict1000 --json coma_recon.json
    """
    from ..data import load_dataset
    from ..shape.evaluate import recon_report
    from ..shape.load import load_shape_model

    dataset = load_dataset(data)
    template = dataset.template(src)
    model = load_shape_model(model_name, template)
    report = recon_report(model, dataset, template)
    click.echo(f"{'split':<8}{'faces':>6}{'mean mm':>10}  " + "  ".join(f"{n:>10}" for n in template.parts.names))
    for split in ("train", "val"):
        r = report[split]
        click.echo(f"{split:<8}{r['count']:>6}{r['mean_mm']:>10.3f}  "
                   + "  ".join(f"{r['parts'][n]:>10.3f}" for n in template.parts.names))
    if json_out:
        write_json(json_out, {"model": str(model.source), "data": str(data), **report})


@evaluate.command("samples")
@click.option("--model", "model_name", help=MODEL_HELP)
@click.option("--data", type=click.Path(), required=True, help="Dataset the model was trained on.")
@click.option("--count", type=click.IntRange(min=2), default=1000, show_default=True)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--json", "json_out", type=click.Path(dir_okay=False), help="Also write the figures here as JSON.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def eval_samples(model_name, data, count, seed, json_out, src):
    """Realism (nearest-training-face distance) and diversity (pairwise distance) of random faces.

    \b
    Examples:
      facegen eval samples --data data/ict1000
      facegen eval samples --data data/ict1000 --count 200 --json samples.json
    """
    from ..data import load_dataset
    from ..shape.evaluate import sample_report
    from ..shape.load import load_shape_model

    dataset = load_dataset(data)
    template = dataset.template(src)
    model = load_shape_model(model_name, template)
    r = sample_report(model, dataset, count, seed)
    click.echo(f"nearest training face, median: samples {r['sample_to_train_median_mm']:.3f} mm, "
               f"validation faces {r['val_to_train_median_mm']:.3f} mm (ratio {r['realism_ratio']:.2f}, want <= 1.5)")
    click.echo(f"mean pairwise distance: samples {r['sample_pairwise_mean_mm']:.3f} mm, "
               f"dataset {r['data_pairwise_mean_mm']:.3f} mm (ratio {r['diversity_ratio']:.2f}, want >= 0.8)")
    if json_out:
        write_json(json_out, {"model": str(model.source), "data": str(data), **r})


@evaluate.command("ablation")
@click.option("--model", "model_name", help=MODEL_HELP)
@click.option("--no-contrastive", "nocon_name", help="Model trained without the contrastive loss (method d).")
@click.option("--coma", "coma_name", help="CoMA-style global VAE (baseline).")
@click.option("--data", type=click.Path(), required=True,
              help="Dataset: base faces from its validation split, the linear baseline from its training split.")
@click.option("--faces", type=click.IntRange(min=1), default=4, show_default=True, help="Base faces (validation items).")
@click.option("--part-pca/--no-part-pca", default=True, show_default=True,
              help="Add the part-based PCA baseline (one PCA per part, as many numbers as the model's sub-latents, "
                   "parts blended across the part-mixing bands).")
@click.option("--variant", "variants", multiple=True, metavar="LABEL=MODEL",
              help="Another model run with the full method (a), as a row labelled LABEL; repeatable.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for ablation.md / .csv / .json.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def eval_ablation(model_name, nocon_name, coma_name, data, faces, part_pca, variants, out, src):
    """Table 3.1 of the thesis: a fixed suite of edits (3 per part) on several base faces by each
    method: (a) full, (b) no regularization, (c) global optimization, (d) no contrastive loss,
    a linear PCA model, a part-based PCA model, and the CoMA-style VAE. Mean delta_in, delta_out, residual (mm), ms per edit.

    \b
    Examples:
      facegen eval ablation --data data/ict1000 --out out/ablation
      facegen eval ablation --data data/ict1000 --no-contrastive models/shape-ict-nocon \\
          --coma models/shape-ict-coma --out docs/ablation
      facegen eval ablation --data data/ict1000 --variant "8 per part=runs/shape-ict-v1" --out out/ablation
    """
    from pathlib import Path

    import numpy as np

    from ..core.errors import BadInputError
    from ..data import load_dataset
    from ..io.atomic import atomic_write_bytes
    from ..shape.ablation import run_ablation, table_csv, table_markdown
    from ..shape.load import load_shape_model

    dataset = load_dataset(data)
    template = dataset.template(src)
    model = load_shape_model(model_name, template)
    nocon = load_shape_model(nocon_name, template) if nocon_name else None
    coma = load_shape_model(coma_name, template) if coma_name else None
    extra = []
    for item in variants:
        label, sep, name = item.rpartition("=")
        if not sep or not label.strip() or not name.strip():
            raise BadInputError(f"'{item}': expected LABEL=MODEL", key="--variant")
        extra.append((label.strip(), load_shape_model(name.strip(), template)))
    train_idx, val_idx = dataset.split(float(getattr(model, "training_val_fraction", 0.2)))
    if faces > len(val_idx):
        raise BadInputError(f"the validation split has {len(val_idx)} faces", key="--faces")
    base = np.asarray(dataset.vertices[val_idx[:faces]], np.float64)
    rows = run_ablation(template, base, np.asarray(dataset.vertices[train_idx]), model, no_contrastive=nocon, coma=coma,
                        part_pca=part_pca, variants=extra)
    md = table_markdown(rows)
    click.echo(md)
    # The table three ways: markdown for the docs, CSV for a spreadsheet, JSON with the inputs.
    out = Path(out)
    meta = {"model": str(model.source), "no_contrastive": str(nocon.source) if nocon else None,
            "coma": str(coma.source) if coma else None, "data": str(data), "faces": faces,
            "variants": {label: str(m.source) for label, m in extra}, "rows": rows}
    atomic_write_bytes(out / "ablation.md", md.encode())
    atomic_write_bytes(out / "ablation.csv", table_csv(rows).encode())
    atomic_write_bytes(out / "ablation.json", (json.dumps(meta, indent=1) + "\n").encode())
    click.echo(f"wrote {out}/ablation.md, .csv, .json")
