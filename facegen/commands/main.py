"""The facegen command line: thin click commands over the library.

Exit codes: 0 success, 1 some batch items failed, 2 bad input, 3 missing input (kit, model,
file), 4 output could not be written. Errors print one line naming the file and the key.
"""

from __future__ import annotations

import json
import sys

import click

from .common import SRC_HELP, user_errors, write_json


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="facegen")
def main():
    """facegen: batch generator of 3D face assets on the ICT-FaceKit template.

    \b
    Examples:
      facegen info                                   the template, its parts, installed models
      facegen data ict --count 1000 --seed 0 --out data/ict1000
      facegen data import scans/ --out data/studio   your own registered scans
    """


@main.command()
@click.option("--src", type=click.Path(), help=SRC_HELP)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--picture", type=click.Path(dir_okay=False), help="Also write the part picture (PNG) here.")
@user_errors
def info(src, as_json, picture):
    """Show the face template (vertices and polygons per part, landmarks, hash) and installed models.

    \b
    Examples:
      facegen info
      facegen info --json > template.json
      facegen info --picture docs/parts.png
    """
    from ..io.modelstore import installed_models
    from ..template import load_template, summary

    template = load_template(src)
    s = summary(template)
    models = installed_models()
    s["models"] = [
        {"name": m.name, "kind": m.kind, "path": str(m.path), "template_hash": m.template_hash,
         "matches_template": m.template_hash == template.hash}
        for m in models
    ]
    if picture:
        from ..io.images import write_image
        from ..template.picture import parts_picture

        write_image(picture, parts_picture(template))
    if as_json:
        click.echo(json.dumps(s, indent=2))
        return
    click.echo(f"template   {s['name']}  (hash {s['hash']})")
    click.echo(f"mesh       {s['vertices']} vertices, {s['polygons']} polygons "
               f"({s['quads']} quads, {s['triangles']} triangles; {s['triangulated']} after triangulation)")
    click.echo(f"units      mm, {s['axes']}; UDIM tiles {', '.join(map(str, s['uv_tiles']))}")
    lo, hi = s["bounds_mm"]
    click.echo("bounds     " + "  ".join(f"{a} [{low}, {high}]" for a, low, high in zip("xyz", lo, hi)))
    click.echo(f"symmetry   {'mirror map in x = 0, ' + str(s['midplane_vertices']) + ' vertices on the mid-plane' if s['symmetric'] else 'none (asymmetric template)'}")
    click.echo("parts      (in latent order)")
    for p in s["parts"]:
        click.echo(f"  {p['name']:<12} {p['vertices']:>6} vertices {p['polygons']:>6} polygons"
                   f"{'  (left + right)' if p['paired'] else ''}")
    click.echo(f"landmarks  {len(s['landmarks'])}")
    for lm in s["landmarks"]:
        click.echo(f"  {lm['name']:<26} vertex {lm['vertex']:>5}  {lm['part']}")
    if not models:
        click.echo("models     none installed (searched $FACEGEN_MODELS, ./models and the shipped models/)")
    else:
        click.echo("models")
        for m in s["models"]:
            flag = "" if m["matches_template"] else "  (made for another template)"
            click.echo(f"  {m['name']:<20} {m['kind']:<10} {m['path']}{flag}")
    if picture:
        click.echo(f"wrote {picture}")


@main.group()
def data():
    """Make and import datasets (vertices (N, V, 3) float32 mm; see docs/datasets.md)."""


@data.command("ict")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@click.option("--count", type=click.IntRange(min=1), required=True, help="Number of identities N.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Dataset seed S.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Dataset folder to create.")
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset at --out.")
@user_errors
def data_ict(src, count, seed, out, overwrite):
    """Sample N identities from the kit's 100 identity modes, w_i ~ N(0, 1).

    Item i depends only on (seed, i): a larger --count extends a smaller one.

    \b
    Examples:
      facegen data ict --count 1000 --seed 0 --out data/ict1000
      FACEGEN_ICT_DIR=/path/to/ICT-FaceKit facegen data ict --count 64 --out data/small
    """
    from ..data import sample_ict

    ds = sample_ict(src, count, seed, out, overwrite=overwrite)
    click.echo(f"wrote {len(ds)} faces of {ds.meta['vertex_count']} vertices to {out} (template {ds.template_hash})")


