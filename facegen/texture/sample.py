"""Random albedo atlases from a trained texture GAN, optionally upscaled.

    from facegen.texture.sample import load_texture_gan, load_upscaler, sample_albedo
    gan = load_texture_gan("texture-gan")             # a name in models/ or a folder
    up = load_upscaler("texture-upscaler")
    maps = sample_albedo(gan, count=4, seed=0, upscaler=up)   # (4, 1024, 2048, 3) float32 linear RGB

Item i of seed S depends only on (S, i): its z and every noise map are drawn from its own
generator (:func:`facegen.texture.gan.item_generator`), and every item runs through the
networks alone on one torch thread (:func:`single_thread`), so a batch of any size or a
different ``start`` gives the same maps byte for byte.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..core.errors import BadInputError
from ..io.atomic import atomic_write_bytes
from ..io.checkpoint import load_state_into
from ..io.images import write_image
from ..io.modelstore import read_model, resolve_model
from .gan import GanConfig, Generator, item_inputs
from .pixels import to_srgb8
from .threads import single_thread
from .upscaler import Upscaler, UpscalerConfig, upscale_tiled

if TYPE_CHECKING:
    from ..template import Template

DEFAULT_GAN = "texture-gan"
DEFAULT_UPSCALER = "texture-upscaler"
BATCH = 16


def load_texture_gan(name: str | os.PathLike | None = None) -> Generator:
    """The generator of a texture-GAN model folder (config.json + weights.safetensors), in eval mode."""
    folder, config, weights = read_model(resolve_model(name, DEFAULT_GAN), "texture-gan")
    G = Generator(GanConfig.from_json(config.get("gan", {}), path=folder / "config.json"))
    # residual_bound: absent from skin-parameter models saved before it existed (no bound then)
    load_state_into(G, {k: v.float() for k, v in weights.items()}, folder, optional=("residual_bound",))
    G.source = folder
    G.model_config = config
    return G.eval().requires_grad_(False)


def load_upscaler(name: str | os.PathLike | None = None) -> Upscaler:
    """The network of an upscaler model folder, in eval mode."""
    from .detail import BicubicDetail, split_detail

    folder, config, weights = read_model(resolve_model(name, DEFAULT_UPSCALER), "texture-upscaler")
    if config.get("upscaler", {}).get("network") == "none":  # bicubic + layout map + synthesized detail
        _, detail = split_detail(config, weights, folder)
        if detail is None:
            raise BadInputError("an upscaler with no network needs its detail synthesizer", path=folder / "config.json",
                                key="detail")
        stage = BicubicDetail(detail)
        stage.source = folder
        stage.model_config = config
        return stage  # type: ignore[return-value]
    net = Upscaler(UpscalerConfig.from_json(config.get("upscaler", {}), path=folder / "config.json"))
    weights, detail = split_detail(config, weights, folder)
    load_state_into(net, {k: v.float() if v.is_floating_point() else v for k, v in weights.items()}, folder)
    net.detail = detail  # the x8 stage's detail synthesizer (texture/detail.py), or None
    net.source = folder
    net.model_config = config
    return net.eval().requires_grad_(False)


def _srgb_decode(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _one_item(model: Generator, seed: int, i: int, psi: float, upscaler: Upscaler | None, tile: int,
              template: Template | None, detail: bool = True) -> np.ndarray:
    """Item i of ``seed``, alone (a batch of one), as sRGB-encoded (H, W, 3) float32."""
    z, noise = item_inputs(model, seed, [i])
    out = model(z, psi=psi, noise=noise)
    x = ((model.decode(out) + 1) * 0.5).clamp(0, 1)
    if upscaler is not None:
        up = upscaler.upscale(x) if hasattr(upscaler, "upscale") else upscale_tiled(upscaler, x, tile=tile)
        x = up.clamp(0, 1)
    x = x[0].permute(1, 2, 0).contiguous().numpy()
    synth = getattr(upscaler, "detail", None) if detail else None
    if synth is not None:
        hair = ((out[0, 2].clamp(-1, 1) + 1) * 0.5).numpy() if model.cfg.output == "skin-params" else None
        x = synth.synthesize(x, seed, i, hair)
    if template is not None:
        from .atlas import blend_seams

        x = np.clip(blend_seams(x, template), 0.0, 1.0)
    return x


@torch.no_grad()
def sample_encoded(model: Generator, count: int, seed: int, *, start: int = 0, psi: float = 1.0,
                   upscaler: Upscaler | None = None, batch: int = BATCH, tile: int = 256,
                   template: Template | None = None, detail: bool = True) -> np.ndarray:
    """Items start .. start+count-1 of ``seed`` as sRGB-encoded float32 (count, H, W, 3) in [0, 1].

    With ``template``, colour is made continuous across its UV seams (atlas.blend_seams), the
    last step after upscaling; before it, an upscaler with a detail synthesizer
    (texture/detail.py) adds item i's own fine detail unless ``detail`` is False. ``batch`` is kept for callers; items always run one at a time
    (byte identity across batch sizes, :func:`single_thread`).
    """
    if count < 0:
        raise BadInputError(f"expected a non-negative count, got {count}", key="count")
    out = []
    with single_thread():
        for i in range(start, start + count):
            out.append(_one_item(model, seed, i, psi, upscaler, tile, template, detail)[None])
    if not out:
        h = model.cfg.out_height
        w = h * model.cfg.aspect
        s = upscaler.cfg.scale if upscaler is not None else 1
        return np.zeros((0, h * s, w * s, 3), np.float32)
    return np.concatenate(out)


def sample_albedo(model: Generator, count: int, seed: int, *, start: int = 0, psi: float = 1.0,
                  upscaler: Upscaler | None = None, batch: int = BATCH, template: Template | None = None) -> np.ndarray:
    """Items start .. start+count-1 of ``seed``: (count, H, W, 3) float32 linear RGB in [0, 1].

    H, W are the GAN's size (128 x 256 by default) times the upscaler's scale when one is
    given. ``psi`` < 1 applies the truncation trick (more average maps).
    """
    return _srgb_decode(sample_encoded(model, count, seed, start=start, psi=psi, upscaler=upscaler, batch=batch,
                                       template=template))


def item_file(seed: int, index: int, ext: str = ".png") -> str:
    return f"albedo_{int(seed)}_{int(index):05d}{ext}"


def write_texture_samples(model: Generator, count: int, seed: int, out: str | os.PathLike, *,
                          upscaler: Upscaler | None = None, exr: bool = False, psi: float = 1.0,
                          progress: bool = True, template: Template | None = None) -> list[Path]:
    """Write ``out/albedo_<seed>_<i>.png`` (8-bit sRGB) [+ ``.exr``, linear half float] and ``samples.json``.

    Every file is written to a temporary name and renamed; ``samples.json`` comes last and lists
    the files, so a folder with a manifest is complete.
    """
    from tqdm import tqdm

    out = Path(out)
    files = []
    bar = tqdm(total=count, desc="albedo samples", unit="map", disable=not progress)
    for b0 in range(0, count, BATCH):
        n = min(BATCH, count - b0)
        enc = sample_encoded(model, n, seed, start=b0, psi=psi, upscaler=upscaler, template=template)
        for k in range(n):
            i = b0 + k
            png = out / item_file(seed, i)
            write_image(png, np.round(enc[k] * 255.0).astype(np.uint8))
            files.append(png)
            if exr:
                path = out / item_file(seed, i, ".exr")
                write_image(path, _srgb_decode(enc[k]).astype(np.float16))
                files.append(path)
        bar.update(n)
    bar.close()
    manifest = {
        "format": "facegen-albedo-samples",
        "model": str(getattr(model, "source", "")),
        "upscaler": str(getattr(upscaler, "source", "")) if upscaler is not None else None,
        "seed": int(seed), "count": int(count), "psi": psi, "seams_blended": template is not None,
        "width": int(model.cfg.out_height * model.cfg.aspect * (upscaler.cfg.scale if upscaler is not None else 1)),
        "height": int(model.cfg.out_height * (upscaler.cfg.scale if upscaler is not None else 1)),
        "encoding": {"png": "8-bit sRGB", "exr": "linear half float" if exr else None},
        "files": [p.name for p in files],
    }
    atomic_write_bytes(out / "samples.json", (json.dumps(manifest, indent=1) + "\n").encode())
    return files


__all__ = ["load_texture_gan", "load_upscaler", "sample_albedo", "sample_encoded", "write_texture_samples",
           "to_srgb8"]
