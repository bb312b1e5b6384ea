"""Training the upscaler on an albedo set: random high-resolution crops, degraded into inputs.

Loss per step: L1 between output and target, plus ``hf_weight`` x the L1 between their
high-pass parts (x - blur(x, 1 px)), which keeps fine detail (pores, freckles) from being
averaged away; with ``gan_weight`` > 0 (after ``gan_start`` of the steps) a relativistic
average GAN loss against a small patch discriminator, as ESRGAN does after its PSNR-oriented
phase. Adam (lr 2e-4, betas (0.9, 0.99)). Run folder layout: :mod:`facegen.texture.runs`.

With ``layout_fraction`` > 0 the network gets a layout detail map (:mod:`.upscaler`): before
the first step, the mean over all the set's maps of the map minus the bilinear upsampling of
its box-shrunk copy, of which the largest ``layout_fraction`` of the texels are kept; crops are
then taken on the scale's grid so each knows where it lies in the atlas. ``init`` starts the
network from another upscaler's weights (same architecture, the layout parts aside).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core.errors import BadInputError
from ..io import trainstate
from ..io.checkpoint import save_checkpoint
from ..io.images import write_image
from . import runs
from .albedoset import load_albedo_set
from .upscaler import DegradeConfig, Upscaler, UpscalerConfig, bicubic_up, blur, count_params, degrade

KIND = "texture-upscaler"


@dataclass(frozen=True)
class UpscalerTrainConfig:
    """Training recipe.

    crop:        high-resolution crop side, px (a multiple of the scale)
    steps:       stop after this many steps (None: only ``max_minutes``)
    max_images:  at most this many maps of the set are held in memory (picked with ``seed``)
    """

    batch_size: int = 16
    crop: int = 256
    lr: float = 2e-4
    steps: int | None = 5000
    max_minutes: float | None = None
    hf_weight: float = 1.0
    gan_weight: float = 0.0
    gan_start: float = 0.5
    max_images: int = 64
    layout_fraction: float = 0.08
    init: str | None = None
    seed: int = 0
    checkpoint_minutes: float = 3.0
    sample_minutes: float = 5.0
    log_every: int = 20

    def __post_init__(self):
        if self.steps is None and self.max_minutes is None:
            raise BadInputError("set steps or max_minutes (or both)", key="steps")
        if self.batch_size < 1:
            raise BadInputError(f"expected a batch of at least 1, got {self.batch_size}", key="batch_size")
        if not 0.0 <= self.layout_fraction <= 1.0:
            raise BadInputError(f"expected a fraction in [0, 1], got {self.layout_fraction}", key="layout_fraction")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


class PatchDiscriminator(nn.Module):
    """Four stride-2 convolutions and a 1-channel map of patch logits (N, 1, H/16, W/16)."""

    def __init__(self, features: int = 32):
        super().__init__()
        c = [3, features, 2 * features, 4 * features, 4 * features]
        layers = []
        for a, b in zip(c[:-1], c[1:]):
            layers += [nn.Conv2d(a, b, 4, stride=2, padding=1), nn.LeakyReLU(0.2)]
        self.net = nn.Sequential(*layers, nn.Conv2d(c[-1], 1, 3, padding=1))

    def forward(self, x):
        return self.net(x * 2 - 1)


def high_pass(x: torch.Tensor) -> torch.Tensor:
    return x - blur(x, 1.0)


@dataclass
class _State:
    net: Upscaler
    D: PatchDiscriminator
    opt: torch.optim.Optimizer
    opt_d: torch.optim.Optimizer
    gen: torch.Generator
    step: int = 0
    seconds: float = 0.0
    init: dict | None = None  # where the weights started: the init model's folder and progress


def build_state(arch: UpscalerConfig, cfg: UpscalerTrainConfig) -> _State:
    torch.manual_seed(cfg.seed)
    net, D = Upscaler(arch), PatchDiscriminator()
    return _State(net, D, torch.optim.Adam(net.parameters(), lr=cfg.lr, betas=(0.9, 0.99)),
                  torch.optim.Adam(D.parameters(), lr=cfg.lr, betas=(0.9, 0.99)),
                  torch.Generator().manual_seed(cfg.seed))


def load_images(dataset, cfg: UpscalerTrainConfig) -> list[np.ndarray]:
    """Up to ``max_images`` full-size maps as (H, W, 3) uint8 sRGB."""
    rng = np.random.default_rng(cfg.seed)
    n = len(dataset)
    pick = np.sort(rng.permutation(n)[: min(n, cfg.max_images)])
    return [dataset.image(int(i), linear=False) for i in pick]


def random_crops(images: list[np.ndarray], cfg: UpscalerTrainConfig, gen: torch.Generator,
                 scale: int) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """(batch, 3, crop, crop) float sRGB in [0, 1], and each crop's corner in input pixels
    (crops start on the ``scale`` grid, so the shrunk crop is a crop of the shrunk map)."""
    out, corners = [], []
    for _ in range(cfg.batch_size):
        img = images[int(torch.randint(len(images), (), generator=gen))]
        h, w = img.shape[:2]
        y = scale * int(torch.randint((h - cfg.crop) // scale + 1, (), generator=gen))
        x = scale * int(torch.randint((w - cfg.crop) // scale + 1, (), generator=gen))
        out.append(img[y: y + cfg.crop, x: x + cfg.crop])
        corners.append((y // scale, x // scale))
    return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float() / 255.0, corners


def layout_residual(dataset, scale: int, progress: bool = True) -> torch.Tensor:
    """Mean over the set's maps of map - bilinear(box-shrunk map), (3, H, W) sRGB units."""
    from tqdm import tqdm

    from .upscaler import atlas_downscale

    total = None
    for i in tqdm(range(len(dataset)), desc="layout detail", unit="map", disable=not progress):
        hr = torch.from_numpy(dataset.image(i, linear=False)).permute(2, 0, 1).float()[None] / 255.0
        low = torch.round(atlas_downscale(hr, scale) * 255.0) / 255.0
        r = (hr - F.interpolate(low, scale_factor=scale, mode="bilinear", align_corners=False))[0].double()
        total = r if total is None else total + r
    return (total / len(dataset)).float()


