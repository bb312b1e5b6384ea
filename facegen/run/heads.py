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

import numpy as np
import torch

from ..core.blas import controller as blas_controller
from ..core.errors import BadInputError
from ..io.hashing import folder_hash
from .recipe import BaseFace, FaceRecipe, PartControl, Recipe, item_id

HEADER = "units: millimetres; axes: +y up, +z forward (the face looks down +z), +x toward the subject's left"
NAMED_STREAM = 1_000_000  # named faces draw their albedo and resampled parts from (seed, NAMED_STREAM + i)
THUMB_PX = 256
# png_bytes level of an asset's PNGs (albedo, thumbnail, heat maps): igzip, the 2k albedo in 19 ms
# (zlib level 3 took 177 ms for 4 % less), a thumbnail in 0.5 ms (zlib level 6: 7.6 ms, 20 % less).
PNG_LEVEL = 2


@dataclass
class Models:
    """What every item needs, loaded once per process."""

    shape: object
    template: object
    gan: object | None = None
    upscaler: object | None = None
    expressions: list | None = None
    interior: object | None = None  # facegen.interior.InteriorModel when heads are complete
    hashes: dict = field(default_factory=dict)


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
        check_resolution(recipe, models)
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
    return models


def full_tile_px(models: Models) -> int:
    s = models.upscaler.cfg.scale if models.upscaler is not None else 1
    return models.gan.cfg.height * s


def check_resolution(recipe: Recipe, models: Models) -> None:
    res = recipe.textures.resolution
    full = full_tile_px(models)
    if res is not None and (res > full or full % res):
        raise BadInputError(f"{res} px per tile: the texture models make {full} px tiles; choose {full} or a "
                            f"power-of-two fraction of it", key="textures.resolution")


# --- the latent -------------------------------------------------------------------------------

def _random_key(recipe: Recipe, index: int) -> int:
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
            part_seed = int(np.random.default_rng([recipe.seed, _random_key(recipe, index), 1 + sl.start]).integers(2**31))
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
    return recipe.seed, _random_key(recipe, index)


