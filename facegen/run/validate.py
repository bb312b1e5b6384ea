"""Check a recipe without generating anything: what `facegen validate` runs."""

from __future__ import annotations

from ..io.modelstore import resolve_model
from ..shape.load import DEFAULT_SHAPE_MODEL, model_template
from .heads import check_resolution
from .recipe import Recipe, parse_recipe, recipe_model


def validate_recipe(path, model_name: str | None = None, src=None) -> Recipe:
    """Parse the recipe at ``path`` against the template of its shape model (``model_name``,
    else the recipe's, else the shipped one), check that the model exists and, when the recipe
    asks for GAN textures, that the texture models load and make its resolution.

    Raises the FacegenError of the first problem (file, line and key); returns the parsed recipe.
    """
    name = model_name or recipe_model(path)
    template = model_template(name, src)
    parsed = parse_recipe(path, template)
    resolve_model(name, DEFAULT_SHAPE_MODEL)
    if parsed.textures.enabled and parsed.textures.source == "gan":
        from ..texture.sample import DEFAULT_GAN, DEFAULT_UPSCALER, load_texture_gan, load_upscaler

        gan = load_texture_gan(parsed.textures.model or DEFAULT_GAN)
        up = None if parsed.textures.upscaler == "none" else load_upscaler(parsed.textures.upscaler or DEFAULT_UPSCALER)
        check_resolution(parsed, gan, up)
    return parsed
