"""`facegen studio`: the local web page to drag vertices and save the edit recipe (docs/studio.md)."""

from __future__ import annotations

import click

from .common import SRC_HELP, user_errors


@click.command()
@click.argument("recipe", type=click.Path(dir_okay=False), required=False)
@click.option("--face", help="Which face of RECIPE to edit (default: the first listed).")
@click.option("--seed", type=click.IntRange(min=0), help="Without a recipe: start from face INDEX of this seed.")
@click.option("--index", type=click.IntRange(min=0), help="With --seed or --dataset: which face (default 0).")
@click.option("--obj", type=click.Path(dir_okay=False), help="Without a recipe: start from this OBJ (encoded).")
@click.option("--dataset", type=click.Path(file_okay=False), help="Without a recipe: start from item --index.")
@click.option("--model", "model_name", help="Shape model folder or name (default: the recipe's, then shape-ict).")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on (another serves the "
              "network: anyone reaching it can open and write recipe files as you).")
@click.option("--port", type=click.IntRange(min=0, max=65535), default=8765, show_default=True,
              help="Port (0: any free port).")
@click.option("--src", type=click.Path(), help=SRC_HELP)
@user_errors
def studio(recipe, face, seed, index, obj, dataset, model_name, host, port, src):
    """Serve a page to drag vertices of a face and save the edits as a recipe (docs/studio.md).

    Click a vertex, drag it (or type a displacement in mm), see the edited face, its heat map
    and delta_in / delta_out / residual; undo, redo; Save writes a recipe that `facegen edit`
    reproduces, Open replays one. Exit 2: bad input or the port is in use; 3: a missing
    model, kit, recipe or mesh.

    \b
    Examples:
      facegen studio                                  face 0 of seed 0, http://127.0.0.1:8765/
      facegen studio recipes/nose-and-lips.yaml --face head-7
      facegen studio --obj scans/anna.obj --port 8800
    """
    from ..core.errors import BadInputError
    from ..studio.launch import open_session
    from ..studio.server import make_server

    bases = [k for k, v in (("--seed", seed), ("--obj", obj), ("--dataset", dataset)) if v is not None]
    if recipe is not None and bases:
        raise BadInputError(f"give a RECIPE or {bases[0]}, not both", key=bases[0])
    if len(bases) > 1:
        raise BadInputError(f"give one of {', '.join(bases)}", key=bases[1])
    if face is not None and recipe is None:
        raise BadInputError("--face names a face of a RECIPE", key="--face")
    if index is not None and obj is not None:
        raise BadInputError("--index goes with --seed or --dataset", key="--index")
    base = None
    if seed is not None:
        base = {"seed": seed, "index": index or 0}
    elif obj is not None:
        base = {"obj": obj}
    elif dataset is not None:
        base = {"dataset": dataset, "index": index or 0}
    elif index is not None:
        base = {"seed": 0, "index": index}
    server = make_server(None, host, port)  # a taken port is refused before the model loads
    try:
        server.session = session = open_session(recipe, face=face, base=base, model=model_name, src=src)
    except BaseException:
        server.server_close()
        raise
    click.echo(f"facegen studio: {session.face.name} ({session.face.base.describe()}) at {server.url}  "
               "(Ctrl+C to stop)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        click.echo("facegen studio: stopped")
    finally:
        server.server_close()