def with_layout(arch: UpscalerConfig, cfg: UpscalerTrainConfig, map_shape) -> UpscalerConfig:
    """``arch`` with a layout detail map sized for maps of ``map_shape`` (H, W, ...), if asked for."""
    if cfg.layout_fraction <= 0:
        return arch
    H, W = map_shape[:2]
    if H % arch.scale or W % arch.scale:
        raise BadInputError(f"maps of {W} x {H} px do not shrink by {arch.scale}", key="scale")
    texels = max(1, round(cfg.layout_fraction * H * W))
    return dataclasses.replace(arch, layout=(H // arch.scale, W // arch.scale), layout_texels=texels)


def init_from(net: Upscaler, name) -> dict:
    """Load another upscaler's weights into ``net`` (the layout parts may be missing from them);
    returns where they came from, for the new model's config."""
    from ..io.checkpoint import load_state_into
    from ..io.modelstore import read_model, resolve_model

    folder, config, weights = read_model(resolve_model(name, KIND), KIND)
    state = {k: v.float() if v.is_floating_point() else v for k, v in weights.items()}
    layout_names = tuple(k for k in net.state_dict() if k.startswith(("gain.", "layout_")))
    state = {k: v for k, v in state.items() if k not in layout_names}  # the new map replaces an old one
    load_state_into(net, state, folder, optional=layout_names)
    return {"from": str(name), "progress": config.get("progress", {}), "train": config.get("train", {})}


def train_step(s: _State, hr: torch.Tensor, corners, cfg: UpscalerTrainConfig, use_gan: bool) -> dict:
    lr_img = degrade(hr, s.net.cfg.scale, s.gen, DegradeConfig())
    sr = s.net(lr_img, offset=list(corners))  # each crop's place in the atlas (unused without a layout)
    l1 = (sr - hr).abs().mean()
    hf = (high_pass(sr) - high_pass(hr)).abs().mean()
    loss = l1 + cfg.hf_weight * hf
    rec = {"l1": float(l1.detach()), "hf": float(hf.detach())}
    if use_gan:
        s.D.requires_grad_(False)
        real_logits, fake_logits = s.D(hr).detach(), s.D(sr)
        adv = 0.5 * (F.softplus(-(fake_logits - real_logits.mean())).mean()
                     + F.softplus(real_logits - fake_logits.mean()).mean())
        loss = loss + cfg.gan_weight * adv
        rec["adv"] = float(adv.detach())
    s.opt.zero_grad(set_to_none=True)
    loss.backward()
    s.opt.step()
    if use_gan:
        s.D.requires_grad_(True)
        real_logits, fake_logits = s.D(hr), s.D(sr.detach())
        loss_d = 0.5 * (F.softplus(-(real_logits - fake_logits.mean())).mean()
                        + F.softplus(fake_logits - real_logits.mean()).mean())
        s.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        s.opt_d.step()
        rec["loss_d"] = float(loss_d.detach())
    return rec


def model_config(arch: UpscalerConfig, cfg: UpscalerTrainConfig, meta: dict, s: _State) -> dict:
    return {
        "kind": KIND,
        "upscaler": arch.to_json(),
        "image": {"encoding": "sRGB-encoded values in [0, 1], (N, 3, h, w) -> (N, 3, s h, s w)"},
        "template": meta.get("template", {}),
        "data": {"source": meta.get("source"), "count": meta.get("count"), "tile_px": meta.get("tile_px")},
        "train": cfg.to_json(),
        "progress": {"step": s.step, "seconds": round(s.seconds, 1)},
        "params": {"upscaler": count_params(s.net)},
        **({"init": s.init} if s.init else {}),
    }


def save(out: Path, s: _State, arch: UpscalerConfig, cfg: UpscalerTrainConfig, meta: dict) -> None:
    save_checkpoint(out, s.net.state_dict(), model_config(arch, cfg, meta, s))
    tensors = {**trainstate.module_tensors("net", s.net), **trainstate.module_tensors("D", s.D)}
    t1, m1 = trainstate.optimizer_tensors("opt", s.opt)
    t2, m2 = trainstate.optimizer_tensors("opt_d", s.opt_d)
    tensors.update(t1)
    tensors.update(t2)
    tensors["rng"] = runs.rng_tensor(s.gen)
    trainstate.save_train_state(out, tensors, {"kind": KIND, "upscaler": arch.to_json(), "train": cfg.to_json(),
                                               "opt": m1, "opt_d": m2, "step": s.step, "seconds": s.seconds,
                                               "init": s.init})


def restore(out: Path, arch: UpscalerConfig, cfg: UpscalerTrainConfig) -> _State:
    tensors, meta = trainstate.read_train_state(out)
    # Compared as configs, so a run from before the layout options (no such keys) still matches.
    if UpscalerConfig.from_json(meta.get("upscaler", {}), path=out / trainstate.STATE_JSON) != arch:
        hint = (" (runs without a layout detail map resume with --layout-fraction 0)"
                if not meta.get("upscaler", {}).get("layout_texels") and arch.layout_texels else "")
        raise BadInputError("the run in this folder has another architecture; start a new folder or drop --resume"
                            + hint, path=out / trainstate.STATE_JSON, key="upscaler")
    s = build_state(arch, cfg)
    trainstate.load_module("net", s.net, tensors, out / trainstate.STATE_TENSORS)
    trainstate.load_module("D", s.D, tensors, out / trainstate.STATE_TENSORS)
    trainstate.load_optimizer("opt", s.opt, tensors, meta["opt"])
    trainstate.load_optimizer("opt_d", s.opt_d, tensors, meta["opt_d"])
    s.gen.set_state(tensors["rng"])
    s.step, s.seconds, s.init = int(meta["step"]), float(meta["seconds"]), meta.get("init")
    return s


def write_grid(out: Path, s: _State, hr: torch.Tensor, corners) -> Path:
    """Rows: bicubic, network, target, for up to 4 crops."""
    from .upscaler import atlas_downscale

    k = min(4, hr.shape[0])
    scale = s.net.cfg.scale
    low = atlas_downscale(hr[:k], scale)
    with torch.no_grad():
        sr = s.net.eval()(low, offset=list(corners[:k])).clamp(0, 1)
    s.net.train()
    rows = torch.cat([bicubic_up(low, scale).clamp(0, 1), sr, hr[:k]])
    imgs = (rows * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    path = out / "samples" / f"step_{s.step:07d}.png"
    write_image(path, runs.image_grid(imgs, k))
    return path


def train_upscaler(data, out, arch: UpscalerConfig = UpscalerConfig(), cfg: UpscalerTrainConfig = UpscalerTrainConfig(),
                   *, resume: bool = False, progress: bool = True) -> dict:
    """Train on the full-size maps of an albedo set into run folder ``out``; returns the last log record."""
    from tqdm import tqdm

    if cfg.crop % arch.scale or cfg.crop < 4 * arch.scale:
        raise BadInputError(f"crop {cfg.crop} must be a multiple of the scale {arch.scale} and at least "
                            f"{4 * arch.scale}", key="crop")
    dataset = load_albedo_set(data)
    if dataset.tile_px < cfg.crop:
        raise BadInputError(f"maps are {dataset.tile_px} px high, smaller than the crop {cfg.crop}",
                            path=dataset.path, key="crop")
    images = load_images(dataset, cfg)
    out = runs.ensure_dir(out)
    arch = with_layout(arch, cfg, images[0].shape)
    if runs.check_run_folder(out, resume):
        s = restore(out, arch, cfg)
    else:
        s = build_state(arch, cfg)
        if cfg.init is not None:
            s.init = init_from(s.net, cfg.init)
        if arch.layout_texels:
            kept = s.net.set_layout_detail(layout_residual(dataset, arch.scale, progress))
            runs.append_log(out, {"step": 0, "layout_texels": arch.layout_texels, "layout_energy_kept": round(kept, 4)})
    total = math.inf if cfg.steps is None else cfg.steps
    bar = tqdm(total=cfg.steps, initial=s.step, unit="step", desc="upscaler", disable=not progress)
    start = time.time()
    seconds0 = s.seconds
    last_ckpt = last_grid = start
    preview = random_crops(images, dataclasses.replace(cfg, batch_size=4), torch.Generator().manual_seed(cfg.seed),
                           arch.scale)
    record = {}
    s.net.train()
    while s.step < total:
        if cfg.max_minutes is not None and runs.minutes_since(start, time.time()) >= cfg.max_minutes:
            break
        hr, corners = random_crops(images, cfg, s.gen, arch.scale)
        use_gan = cfg.gan_weight > 0 and (cfg.steps is None or s.step >= cfg.gan_start * cfg.steps)
        rec = train_step(s, hr, corners, cfg, use_gan)
        s.step += 1
        s.seconds = seconds0 + time.time() - start
        bar.update(1)
        if s.step % cfg.log_every == 0:
            record = {"step": s.step, **{k: round(v, 6) for k, v in rec.items()}, "seconds": round(s.seconds, 1)}
            runs.append_log(out, record)
            bar.set_postfix(l1=f"{rec['l1']:.4f}")
        now = time.time()
        if runs.minutes_since(last_grid, now) >= cfg.sample_minutes:
            write_grid(out, s, *preview)
            last_grid = now
        if runs.minutes_since(last_ckpt, now) >= cfg.checkpoint_minutes:
            save(out, s, arch, cfg, dataset.meta)
            last_ckpt = now
    bar.close()
    write_grid(out, s, *preview)
    save(out, s, arch, cfg, dataset.meta)
    return record or {"step": s.step}