@data.command("import")
@click.argument("folder", type=click.Path())
@click.option("--template", "template_mesh", type=click.Path(dir_okay=False),
              help="Your template OBJ (with UVs); default: the ICT-FaceKit skin.")
@click.option("--parts", type=click.Path(dir_okay=False), help="Parts file for the template (docs/parts.md).")
@click.option("--landmarks", type=click.Path(dir_okay=False), help="Landmarks YAML (name: vertex) for your template.")
@click.option("--units", type=click.Choice(["mm", "cm", "m"]), default="mm", show_default=True,
              help="Unit of the scans and the template.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Dataset folder to create.")
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset at --out.")
@user_errors
def data_import(folder, template_mesh, parts, landmarks, units, src, out, overwrite):
    """Import a studio's registered scans (every .obj / .ply in FOLDER, one topology).

    A mesh with another vertex count or connectivity is refused, naming the file, and nothing
    is written.

    \b
    Examples:
      facegen data import scans/ --out data/studio
      facegen data import scans/ --template head.obj --parts head_parts.yaml --units cm --out data/studio
    """
    from ..data import import_scans

    if template_mesh and not parts:
        raise click.UsageError("--template needs --parts (which vertices make up each part)")
    ds = import_scans(folder, out, template_mesh=template_mesh, parts=parts, landmarks=landmarks,
                      units=units, src=src, overwrite=overwrite)
    click.echo(f"imported {len(ds)} meshes of {ds.meta['vertex_count']} vertices to {out} (template {ds.template_hash})")


@main.group()
def train():
    """Train models (resumable; checkpoints every few minutes; see docs/training.md)."""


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
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--threads", type=click.IntRange(min=0), default=0, show_default=True,
              help="CPU threads (0: all cores). Give 1 to each of two runs sharing 2 cores: OpenMP threads "
                   "that wait on a descheduled sibling make a contended 2-thread run several times slower.")
@click.option("--checkpoint-minutes", type=click.FloatRange(min=0), default=3.0, show_default=True)
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def train_shape_cmd(data, out, kind, epochs, batch_size, lr, contrastive, w_con, w_con_growth, reduction, augment, seed,
                    threads, checkpoint_minutes, resume, src):
    """Train the part-based graph VAE (or the CoMA-style baseline) on a dataset.

    Under torchrun it trains data-parallel (gloo on CPU, NCCL on GPU) with the same results.

    \b
    Examples:
      facegen train shape --data data/ict1000 --out models/shape-ict
      facegen train shape --data data/ict1000 --out models/shape-ict --resume
      facegen train shape --data data/ict1000 --out runs/coma --kind global
      torchrun --nproc-per-node 2 -m facegen train shape --data data/ict1000 --out runs/ddp
    """
    from ..shape.train import TrainConfig, train_shape

    if contrastive is None:
        contrastive = "sampled" if kind == "part" else "none"
    config = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, contrastive=contrastive, w_con=w_con,
                         w_con_growth=w_con_growth, reduction=reduction, augment=augment, seed=seed, threads=threads,
                         checkpoint_minutes=checkpoint_minutes)
    final = train_shape(data, out, kind=kind, config=config, resume=resume, src=src)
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
    from ..io.checkpoint import export_model, read_config

    if not prior:
        export_model(run, out, half=half)
        click.echo(f"exported {run} to {out}")
        return
    import numpy as np
    import torch

    from ..core.errors import BadInputError
    from ..data import load_dataset
    from ..shape.load import load_shape_model
    from ..shape.partvae import fit_prior

    config = read_config(run)
    data = data or config.get("data", {}).get("path")
    if not data:
        raise BadInputError("the run records no dataset; pass --data", key="--data")
    dataset = load_dataset(data)
    template = dataset.template(src)
    model = load_shape_model(run, template)
    train_idx, _ = dataset.split(model.training_val_fraction)
    stats = fit_prior(model, torch.from_numpy(np.array(dataset.vertices[train_idx], np.float32)))
    extra = {"prior": {"data": str(data), "faces": stats["faces"], "method": "standardized latent, full Gaussian",
                       "mean_abs_correlation": stats["mean_abs_correlation"],
                       "max_abs_correlation": stats["max_abs_correlation"]}}
    export_model(run, out, half=half, state=model.state_dict(), extra=extra)
    click.echo(f"exported {run} to {out} (prior fitted on {stats['faces']} training faces)")


