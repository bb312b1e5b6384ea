"""One asset of a recipe: latent, shape, edits, albedo, files. The per-item function of a batch run.

Item i depends only on (recipe, i): its latent comes from the recipe seed and its position,
its albedo from its own texture generator, and the computation runs on one torch thread and
one BLAS thread (numpy's OpenBLAS rounds differently with another thread count), so
the bytes it writes are the same in any shard, worker or order (on the same hardware and
torch build: a different CPU may round differently).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..core.blas import controller as blas_controller
from ..core.blas import one_thread
from ..core.errors import BadInputError
from ..io.hashing import folder_hash
from .recipe import BaseFace, FaceRecipe, PartControl, Recipe, hair_setting, item_id

if TYPE_CHECKING:
    from ..assets.hair import HairLayouts
    from ..assets.layout import HeadLayout, LodLayout, SkinLayout
    from ..assets.preview import PreviewLayout
    from ..interior import InteriorModel
    from ..shape.partvae import ShapeVAE
    from ..template import Template
    from ..texture.gan import Generator
    from ..texture.upscaler import Upscaler

HEADER = "units: millimetres; axes: +y up, +z forward (the face looks down +z), +x toward the subject's left"
NAMED_STREAM = 1_000_000  # named faces draw their albedo and resampled parts from (seed, NAMED_STREAM + i)
# png_bytes level of an asset's PNGs (albedo, thumbnail, heat maps): igzip, the 2k albedo in 19 ms
# (zlib level 3 took 177 ms for 4 % less), a thumbnail in 0.5 ms (zlib level 6: 7.6 ms, 20 % less).
PNG_LEVEL = 2


@dataclass
class Models:
    """What every item needs, loaded once per process.

    The layouts are what every asset of these models shares (facegen.assets.layout, .preview),
    built by load_models; an item made without them builds its own (the same bytes, slower).
    """

    shape: ShapeVAE
    template: Template
    gan: Generator | None = None
    upscaler: Upscaler | None = None
    expressions: list | None = None
    interior: InteriorModel | None = None  # when heads are complete
    hashes: dict = field(default_factory=dict)
    skin_layout: SkinLayout | None = None
    head_layout: HeadLayout | None = None  # with ``interior``
    preview: PreviewLayout | None = None  # with ``interior``
    lods: tuple[LodLayout, ...] = ()  # levels 1 .. of the recipe's ``lods`` (facegen.assets.layout.lod_layouts)
    hair: HairLayouts | None = None  # with ``interior`` and hair on (facegen.assets.hair)


def load_models(recipe: Recipe, src=None, model_name: str | None = None) -> Models:
    """The shape model (and texture networks, expression shapes) a recipe asks for.

    A missing model or kit raises before any item runs.
    """
    from ..shape.load import load_shape_model, model_template

    name = model_name or recipe.model
    template = model_template(name, src)
    shape = load_shape_model(name, template)
    models = Models(shape, template, hashes={"shape": folder_hash(shape.source), "template": template.hash})
    tex = recipe.textures
    if tex.enabled and tex.source == "procedural":
        from ..core.version import __version__

        models.hashes["texture"] = f"procedural {__version__}"
    elif tex.enabled:
        from ..texture.sample import load_texture_gan, load_upscaler

        models.gan = load_texture_gan(tex.model)
        trained_for = (models.gan.model_config.get("template") or {}).get("hash")
        if trained_for and trained_for != template.hash:
            raise BadInputError(f"this texture GAN makes atlases for template {trained_for}, the shape model's "
                                f"template is {template.hash}: train one on albedo maps of this template",
                                path=models.gan.source / "config.json", key="template")
        models.hashes["texture_gan"] = folder_hash(models.gan.source)
        if tex.upscaler != "none":
            models.upscaler = load_upscaler(tex.upscaler)
            models.hashes["texture_upscaler"] = folder_hash(models.upscaler.source)
        check_resolution(recipe, models.gan, models.upscaler)
    from ..template import ICT_NAME

    is_ict = template.name == ICT_NAME
    if recipe.interior and not is_ict:
        raise BadInputError("eyes, teeth and mouth interior exist only for the ICT template; set interior: false",
                            key="interior")
    if recipe.interior is None and is_ict or recipe.interior:
        from ..interior import load_interior_model

        models.interior = load_interior_model(src)
        models.hashes["interior"] = "ict-facekit"
    if recipe.expressions:
        from ..interior.expressions import expression_deltas, head_expression_deltas

        if not is_ict:
            raise BadInputError("the ARKit expression shapes exist only for the ICT template", key="expressions")
        models.expressions = head_expression_deltas(src) if models.interior is not None else expression_deltas(src)
    add_layouts(models)
    if recipe.lods > 1:
        if models.interior is None:
            raise BadInputError("levels of detail are made for complete heads (interior: true)", path=recipe.file,
                                key="lods")
        from ..assets.layout import lod_layouts

        models.lods = lod_layouts(models.interior.components, models.interior.neutral, recipe.lods)
    hair = hair_setting(recipe)
    if hair is not None and recipe.hair is not None and models.interior is None:
        raise BadInputError("hair is grown on complete heads (interior: true)", path=recipe.file, key="hair")
    if hair is not None and models.interior is not None and models.head_layout is not None:
        from ..assets.hair import HairLayouts
        from ..interior import interior_materials

        with one_thread():
            models.hair = HairLayouts(template, models.interior.components, models.interior.neutral,
                                      interior_materials(models.interior, 0, 0),
                                      tuple(png for png, _ in models.head_layout.map_digests), models.lods)
            models.hair.prepare(hair)
    return models


def add_layouts(models: Models) -> None:
    """Build the layouts every asset of ``models`` shares: the skin's, and with an interior the
    head's and its preview's, from the materials of any one head (those of every head have the
    same names, alpha modes and item-independent maps)."""
    from ..assets.layout import head_layout, skin_layout
    from ..assets.preview import preview_layout

    models.skin_layout = skin_layout(models.template)
    if models.interior is None:
        return
    from ..interior import interior_materials

    model = models.interior
    with one_thread():  # what every item reuses is built as an item computes (facegen.core.blas)
        materials = interior_materials(model, 0, 0)
        shared = [m.texture_png for m in materials if m.texture_png is not None and m.image is None]
        models.head_layout = head_layout(model.components, len(model.neutral), shared_maps=shared)
        models.preview = preview_layout(model.components, materials, rest=model.neutral)


def full_tile_px(gan: Generator, upscaler: Upscaler | None) -> int:
    """Pixels per UDIM tile of the maps the texture GAN (and upscaler) make."""
    s = upscaler.cfg.scale if upscaler is not None else 1
    return gan.cfg.out_height * s


def check_resolution(recipe: Recipe, gan: Generator, upscaler: Upscaler | None) -> None:
    """Refuse a recipe resolution the texture models cannot make."""
    res = recipe.textures.resolution
    full = full_tile_px(gan, upscaler)
    if res is not None and (res > full or full % res):
        raise BadInputError(f"{res} px per tile: the texture models make {full} px tiles; choose {full} or a "
                            f"power-of-two fraction of it", path=recipe.file, key="textures.resolution")


# --- the latent -------------------------------------------------------------------------------

def random_key(recipe: Recipe, index: int) -> int:
    """The stream index of item ``index``: random head k draws from (seed, k) like `facegen sample`."""
    f = len(recipe.faces)
    return index - f if index >= f else NAMED_STREAM + index


def base_latent(models: Models, base: BaseFace) -> tuple[np.ndarray, float | None]:
    """(z (Z,), encoding error mm or None): a seed's sampled z, or the encoder's mean for a mesh."""
    from ..shape.sample import sample_latents

    if base.kind == "seed":
        return sample_latents(models.shape, base.seed, [base.index])[0], None
    verts = torch.as_tensor(base.verts, dtype=torch.float32)[None]
    with torch.no_grad():
        mu, _ = models.shape.encode(verts)
        decoded = models.shape.decode(mu)[0]
    return mu[0].numpy(), float((decoded - verts[0]).norm(dim=1).mean())


def apply_parts(models: Models, recipe: Recipe, index: int, z: np.ndarray,
                controls: tuple[tuple[str, PartControl], ...], named: dict[str, np.ndarray]) -> np.ndarray:
    """Part-wise control: each listed part's sub-latent resampled, taken from another face, or
    scaled about the prior mean by its temperature."""
    from ..shape.sample import sample_latents

    z = np.array(z, np.float32)
    cfg = models.shape.config
    mean = models.shape.prior_mean.numpy()
    for name, ctl in controls:
        sl = cfg.part_slices()[models.template.parts.index(name)]
        if ctl.resample:
            # A whole fresh draw from this item's own stream, one stream per part.
            part_seed = int(np.random.default_rng([recipe.seed, random_key(recipe, index), 1 + sl.start]).integers(2**31))
            z[sl] = sample_latents(models.shape, part_seed, [0])[0][sl]
        elif isinstance(ctl.source, str):
            z[sl] = named[ctl.source][sl]
        elif ctl.source is not None:
            z[sl] = base_latent(models, ctl.source)[0][sl]
        z[sl] = mean[sl] + ctl.temperature * (z[sl] - mean[sl])
    return z


def item_latent(models: Models, recipe: Recipe, index: int, named: dict[str, np.ndarray] | None = None):
    """(z before edits, encoding error or None) of item ``index``.

    ``named`` caches the latents of named faces (other faces may take parts from them).
    """
    from ..shape.sample import sample_latents

    named = {} if named is None else named
    if index >= len(recipe.faces):
        k = index - len(recipe.faces)
        z = sample_latents(models.shape, recipe.seed, [k], recipe.random_temperature)[0]
        return apply_parts(models, recipe, index, z, recipe.random_parts, named), None
    face = recipe.faces[index]
    for _, ctl in face.parts:
        if isinstance(ctl.source, str) and ctl.source not in named:
            k = next(i for i, g in enumerate(recipe.faces) if g.name == ctl.source)
            named[ctl.source] = item_latent(models, recipe, k, named)[0]
    z, error = base_latent(models, face.base)
    return apply_parts(models, recipe, index, z, face.parts, named), error


def decode_one(models: Models, z: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return models.shape.decode(torch.as_tensor(np.asarray(z, np.float32))[None])[0].numpy().astype(np.float64)


# --- the albedo -------------------------------------------------------------------------------

def texture_source(recipe: Recipe, index: int) -> tuple[int, int]:
    """(seed, index) of item ``index``'s albedo: the face's own choice, a seed base's own pair,
    the random head's (seed, k), else (recipe seed, NAMED_STREAM + i)."""
    if index < len(recipe.faces):
        face: FaceRecipe = recipe.faces[index]
        if face.texture is not None:
            return face.texture
        if face.base.kind == "seed":
            return face.base.seed, face.base.index
    return recipe.seed, random_key(recipe, index)


