"""`facegen info`: the face template and the installed models."""

from __future__ import annotations

import json

import click

from .common import SRC_HELP, user_errors


@click.command()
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
