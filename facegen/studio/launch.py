"""Start a studio session: load the shape model once, open the face to edit."""

from __future__ import annotations

from pathlib import Path

from ..run.heads import Models
from ..run.recipe import parse_recipe, recipe_model
from .session import Document, Session, base_face, face_index, new_document


def open_session(recipe: str | Path | None = None, *, face: str | None = None, base: dict | None = None,
                 model: str | None = None, src=None) -> Session:
    """A session on face ``face`` of ``recipe`` (default its first), or on a new face from
    ``base`` ({seed, index} / {obj} / {dataset, index}; default {seed: 0}).

    ``model`` (a name or folder) overrides the recipe's, as `facegen edit --model` does. Raises
    FacegenError (a missing model or kit: MissingInputError) before anything is served.
    """
    from ..shape.load import load_shape_model, model_template

    name = model or (recipe_model(recipe) if recipe is not None else None)
    template = model_template(name, src)
    shape = load_shape_model(name, template)
    models = Models(shape, template)
    if model is not None and Path(model).exists():
        name = str(Path(model).absolute())  # a saved recipe may be run from another folder
    document: Document
    if recipe is not None:
        parsed = parse_recipe(recipe, template)
        document = Document(parsed, face_index(parsed, face))
    else:
        document = new_document(base_face(template, base if base is not None else {"seed": 0}))
    return Session(models, document, name, model_override=model is not None)