def albedo_srgb8(models: Models, recipe: Recipe, index: int) -> np.ndarray:
    """(H, 2H, 3) uint8 sRGB atlas of item ``index`` at the recipe's resolution."""
    from ..texture.albedo import downsample_atlas, from_srgb8, make_albedo, to_srgb8
    from ..texture.sample import sample_encoded

    seed, k = texture_source(recipe, index)
    if recipe.textures.source == "procedural":
        return to_srgb8(make_albedo(models.template, seed, k, tile_px=recipe.textures.resolution or 1024))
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
    from ..assets.writer import write_asset
    from ..io.images import png_bytes
    from ..render import heat_map
    from ..shape.edit import edit

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # same bits in every worker (see the module docstring)
    blas = blas_controller().limit(limits=1, user_api="blas")
    try:
        t = {}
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

            obj, _ = obj_asset_bytes(template, verts, asset_id=aid,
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
            normals = head_normals(head)  # the glTF's and the thumbnail's
            files = write_head_asset(folder, aid, head, png, materials=materials, header_lines=header,
                                     morph_targets=morphs, formats=recipe.formats, normals=normals)
        else:
            files = write_asset(folder, aid, template, verts, png, header_lines=header,
                                morph_targets=models.expressions, formats=recipe.formats)
        lap("write")
        for name, body in extra_files.items():
            (folder / name).write_bytes(body)
            files[name] = hashlib.sha256(body).hexdigest()
        if pictures:
            if head is None:
                thumb = thumbnail(template, verts, albedo)
            else:
                thumb = thumbnail(template, verts, albedo, head, materials, rest=models.interior.neutral,
                                  normals=normals)
            body = png_bytes(thumb, PNG_LEVEL)
            (folder / f"{aid}_thumb.png").write_bytes(body)
            files[f"{aid}_thumb.png"] = hashlib.sha256(body).hexdigest()
            lap("pictures")
        return {"files": dict(sorted(files.items())), "metrics": metrics, "seconds": t}
    finally:
        blas.restore_original_limits()
        torch.set_num_threads(threads)


# Previews leave out what the thumbnail's views cannot show, decided once on the model's rest
# shape (``rest``), so a thumbnail depends only on its head: the teeth and gums, closed or inner
# surfaces mostly hidden behind the lips, are decimated (to this share of their vertices); of an
# eyeball only the sclera's side towards the cameras is drawn (the iris shell lies under it).
PREVIEW_DECIMATE = {"teeth_upper": 0.2, "teeth_lower": 0.2, "gums_tongue": 0.2, "mouth_socket": 0.2,
                    "eye_socket_left": 0.3, "eye_socket_right": 0.3}
PREVIEW_VIEWS = ("front", "three_quarter")
PREVIEW_EYE_MARGIN = 0.3  # keep sclera triangles facing a camera down to cos = -0.3 (eyes turn a little per head)


def thumbnail(template, verts: np.ndarray, albedo: np.ndarray, head=None, materials=(), *,
              rest: np.ndarray | None = None, normals: np.ndarray | None = None) -> np.ndarray:
    """(THUMB_PX, 2 THUMB_PX, 3) uint8: front and three-quarter views of a skin ``verts`` in its
    ``albedo`` (uint8 atlas), framed on the skin; with ``head`` (its complete head) the interior
    too (head_preview, ``rest`` as there; ``normals``: head_normals(head) if at hand)."""
    from ..meshops.normals import vertex_normals
    from ..render import Camera, render, side_by_side
    from ..texture.atlas import vertex_colors

    colors = vertex_colors(template, albedo.astype(np.float64) / 255.0)
    rverts, rtris = verts, template.tris
    if head is not None:
        if normals is None:
            from ..assets.writer import head_normals

            normals = head_normals(head)
        rverts, rtris, colors, normals = head_preview(head, colors, materials, rest=rest, normals=normals)
    elif normals is None:
        normals = vertex_normals(rverts, rtris)  # once for both views
    bounds = np.stack([verts.min(0), verts.max(0)])  # frame the skin: the interior lies inside it
    return side_by_side([render(rverts, rtris, colors, Camera(view=v, width=THUMB_PX, height=THUMB_PX),
                                bounds=bounds, normals=normals) for v in PREVIEW_VIEWS], gap=0)


def head_preview(head, skin_colors: np.ndarray, materials, *, rest: np.ndarray | None = None,
                 normals: np.ndarray | None = None) -> tuple:
    """(verts, tris, colours, normals or None) of a complete head for the vertex-colour
    renderer, only the vertices drawn: the skin in its albedo, each opaque interior part in its
    map's colours (translucent films are left out); with ``rest`` (the model's rest positions of
    every head vertex), less of what the views cannot show (PREVIEW_DECIMATE, eyeballs).
    ``normals``: (V, 3) of the whole head, returned for the vertices drawn."""
    colors = np.full((len(head.verts), 3), 0.5)
    colors[: len(skin_colors)] = skin_colors
    by_name = {m.name: m for m in materials}
    shown = []
    for comp in head.components:
        mat = by_name.get(comp.material)
        if comp.name != "skin" and (mat is None or mat.alpha_mode != "OPAQUE"):
            continue
        shown.append(comp)
        if comp.name == "skin" or mat is None:
            continue
        base = np.asarray(mat.base_color[:3], np.float64)
        if mat.texture_png is not None:
            own, mean = _map_colors(comp, mat, len(head.verts))
            colors[own] = mean * base
        else:
            lo, hi = comp.vertex_range
            colors[lo : hi + 1] = base
    shown = tuple(shown)
    try:
        key = (shown, None if rest is None else id(rest))
        hash(key)
    except TypeError:  # unhashable stand-in components
        used, tris = _preview_tris(shown, rest)
    else:
        hit = _PREVIEW_TRIS.get(key)
        if hit is None or hit[0] is not rest:
            if len(_PREVIEW_TRIS) >= 8:
                _PREVIEW_TRIS.pop(next(iter(_PREVIEW_TRIS)))
            hit = _PREVIEW_TRIS[key] = (rest, *_preview_tris(shown, rest))  # holds rest: its id stays its own
        used, tris = hit[1], hit[2]
    verts = np.asarray(head.verts)
    return verts[used], tris, colors[used], None if normals is None else np.asarray(normals)[used]


_PREVIEW_TRIS: dict = {}


def _preview_tris(components: tuple, rest: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(the head vertices drawn, the triangles on them) of the components shown,
    PREVIEW_DECIMATE ones decimated on ``rest`` and eyeballs cut to their camera side (cached
    by head_preview: a model's components and rest shape are shared by its heads)."""
    from ..interior.fit import IRIS_POLYS
    from ..io.obj import triangulate
    from ..meshops.sampling import decimate
    from ..render import view_rotation

    cameras = np.stack([view_rotation(v).T @ [0.0, 0.0, 1.0] for v in PREVIEW_VIEWS])  # towards each camera
    out = []
    for c in components:
        tris = triangulate(c.polys)
        share = PREVIEW_DECIMATE.get(c.name)
        if rest is not None and share is not None:
            used, local = np.unique(tris, return_inverse=True)
            d = decimate(np.asarray(rest)[used], local.reshape(-1, 3), max(4, int(len(used) * share)))
            tris = used[d.kept][d.tris]
        elif rest is not None and c.name in IRIS_POLYS:
            sclera = np.asarray(c.polys)[np.asarray(c.poly_index) < IRIS_POLYS[c.name][0]]
            tris = triangulate(sclera)
            x = np.asarray(rest)
            centre = x[np.unique(tris)].mean(0)
            radial = x[tris].mean(1) - centre
            radial /= np.linalg.norm(radial, axis=1, keepdims=True)
            tris = tris[(radial @ cameras.T).max(1) > -PREVIEW_EYE_MARGIN]
        out.append(tris)
    used, local = np.unique(np.concatenate(out), return_inverse=True)
    tris = local.reshape(-1, 3)
    for arr in (used, tris):
        arr.flags.writeable = False
    return used, tris


_MAP_COLORS: dict = {}


def _map_colors(comp, mat, n_verts: int) -> tuple[np.ndarray, np.ndarray]:
    """(the component's vertices, their mean colour over their corners' UVs in the material's
    map). The bilinear weights are kept per component and map size; a map given only as PNG
    bytes (a studio's, or the interior's static ones, the same for every head) is decoded and
    sampled once, the item's own eyes map comes as its array (``mat.image``)."""
    from ..assets.writer import sha256_hex

    if mat.image is not None:
        return _sampled_colors(comp, np.asarray(mat.image))
    key = (comp.name, n_verts, sha256_hex(mat.texture_png))
    if key in _MAP_COLORS:
        _MAP_COLORS[key] = _MAP_COLORS.pop(key)  # most recently used last
    else:
        if len(_MAP_COLORS) > 16:
            _MAP_COLORS.pop(next(iter(_MAP_COLORS)))
        _MAP_COLORS[key] = _sampled_colors(comp, _decode_png(mat.texture_png))
    return _MAP_COLORS[key]


def _sampled_colors(comp, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from ..assets.writer import _per_components

    own, pixels, weights = _per_components(_corner_weights, (comp, img.shape[0], img.shape[1]))
    rgb = img.reshape(-1, img.shape[2] if img.ndim == 3 else 1)[pixels, :3].astype(np.float64)
    return own, weights @ (rgb / 255.0)


def _corner_weights(key: tuple):
    """(the component's vertices, the map pixels they read, the (vertices x pixels) sparse
    bilinear weights averaged over each vertex's corners) for key (component, map height,
    width); kept per key by the writer's _per_components."""
    comp, height, width = key
    import scipy.sparse as sp

    from ..texture.atlas import uv_to_pixel

    corners = comp.polys >= 0
    v_idx, uv = comp.polys[corners], comp.uvs[comp.poly_uvs[corners]]
    # uv_to_pixel reads u in units of the image height: scale u by width / height.
    xy = uv_to_pixel(np.stack([uv[:, 0] * width / height, uv[:, 1]], 1), height) - 0.5
    x0 = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, width - 2)
    y0 = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, height - 2)
    fx = np.clip(xy[:, 0] - x0, 0.0, 1.0)
    fy = np.clip(xy[:, 1] - y0, 0.0, 1.0)
    own, row = np.unique(v_idx, return_inverse=True)
    count = np.bincount(row)
    rows = np.tile(row, 4)
    cols = np.concatenate([y0 * width + x0, y0 * width + x0 + 1, (y0 + 1) * width + x0, (y0 + 1) * width + x0 + 1])
    vals = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]) / count[rows]
    pixels, col = np.unique(cols, return_inverse=True)
    weights = sp.csr_matrix((vals, (rows, col)), shape=(len(own), len(pixels)))
    return own, pixels, weights


_DECODED: dict = {}


def _decode_png(data: bytes) -> np.ndarray:
    """Decoded PNG bytes; the interior's static maps (the same bytes for every head) decode once."""
    from ..assets.writer import sha256_hex
    from ..io.images import read_image_bytes

    key = sha256_hex(data)
    if key not in _DECODED:
        if len(_DECODED) > 32:
            _DECODED.clear()
        _DECODED[key] = read_image_bytes(data)
    return _DECODED[key]