MODEL_HELP = "Model folder or name (default: the shipped shape-ict)."


def batch_options(fn):
    """The options `facegen sample` and `facegen edit` share: output, shards, resume, workers."""
    opts = [
        click.option("--out", type=click.Path(), help="Output folder (default: the recipe's 'out')."),
        click.option("--model", "model_name", help="Shape model folder or name (default: the recipe's, then shape-ict)."),
        click.option("--shard", help="Run slice K of N (1-based, e.g. 2/3); the union of the shards equals one run."),
        click.option("--resume", is_flag=True, help="Skip items whose manifest line still verifies; redo the rest."),
        click.option("--overwrite", is_flag=True, help="Redo every item of an earlier run in the folder."),
        click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Worker processes (one torch thread each)."),
        click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                     help="ray: run the items as Ray tasks (pip install 'facegen[ray]')."),
        click.option("--no-pictures", is_flag=True, help="Skip thumbnails and heat maps (faster)."),
        click.option("--src", type=click.Path(), help=SRC_HELP),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


def _run_recipe(recipe, *, model_name, shard, resume, overwrite, jobs, backend, no_pictures, src, picture=None):
    from ..core.errors import EXIT_ITEMS_FAILED
    from ..run.batch import parse_shard, run_batch
    from ..run.heads import load_models

    shard = parse_shard(shard)
    models = load_models(recipe, src, model_name)
    result = run_batch(recipe, models, shard=shard, resume=resume, overwrite=overwrite, jobs=jobs, backend=backend,
                       pictures=not no_pictures, src=src, model_name=model_name)
    msg = f"wrote {len(result.done)} assets to {result.out} in {result.seconds:.1f} s"
    if result.skipped:
        msg += f" ({len(result.skipped)} already done, skipped)"
    click.echo(msg + f"; report: {result.out / 'report.html'}")
    report = json.loads((result.out / "report.json").read_text())
    if report.get("edits"):
        s = report["edits"]
        click.echo(f"{s['edits']} edits: mean delta_in {s['delta_in_mm']:.2f} mm, delta_out {s['delta_out_mm']:.3f} mm, "
                   f"residual {s['residual_mm']:.2f} mm")
    if picture:
        _contact_sheet(result.out, report, picture)
    if result.failed:
        click.echo(f"{len(result.failed)} items failed:", err=True)
        for row in result.failed:
            click.echo(f"  {row['id']} (item {row['index']}): {row['error']}", err=True)
        sys.exit(EXIT_ITEMS_FAILED)


def _contact_sheet(out, report, picture) -> None:
    from ..io.images import read_image, write_image
    from ..render import draw_text, grid

    tiles = []
    for it in report["items"][:12]:
        thumb = out / it["id"] / f"{it['id']}_thumb.png"
        if thumb.is_file():
            tiles.append(draw_text(read_image(thumb), it["id"], 8, 20, 16))
    if tiles:
        write_image(picture, grid(tiles, cols=min(len(tiles), 3)))
        click.echo(f"wrote {picture}")


@main.command()
@click.argument("recipe", type=click.Path(dir_okay=False), required=False)
@click.option("--count", type=click.IntRange(min=0), help="Number of random heads N (overrides the recipe's).")
@click.option("--seed", type=click.IntRange(min=0), help="Seed S; item i depends only on (S, i). Default 0.")
@click.option("--temperature", type=click.FloatRange(min=0), default=1.0, show_default=True,
              help="Without a recipe: scale of the latent draw; below 1 gives more average faces.")
@click.option("--no-textures", is_flag=True, help="Without a recipe: skip the albedo (flat grey material).")
@click.option("--texture-source", type=click.Choice(["gan", "procedural"]), default="gan", show_default=True,
              help="Without a recipe: albedo from the texture GAN + upscaler, or from the procedural skin model.")
