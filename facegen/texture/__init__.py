"""Textures on the template's UV atlas: procedural albedo, albedo sets, studio imports.

    from facegen.template import load_template
    from facegen.texture import make_albedo, to_srgb8, write_albedo_set
    template = load_template()
    image = make_albedo(template, seed=0, index=3, tile_px=1024)  # (1024, 2048, 3) float32 linear
    write_albedo_set(template, count=100, seed=0, out="data/albedo", tile_px=1024)

The atlas layout (two UDIM tiles side by side, row 0 at v = 1) is described in
:mod:`facegen.texture.atlas` and docs/textures.md.
"""

from .albedo_import import import_albedo
from .albedoset import AlbedoSet, load_albedo_set, write_albedo_set
from .atlas import TexelMap, sample_bilinear, seam_pairs, texel_map, vertex_colors
from .params import AlbedoOptions, AlbedoParams, sample_albedo_params
from .picture import albedo_picture
from .pixels import downsample_atlas, from_srgb8, to_srgb8
from .procedural import make_albedo, render_albedo

__all__ = [
    "AlbedoOptions",
    "AlbedoParams",
    "AlbedoSet",
    "TexelMap",
    "albedo_picture",
    "downsample_atlas",
    "from_srgb8",
    "import_albedo",
    "load_albedo_set",
    "make_albedo",
    "render_albedo",
    "sample_albedo_params",
    "sample_bilinear",
    "seam_pairs",
    "texel_map",
    "to_srgb8",
    "vertex_colors",
    "write_albedo_set",
]
