"""The batch runner's commands: `facegen sample`, `facegen edit`, `facegen validate` and
`facegen report` (docs/batch.md, docs/recipes.md)."""

from __future__ import annotations

import json
import math
import sys

import click

from ..run.limits import MAX_RANDOM_COUNT, MAX_RESOLUTION, MAX_SEED  # plain numbers: loads nothing
from .common import SRC_HELP, user_errors


def _keep_in_meta(ctx, param, value):
    ctx.meta[_NO_SPACE_CHECK] = value


_NO_SPACE_CHECK = "facegen.no_space_check"
_LODS = "facegen.lods"
MAX_LODS = 4  # facegen.assets.layout.MAX_LODS (a plain number here: the option loads nothing)


def _keep_lods(ctx, param, value):
    ctx.meta[_LODS] = value


_HAIR = "facegen.hair"
# facegen.hair.styles.STYLE_NAMES and 'random' (plain names here: the option loads nothing)
HAIR_CHOICES = ("random", "buzz_cut", "short", "medium", "long_tied", "receding", "none")


def _keep_hair(ctx, param, value):
    ctx.meta[_HAIR] = value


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
        # Kept in ctx.meta (not a parameter): `sample` and `edit` pass it on without naming it.
        click.option("--no-space-check", is_flag=True, expose_value=False, callback=_keep_in_meta,
                     help="Start even when the estimated size of the assets exceeds the free disk space."),
        click.option("--src", type=click.Path(), help=SRC_HELP),
        # Kept in ctx.meta like --no-space-check: it overrides the recipe's `lods` key.
        click.option("--lods", type=click.IntRange(min=0, max=MAX_LODS), expose_value=False, callback=_keep_lods,
                     help="Levels of detail N (overrides the recipe's 'lods'): LOD 0 and LODs at about 50 / 25 / "
                          "12 % of the triangles, in the .glb (MSFT_lod) and as <id>_lod<k>.obj; 0 or 1: none."),
        click.option("--hair", type=click.Choice(HAIR_CHOICES), expose_value=False, callback=_keep_hair,
                     help="Hair cards on every complete head: this style, or random (drawn per head); overrides the "
                          "recipe's 'hair' style (default: the recipe's, else none)."),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


def _run_recipe(recipe, *, model_name, shard, resume, overwrite, jobs, backend, no_pictures, src, picture=None):
    """Run a parsed recipe, say what was written, and exit 1 when items failed."""
    from ..core.errors import EXIT_ITEMS_FAILED
    from ..run.batch import check_run_options, parse_shard, run_batch
    from ..run.heads import load_models

    shard = parse_shard(shard)
    check_run_options(resume=resume, overwrite=overwrite)  # before the models load
    ctx = click.get_current_context(silent=True)
    space_check = not (ctx is not None and ctx.meta.get(_NO_SPACE_CHECK))
    if ctx is not None and ctx.meta.get(_LODS) is not None:
        import dataclasses

        recipe = dataclasses.replace(recipe, lods=int(ctx.meta[_LODS]))
    if ctx is not None and ctx.meta.get(_HAIR) is not None:
        import dataclasses

        from ..hair.styles import HairSetting

        recipe = dataclasses.replace(recipe, hair=dataclasses.replace(recipe.hair or HairSetting(), style=ctx.meta[_HAIR]))
    models = load_models(recipe, src, model_name)
    result = run_batch(recipe, models, shard=shard, resume=resume, overwrite=overwrite, jobs=jobs, backend=backend,
                       pictures=not no_pictures, src=src, model_name=model_name, space_check=space_check)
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
        from ..io.images import write_image
        from ..run.pictures import thumbnail_sheet

        sheet = thumbnail_sheet(result.out, report)
        if sheet is not None:
            write_image(picture, sheet)
            click.echo(f"wrote {picture}")
    if result.failed:
        click.echo(f"{len(result.failed)} items failed:", err=True)
        for row in result.failed:
            click.echo(f"  {row['id']} (item {row['index']}): {row['error']}", err=True)
        sys.exit(EXIT_ITEMS_FAILED)


def _finite(ctx, param, value):
    """click's FloatRange lets NaN through (every comparison with it is false) and infinity."""
    if value is not None and not math.isfinite(value):
        raise click.BadParameter(f"expected a finite number, got {value}")
    return value


@click.command()
@click.argument("recipe", type=click.Path(dir_okay=False), required=False)
@click.option("--count", type=click.IntRange(min=0, max=MAX_RANDOM_COUNT),
              help="Number of random heads N (overrides the recipe's).")
@click.option("--seed", type=click.IntRange(min=0, max=MAX_SEED), help="Seed S; item i depends only on (S, i). Default 0.")
@click.option("--temperature", type=click.FloatRange(min=0), default=1.0, show_default=True, callback=_finite,
              help="Without a recipe: scale of the latent draw; below 1 gives more average faces.")
@click.option("--no-textures", is_flag=True, help="Without a recipe: skip the albedo (flat grey material).")
@click.option("--texture-source", type=click.Choice(["procedural", "gan"]), default="procedural", show_default=True,
              help="Without a recipe: albedo from the procedural skin model (closest to real maps), or from the "
                   "texture GAN + upscaler.")
@click.option("--resolution", type=click.IntRange(min=16, max=MAX_RESOLUTION),
              help="Without a recipe: albedo px per UDIM tile.")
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


@click.command("edit")
@click.argument("recipe", type=click.Path(dir_okay=False))
@batch_options
@user_errors
def edit(recipe, out, model_name, shard, resume, overwrite, jobs, backend, no_pictures, src):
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


@click.command()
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
    from ..run.validate import validate_recipe

    parsed = validate_recipe(recipe, model_name, src)
    edits = sum(len(f.edits) for f in parsed.faces)
    click.echo(f"{recipe}: ok — {parsed.count} assets ({len(parsed.faces)} listed, {parsed.random_count} random), "
               f"{edits} edits, formats {', '.join(parsed.formats)}, textures "
               f"{'on' if parsed.textures.enabled else 'off'}, out {parsed.out}")


@click.command()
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
