"""Random albedo atlases from a trained texture GAN, optionally upscaled.

    from facegen.texture.sample import load_texture_gan, load_upscaler, sample_albedo
    gan = load_texture_gan("texture-gan")             # a name in models/ or a folder
    up = load_upscaler("texture-upscaler")
    maps = sample_albedo(gan, count=4, seed=0, upscaler=up)   # (4, 1024, 2048, 3) float32 linear RGB

Item i of seed S depends only on (S, i): its z and every noise map are drawn from its own
generator (:func:`facegen.texture.gan.item_generator`), and neither network mixes items, so
a batch of any size or a different ``start`` gives the same maps (up to float rounding of
batched convolutions, below 1e-5).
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
    load_state_into(G, {k: v.float() for k, v in weights.items()}, folder)
    G.source = folder
    G.model_config = config
    return G.eval().requires_grad_(False)


def load_upscaler(name: str | os.PathLike | None = None) -> Upscaler:
    """The network of an upscaler model folder, in eval mode."""
    folder, config, weights = read_model(resolve_model(name, DEFAULT_UPSCALER), "texture-upscaler")
    net = Upscaler(UpscalerConfig.from_json(config.get("upscaler", {}), path=folder / "config.json"))
    load_state_into(net, {k: v.float() if v.is_floating_point() else v for k, v in weights.items()}, folder)
    net.source = folder
    net.model_config = config
    return net.eval().requires_grad_(False)


def _srgb_decode(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


@torch.no_grad()
def sample_encoded(model: Generator, count: int, seed: int, *, start: int = 0, psi: float = 1.0,
                   upscaler: Upscaler | None = None, batch: int = BATCH, tile: int = 256,
                   template: Template | None = None) -> np.ndarray:
    """Items start .. start+count-1 of ``seed`` as sRGB-encoded float32 (count, H, W, 3) in [0, 1].

    With ``template``, colour is made continuous across its UV seams (atlas.blend_seams), the
    last step after upscaling.
    """
    if count < 0:
        raise BadInputError(f"expected a non-negative count, got {count}", key="count")
    out = []
    for b0 in range(start, start + count, batch):
        idx = range(b0, min(start + count, b0 + batch))
        z, noise = item_inputs(model, seed, idx)
        x = ((model(z, psi=psi, noise=noise) + 1) * 0.5).clamp(0, 1)
        if upscaler is not None:
            x = upscale_tiled(upscaler, x, tile=tile).clamp(0, 1)
        x = x.permute(0, 2, 3, 1).contiguous().numpy()
        if template is not None:
            from .atlas import blend_seams

            x = np.stack([np.clip(blend_seams(im, template), 0.0, 1.0) for im in x])
        out.append(x)
    if not out:
        h, w = model.cfg.height, model.cfg.width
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
        "width": int(model.cfg.width * (upscaler.cfg.scale if upscaler is not None else 1)),
        "height": int(model.cfg.height * (upscaler.cfg.scale if upscaler is not None else 1)),
        "encoding": {"png": "8-bit sRGB", "exr": "linear half float" if exr else None},
        "files": [p.name for p in files],
    }
    atomic_write_bytes(out / "samples.json", (json.dumps(manifest, indent=1) + "\n").encode())
    return files


__all__ = ["load_texture_gan", "load_upscaler", "sample_albedo", "sample_encoded", "write_texture_samples",
           "to_srgb8"]