@click.option("--resolution", type=click.IntRange(min=16), help="Without a recipe: albedo px per UDIM tile.")
@click.option("--formats", default="obj,glb", show_default=True, help="Without a recipe: obj, glb or both.")
@click.option("--expressions", is_flag=True, help="Without a recipe: add the 53 ARKit shapes as glTF morph targets.")
@click.option("--no-interior", is_flag=True, help="Without a recipe: the skin alone (no eyes, teeth, mouth interior).")
@click.option("--picture", type=click.Path(dir_okay=False), help="Also write a contact sheet of the first heads (PNG).")
@batch_options
@user_errors
def sample(recipe, count, seed, temperature, no_textures, texture_source, resolution, formats, expressions, no_interior,
           picture, out,
           model_name, shard, resume, overwrite, jobs, backend, no_pictures, src):
    """Write textured random heads (OBJ + glTF per asset), from options or a recipe.

    Each asset is a folder: <id>.obj + .mtl + _albedo.png, <id>.glb, a thumbnail; then
    manifest.jsonl and report.json / report.html. Item i depends only on (seed, i).
    Exit 0: all written; 1: some items failed (listed); 2: bad input; 3: missing file; 4: cannot write.

    \b
    Examples:
      facegen sample --count 10 --seed 0 --out out/heads
      facegen sample --count 1000 --seed 7 --out out/crowd --shard 2/3 --resume
      facegen sample recipes/crowd.yaml --jobs 2
    """
    from ..run.recipe import FORMATS, Textures, implicit_recipe, parse_recipe, recipe_model

    if recipe is not None:
        name = model_name or recipe_model(recipe)
        from ..shape.load import model_template

        parsed = parse_recipe(recipe, model_template(name, src), out=out, seed=seed, count=count)
    else:
        if count is None or out is None:
            raise click.UsageError("give a RECIPE, or --count and --out")
        fmts = tuple(f.strip() for f in formats.split(",") if f.strip())
        bad = [f for f in fmts if f not in FORMATS]
        if bad or not fmts:
            raise click.BadParameter(f"'{formats}': expected obj, glb or obj,glb", param_hint="--formats")
        parsed = implicit_recipe(count=count, seed=seed or 0, out=out, model=model_name, temperature=temperature,
                                 textures=Textures(enabled=not no_textures, source=texture_source, resolution=resolution),
                                 formats=fmts, expressions=expressions, interior=False if no_interior else None)
    _run_recipe(parsed, model_name=model_name, shard=shard, resume=resume, overwrite=overwrite, jobs=jobs,
                backend=backend, no_pictures=no_pictures, src=src, picture=picture)


@main.command("edit")
@click.argument("recipe", type=click.Path(dir_okay=False))
@batch_options
@user_errors
def edit_cmd(recipe, out, model_name, shard, resume, overwrite, jobs, backend, no_pictures, src):
    """Run a recipe's edits: drag vertices, optimize only their parts' sub-latents.

    The same recipe schema and outputs as `facegen sample` (docs/recipes.md); each edited
    head also gets its mesh before the edits and a heat map per edit, and the report lists
    delta_in, delta_out and the handle residual of every edit. The whole recipe is checked
    before anything runs.

    \b
    Examples:
      facegen edit recipes/nose-and-lips.yaml
      facegen edit recipes/nose-and-lips.yaml --out out/edits --overwrite
    """
    from ..run.recipe import parse_recipe, recipe_model
    from ..shape.load import model_template

    name = model_name or recipe_model(recipe)
    parsed = parse_recipe(recipe, model_template(name, src), out=out)
    _run_recipe(parsed, model_name=model_name, shard=shard, resume=resume, overwrite=overwrite, jobs=jobs,
                backend=backend, no_pictures=no_pictures, src=src)


