"""`facegen data ict` and `facegen data import`: shape datasets. The albedo sets' commands
(data albedo, data import-albedo) are in commands/texture.py."""

from __future__ import annotations

import click

from .common import SRC_HELP, user_errors


@click.group()
def data():
    """Make and import datasets (vertices (N, V, 3) float32 mm; see docs/datasets.md)."""


@data.command("ict")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@click.option("--count", type=click.IntRange(min=1), required=True, help="Number of identities N.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Dataset seed S.")
@click.option("--spread", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="Scale the identity weights: w_i ~ N(0, spread^2) (1.5: faces beyond the usual spread).")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Dataset folder to create.")
@click.option("--overwrite", is_flag=True, help="Replace an existing dataset at --out.")
@user_errors
def data_ict(src, count, seed, spread, out, overwrite):
    """Sample N identities from the kit's 100 identity modes, w_i ~ N(0, 1) (times --spread).

    Item i depends only on (seed, i): a larger --count extends a smaller one.

    \b
    Examples:
      facegen data ict --count 1000 --seed 0 --out data/ict1000
      facegen data ict --count 200 --seed 1 --spread 1.5 --out data/ict-wide
      FACEGEN_ICT_DIR=/path/to/ICT-FaceKit facegen data ict --count 64 --out data/small
    """
    from ..data import sample_ict

    ds = sample_ict(src, count, seed, out, overwrite=overwrite, spread=spread)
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
