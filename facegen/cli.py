"""The facegen command line: thin click commands over the library.

Exit codes: 0 success, 1 some batch items failed, 2 bad input, 3 missing input (kit, model,
file), 4 output could not be written. Errors print one line naming the file and the key.
"""

from __future__ import annotations

import functools
import json
import sys

import click

from .errors import FacegenError

SRC_HELP = "ICT-FaceKit folder (default: $FACEGEN_ICT_DIR, then ../shared/ICT-FaceKit)."


def _user_errors(fn):
    """Turn FacegenError into one clear line on stderr and its documented exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except FacegenError as e:
            click.echo(f"facegen: error: {e}", err=True)
            sys.exit(e.exit_code)

    return wrapper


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
@_user_errors
def info(src, as_json, picture):
    """Show the face template (vertices and polygons per part, landmarks, hash) and installed models.

    \b
    Examples:
      facegen info
      facegen info --json > template.json
      facegen info --picture docs/parts.png
    """
    from .model.store import installed_models
    from .template import load_template, summary

    template = load_template(src)
    s = summary(template)
    models = installed_models()
    s["models"] = [
        {"name": m.name, "kind": m.kind, "path": str(m.path), "template_hash": m.template_hash,
         "matches_template": m.template_hash == template.hash}
        for m in models
    ]
    if picture:
        from .io.images import write_image
        from .template.picture import parts_picture

        write_image(picture, parts_picture(template))
    if as_json:
        click.echo(json.dumps(s, indent=2))
        return
    click.echo(f"template   {s['name']}  (hash {s['hash']})")
    click.echo(f"mesh       {s['vertices']} vertices, {s['polygons']} polygons "
               f"({s['quads']} quads, {s['triangles']} triangles; {s['triangulated']} after triangulation)")
    click.echo(f"units      mm, {s['axes']}; UDIM tiles {', '.join(map(str, s['uv_tiles']))}")
    lo, hi = s["bounds_mm"]
    click.echo("bounds     " + "  ".join(f"{a} [{l}, {h}]" for a, l, h in zip("xyz", lo, hi)))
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
@_user_errors
def data_ict(src, count, seed, out, overwrite):
    """Sample N identities from the kit's 100 identity modes, w_i ~ N(0, 1).

    Item i depends only on (seed, i): a larger --count extends a smaller one.

    \b
    Examples:
      facegen data ict --count 1000 --seed 0 --out data/ict1000
      FACEGEN_ICT_DIR=/path/to/ICT-FaceKit facegen data ict --count 64 --out data/small
    """
    from .data import sample_ict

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
@_user_errors
def data_import(folder, template_mesh, parts, landmarks, units, src, out, overwrite):
    """Import a studio's registered scans (every .obj / .ply in FOLDER, one topology).

    A mesh with another vertex count or connectivity is refused, naming the file, and nothing
    is written.

    \b
    Examples:
      facegen data import scans/ --out data/studio
      facegen data import scans/ --template head.obj --parts head_parts.yaml --units cm --out data/studio
    """
    from .data import import_scans

    if template_mesh and not parts:
        raise click.UsageError("--template needs --parts (which vertices make up each part)")
    ds = import_scans(folder, out, template_mesh=template_mesh, parts=parts, landmarks=landmarks,
                      units=units, src=src, overwrite=overwrite)
    click.echo(f"imported {len(ds)} meshes of {ds.meta['vertex_count']} vertices to {out} (template {ds.template_hash})")


if __name__ == "__main__":  # pragma: no cover
    main()