@main.command()
@click.argument("recipe", type=click.Path(dir_okay=False))
@click.option("--model", "model_name", help="Shape model whose template the recipe is checked against.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def validate(recipe, model_name, src):
    """Check a recipe without generating: schema, parts, landmarks, base meshes, models.

    Exit 0 when it is good, 2 with the file, line and key of the first problem,
    3 when a model, mesh or the kit is missing. Writes nothing.

    \b
    Examples:
      facegen validate recipes/crowd.yaml
      facegen validate studio/recipe.yaml --model models/studio-shape
    """
    from ..io.modelstore import resolve_model
    from ..run.heads import Models, check_resolution
    from ..run.recipe import parse_recipe, recipe_model
    from ..shape.load import DEFAULT_SHAPE_MODEL, model_template

    name = model_name or recipe_model(recipe)
    template = model_template(name, src)
    parsed = parse_recipe(recipe, template)
    resolve_model(name, DEFAULT_SHAPE_MODEL)
    if parsed.textures.enabled and parsed.textures.source == "gan":
        from ..texture.sample import DEFAULT_GAN, DEFAULT_UPSCALER, load_texture_gan, load_upscaler

        gan = load_texture_gan(parsed.textures.model or DEFAULT_GAN)
        up = None if parsed.textures.upscaler == "none" else load_upscaler(parsed.textures.upscaler or DEFAULT_UPSCALER)
        check_resolution(parsed, Models(None, template, gan, up))
    edits = sum(len(f.edits) for f in parsed.faces)
    click.echo(f"{recipe}: ok — {parsed.count} assets ({len(parsed.faces)} listed, {parsed.random_count} random), "
               f"{edits} edits, formats {', '.join(parsed.formats)}, textures "
               f"{'on' if parsed.textures.enabled else 'off'}, out {parsed.out}")


@main.command()
@click.argument("out", type=click.Path(file_okay=False, exists=True))
@user_errors
def report(out):
    """Merge the shards' manifests of a run folder and rebuild report.json / report.html.

    For runs whose shards ran on different machines and were copied into one folder.
    Exit 1 when items are missing.

    \b
    Examples:
      facegen report out/crowd
    """
    from pathlib import Path

    from ..core.errors import EXIT_ITEMS_FAILED
    from ..run.batch import read_run
    from ..run.manifest import merge_manifests
    from ..run.report import write_report

    out = Path(out)
    run = read_run(out)
    rep = write_report(out, run, merge_manifests(out, len(run["ids"])))
    click.echo(f"{out}: {rep['written']} of {rep['count']} assets; report: {out / 'report.html'}")
    if rep["missing"]:
        click.echo(f"missing: {', '.join(rep['missing'][:20])}" + (" ..." if len(rep["missing"]) > 20 else ""), err=True)
        sys.exit(EXIT_ITEMS_FAILED)


@main.group("eval")
def eval_group():
    """Measure models: reconstruction error, sample realism and diversity."""


@eval_group.command("recon")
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


@eval_group.command("samples")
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


@eval_group.command("ablation")
@click.option("--model", "model_name", help=MODEL_HELP)
@click.option("--no-contrastive", "nocon_name", help="Model trained without the contrastive loss (method d).")
@click.option("--coma", "coma_name", help="CoMA-style global VAE (baseline).")
@click.option("--data", type=click.Path(), required=True,
              help="Dataset: base faces from its validation split, the linear baseline from its training split.")
@click.option("--faces", type=click.IntRange(min=1), default=4, show_default=True, help="Base faces (validation items).")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for ablation.md / .csv / .json.")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def eval_ablation(model_name, nocon_name, coma_name, data, faces, out, src):
    """Table 3.1 of the thesis: a fixed suite of edits (3 per part) on several base faces by each
    method: (a) full, (b) no regularization, (c) global optimization, (d) no contrastive loss,
    a linear PCA model, and the CoMA-style VAE. Mean delta_in, delta_out, residual (mm), ms per edit.

    \b
    Examples:
      facegen eval ablation --data data/ict1000 --out out/ablation
      facegen eval ablation --data data/ict1000 --no-contrastive models/shape-ict-nocon \\
          --coma models/shape-ict-coma --out docs/ablation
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
    train_idx, val_idx = dataset.split(float(getattr(model, "training_val_fraction", 0.2)))
    if faces > len(val_idx):
        raise BadInputError(f"the validation split has {len(val_idx)} faces", key="--faces")
    base = np.asarray(dataset.vertices[val_idx[:faces]], np.float64)
    rows = run_ablation(template, base, np.asarray(dataset.vertices[train_idx]), model, no_contrastive=nocon, coma=coma)
    md = table_markdown(rows)
    click.echo(md)
    out = Path(out)
    meta = {"model": str(model.source), "no_contrastive": str(nocon.source) if nocon else None,
            "coma": str(coma.source) if coma else None, "data": str(data), "faces": faces, "rows": rows}
    atomic_write_bytes(out / "ablation.md", md.encode())
    atomic_write_bytes(out / "ablation.csv", table_csv(rows).encode())
    atomic_write_bytes(out / "ablation.json", (json.dumps(meta, indent=1) + "\n").encode())
    click.echo(f"wrote {out}/ablation.md, .csv, .json")


def _register_texture_commands() -> None:
    # The texture commands (data albedo, train texture/upscaler, eval texture, texture sample)
    # live beside their library in facegen.commands.texture.
    from .texture import register

    register(main)


_register_texture_commands()

if __name__ == "__main__":  # pragma: no cover
    main()