def albedo_srgb8(models: Models, recipe: Recipe, index: int) -> np.ndarray:
    """(H, 2H, 3) uint8 sRGB atlas of item ``index`` at the recipe's resolution."""
    from ..texture import downsample_atlas, from_srgb8, make_albedo, to_srgb8
    from ..texture.sample import sample_encoded

    seed, k = texture_source(recipe, index)
    if recipe.textures.source == "procedural":
        return to_srgb8(make_albedo(models.template, seed, k, tile_px=recipe.textures.resolution or 1024))
    assert models.gan is not None  # load_models loads it for every recipe whose source is "gan"
    enc = sample_encoded(models.gan, 1, seed, start=k, psi=recipe.textures.psi, upscaler=models.upscaler, batch=1,
                         template=models.template)[0]
    img = np.round(enc * 255.0).astype(np.uint8)
    res = recipe.textures.resolution
    if res is not None and res != img.shape[0]:
        img = to_srgb8(downsample_atlas(from_srgb8(img), res))
    return img


def flat_albedo(px: int = 64) -> np.ndarray:
    """A plain mid-grey atlas for textures: false (the assets still carry UVs and a material)."""
    return np.full((px, 2 * px, 3), 188, np.uint8)


# --- the item ---------------------------------------------------------------------------------

