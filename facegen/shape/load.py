"""The part-based graph VAE: Chebyshev convolutions, sampling layers, checkpoints."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..core.errors import BadInputError
from ..io.checkpoint import check_template, load_state_into, read_config, read_weights
from ..io.modelstore import resolve_model
from .partvae import OPTIONAL_BUFFERS, ShapeModelConfig, ShapeVAE, build_model

if TYPE_CHECKING:
    from ..template import Template

DEFAULT_SHAPE_MODEL = "shape-ict"


def model_template(name_or_path=None, src=None):
    """The template a model was trained on: a studio template stored in the model folder, or
    the ICT template (from ``src``). A studio model's folder carries ``template/``."""
    from ..template import load_template

    folder = resolve_model(name_or_path, DEFAULT_SHAPE_MODEL)
    info = read_config(folder).get("template", {})
    files = info.get("files")
    if not files:
        return load_template(src)
    t = folder / "template"
    return load_template(mesh=t / files["mesh"], parts=t / files["parts"],
                         landmarks=t / files["landmarks"] if files.get("landmarks") else None,
                         units=info.get("units", "mm"))


def load_shape_model(name_or_path=None, template: Template | None = None, *, src=None) -> ShapeVAE:
    """Load a shape model (default: the shipped one) for ``template`` (default: the ICT template).

    Refuses a checkpoint made for another template, damaged weights, or a config that does not
    build the stored tensors. Nothing is unpickled.
    """
    import numpy as np

    from ..template import load_template

    folder = resolve_model(name_or_path, DEFAULT_SHAPE_MODEL)
    config = read_config(folder)
    if config.get("kind") != "shape":
        raise BadInputError(f"is a '{config.get('kind')}' model, not a shape model", path=folder / "config.json", key="kind")
    if template is None:
        template = load_template(src)
    check_template(config, template.hash, folder)
    try:
        arch = ShapeModelConfig.from_dict(config["architecture"])
    except (KeyError, TypeError, ValueError) as e:
        raise BadInputError(f"architecture cannot be read ({e})", path=folder / "config.json", key="architecture") from None
    state = read_weights(folder)
    model = build_model(arch, template, np.zeros((template.n_verts, 3), np.float32), 1.0)
    load_state_into(model, {k: v.float() for k, v in state.items()}, folder, optional=OPTIONAL_BUFFERS)
    model.eval()
    model.source = folder
    model.training_val_fraction = float(config.get("training", {}).get("val_fraction", 0.2))
    return model


__all__ = ["ShapeModelConfig", "ShapeVAE", "build_model", "load_shape_model", "model_template",
           "DEFAULT_SHAPE_MODEL"]