def make_item(models: Models, recipe: Recipe, index: int, folder: Path, *, pictures: bool = True,
              named: dict | None = None) -> dict:
    """Write item ``index`` into the (empty, staged) ``folder``; return its manifest data.

    The returned dict has ``files`` {name: sha256}, ``metrics`` (deterministic) and ``seconds``
    (the timing breakdown, kept out of the manifest).
    """
    from ..assets.preview import thumbnail
    from ..assets.writer import write_asset
    from ..io.images import png_bytes
    from ..render import heat_map
    from ..shape.edit import edit

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # same bits in every worker (see the module docstring)
    blas = blas_controller().limit(limits=1, user_api="blas")
    try:
        t: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(name):
            nonlocal clock
            now = time.perf_counter()
            t[name] = t.get(name, 0.0) + now - clock
            clock = now

        template = models.template
        aid = item_id(recipe, index)
        z, enc_error = item_latent(models, recipe, index, named)
        verts = decode_one(models, z)
        lap("decode")
        metrics: dict = {"id": aid, "index": index, "encoding_error_mm": enc_error}
        extra_files = {}
        face = recipe.faces[index] if index < len(recipe.faces) else None
        if face is not None:
            metrics["base"] = face.base.describe()
        if face is not None and face.edits:
            from ..assets.writer import obj_asset_bytes

            obj, _ = obj_asset_bytes(template, verts, asset_id=aid, layout=models.skin_layout,
                                     header_lines=[f"facegen {aid}, before its edits", HEADER])
            extra_files[f"{aid}_base.obj"] = obj
            metrics["edits"] = []
            for k, step in enumerate(face.edits, start=1):
                result = edit(models.shape, template, z, list(step.handles), step.options)
                moved = np.linalg.norm(result.verts - verts, axis=1)
                row = {"name": step.name, "parts": list(result.parts),
                       "handles": [{"vertex": int(v), "target_mm": [round(float(c), 4) for c in tg]}
                                   for v, tg in zip(result.vertices, result.targets)],
                       "delta_in_mm": round(result.delta_in, 6), "delta_out_mm": round(result.delta_out, 6),
                       "residual_mm": round(result.residual, 6), "max_displacement_mm": round(float(moved.max()), 6),
                       # Where the heat map peaks: inside result.parts for an edit that stays in its part.
                       "peak_part": template.parts.names[int(template.part_ids[int(np.argmax(moved))])],
                       "iterations": result.iterations}
                lap("edit")
                if pictures:
                    name = f"{aid}_edit{k:02d}_heat.png"
                    extra_files[name] = png_bytes(heat_map(
                        result.verts, template.tris, moved, size=240,
                        title=f"{step.name}: in {result.delta_in:.2f}  out {result.delta_out:.2f} mm"), PNG_LEVEL)
                    row["heat_map"] = name
                    lap("pictures")
                metrics["edits"].append(row)
                z, verts = result.z, result.verts
        if recipe.textures.enabled:
            albedo = albedo_srgb8(models, recipe, index)
            tex_seed, tex_index = texture_source(recipe, index)
            metrics["texture"] = {"seed": tex_seed, "index": tex_index, "px": int(albedo.shape[0])}
        else:
            albedo = flat_albedo()
        lap("texture")
        png = png_bytes(albedo, PNG_LEVEL)
        lap("png")
        header = [f"facegen {aid}: recipe item {index}, seed {recipe.seed}",
                  f"models: {', '.join(f'{k} {v}' for k, v in sorted(models.hashes.items()))}", HEADER]
        head = None
        if models.interior is not None:
            from ..assets.writer import head_normals, write_head_asset
            from ..interior import complete_head, interior_materials

            head = complete_head(models.interior, verts)
            materials = interior_materials(models.interior, *texture_source(recipe, index))
            morphs = head.morph_targets(models.expressions) if models.expressions is not None else None
            metrics["interior"] = {"skin_residual_mm": round(float(head.skin_residual_mm), 4),
                                   "retreat_mm": {k: round(float(v), 4) for k, v in head.retreat_mm.items()},
                                   "lip_push_mm": round(float(head.lip_push_mm), 4)}
            lap("interior")
            layout, lods, preview, rest = models.head_layout, models.lods, models.preview, models.interior.neutral
            hair = hair_setting(recipe)
            if models.hair is not None and hair is not None:
                from ..assets.hair import dress_head

                head, materials, morphs, dressed, metrics["hair"] = dress_head(
                    models.hair, hair, head, materials, morphs, seed=recipe.seed, stream=random_key(recipe, index),
                    color_source=texture_source(recipe, index))
                if dressed is not None:
                    layout, lods, preview, rest = dressed.layout, dressed.lods, dressed.preview, dressed.rest
                lap("hair")
            normals = head_normals(head, layout)  # the glTF's and the thumbnail's
            files = write_head_asset(folder, aid, head, png, materials=materials, header_lines=header,
                                     morph_targets=morphs, formats=recipe.formats, normals=normals,
                                     layout=layout, lods=lods)
        else:
            files = write_asset(folder, aid, template, verts, png, header_lines=header,
                                morph_targets=models.expressions, formats=recipe.formats,
                                layout=models.skin_layout)
        lap("write")
        for name, body in extra_files.items():
            (folder / name).write_bytes(body)
            files[name] = hashlib.sha256(body).hexdigest()
        if pictures:
            if head is None:
                thumb = thumbnail(template, verts, albedo)
            else:
                assert models.interior is not None  # a head is completed only with the interior model
                thumb = thumbnail(template, verts, albedo, head, materials, rest=rest, normals=normals,
                                  preview=preview)
            body = png_bytes(thumb, PNG_LEVEL)
            (folder / f"{aid}_thumb.png").write_bytes(body)
            files[f"{aid}_thumb.png"] = hashlib.sha256(body).hexdigest()
            lap("pictures")
        return {"files": dict(sorted(files.items())), "metrics": metrics, "seconds": t}
    finally:
        blas.restore_original_limits()
        torch.set_num_threads(threads)
