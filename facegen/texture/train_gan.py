"""Training the texture GAN (thesis 2.8.3): non-saturating logistic loss, lazy R1, ADA, EMA.

One step is a discriminator update (real and generated images both augmented by
:func:`facegen.texture.ada.augment` with the current p; every ``r1_interval`` steps the R1
penalty gamma / 2 E ||grad D(x)||^2 on reals, scaled by the interval) and a generator update
(style mixing with probability ``style_mixing``). Adam with betas (0, 0.99) for both, lr
0.0025 as in the thesis, batch 16. p follows :class:`facegen.texture.ada.AdaController`.
The generator used for sampling is an exponential moving average of G (half-life
``ema_kimg`` thousand images, ramped up over the first 5 % of training).

Run folder layout: :mod:`facegen.texture.runs`. Checkpoints every ``checkpoint_minutes`` and at
the end; sample grids (fixed latents, the EMA generator) every ``sample_minutes``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..core.errors import BadInputError
from ..io import trainstate
from ..io.checkpoint import save_checkpoint
from ..io.images import write_image
from . import runs
from .ada import AdaController, augment
from .albedoset import load_albedo_set
from .gan import (
    Discriminator,
    GanConfig,
    Generator,
    calibrate_coefficients,
    count_params,
    high_pass_bound,
    item_inputs,
    low_rank_basis,
    low_rank_coefficients,
)

KIND = "texture-gan"


@dataclass(frozen=True)
class GanTrainConfig:
    """Training recipe (stored in config.json and train_state.json).

    kimg:               stop after this many thousand real images (None: only ``max_minutes``)
    max_minutes:        stop (with a checkpoint) after this much wall time (None: no limit)
    r1_gamma:           R1 weight; r1_interval its lazy interval
    ada_target, ada_interval, ada_kimg: the ADA controller (see AdaController); ada=False keeps p = 0
    ema_kimg:           half-life of the generator EMA, thousand images
    style_mixing:       probability of mixing two latents in a generator step
    """

    batch_size: int = 16
    lr: float = 0.0025
    kimg: float | None = 500.0
    max_minutes: float | None = None
    r1_gamma: float = 0.5
    r1_interval: int = 16
    ada: bool = True
    ada_target: float = 0.6
    ada_interval: int = 4
    ada_kimg: float = 100.0
    ema_kimg: float = 5.0
    style_mixing: float = 0.9
    seed: int = 0
    checkpoint_minutes: float = 3.0
    sample_minutes: float = 5.0
    log_every: int = 20
    grid_count: int = 8

    def __post_init__(self):
        if self.batch_size < 2:
            raise BadInputError(f"expected a batch of at least 2, got {self.batch_size}", key="batch_size")
        if self.kimg is None and self.max_minutes is None:
            raise BadInputError("set kimg or max_minutes (or both)", key="kimg")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class _State:
    G: Generator
    D: Discriminator
    G_ema: Generator
    opt_g: torch.optim.Optimizer
    opt_d: torch.optim.Optimizer
    ada: AdaController
    gen: torch.Generator
    step: int = 0
    nimg: int = 0
    seconds: float = 0.0


def _optimizer(params, cfg: GanTrainConfig, interval: int | None):
    # Lazy regularization: rescale lr and betas so the regularized model follows the same schedule.
    ratio = interval / (interval + 1) if interval else 1.0
    return torch.optim.Adam(params, lr=cfg.lr * ratio, betas=(0.0, 0.99 ** ratio), eps=1e-8)


def build_state(arch: GanConfig, cfg: GanTrainConfig) -> _State:
    torch.manual_seed(cfg.seed)
    G, D = Generator(arch), Discriminator(arch)
    G_ema = Generator(arch).eval()
    G_ema.load_state_dict(G.state_dict())
    G_ema.requires_grad_(False)
    ada = AdaController(0.0, cfg.ada_target, cfg.ada_interval, cfg.ada_kimg, cfg.batch_size)
    gen = torch.Generator().manual_seed(cfg.seed)
    return _State(G, D, G_ema, _optimizer(G.parameters(), cfg, None), _optimizer(D.parameters(), cfg, cfg.r1_interval),
                  ada, gen)


def _mapping_mixed(G: Generator, z: torch.Tensor, gen: torch.Generator, prob: float):
    ws = G.mapping(z, update_avg_beta=0.995)
    if prob > 0 and torch.rand((), generator=gen) < prob:
        cutoff = int(torch.randint(1, G.num_ws, (), generator=gen))
        ws2 = G.mapping(G.latent_input(torch.randn(z.shape, generator=gen))[0])
        ws = torch.cat([ws[:, :cutoff], ws2[:, cutoff:]], 1)
    return ws


def d_step(s: _State, real: torch.Tensor, cfg: GanTrainConfig) -> dict:
    """One discriminator update (with R1 every r1_interval steps). real: (N, 3, H, W) in [-1, 1]."""
    p = s.ada.p if cfg.ada else 0.0
    s.D.requires_grad_(True)
    with torch.no_grad():
        fake = s.G(torch.randn(real.shape[0], s.G.cfg.z_dim, generator=s.gen))
    logits_fake = s.D(augment(fake, p, s.gen))
    logits_real = s.D(augment(real, p, s.gen))
    loss = F.softplus(logits_fake).mean() + F.softplus(-logits_real).mean()
    s.opt_d.zero_grad(set_to_none=True)
    loss.backward()
    s.opt_d.step()
    if cfg.ada:
        s.ada.observe(logits_real)
    out = {"loss_d": float(loss.detach()), "real_sign": float(torch.sign(logits_real.detach()).mean())}
    if cfg.r1_gamma > 0 and s.step % cfg.r1_interval == 0:
        x = real.detach().requires_grad_(True)
        logits = s.D(augment(x, p, s.gen))
        (grad,) = torch.autograd.grad(logits.sum(), x, create_graph=True)
        penalty = grad.square().sum((1, 2, 3)).mean()
        s.opt_d.zero_grad(set_to_none=True)
        (penalty * (cfg.r1_gamma / 2) * cfg.r1_interval).backward()
        s.opt_d.step()
        out["r1"] = float(penalty.detach())
    return out


def g_step(s: _State, cfg: GanTrainConfig) -> dict:
    """One generator update, then the EMA."""
    p = s.ada.p if cfg.ada else 0.0
    s.D.requires_grad_(False)
    z, coef = s.G.latent_input(torch.randn(cfg.batch_size, s.G.cfg.z_dim, generator=s.gen))
    fake = s.G.synthesis(_mapping_mixed(s.G, z, s.gen, cfg.style_mixing), coef=coef)
    loss = F.softplus(-s.D(augment(fake, p, s.gen))).mean()
    s.opt_g.zero_grad(set_to_none=True)
    loss.backward()
    s.opt_g.step()
    s.D.requires_grad_(True)
    update_ema(s, cfg)
    return {"loss_g": float(loss.detach())}


def update_ema(s: _State, cfg: GanTrainConfig) -> None:
    ema_nimg = min(cfg.ema_kimg * 1000.0, max(s.nimg, cfg.batch_size) * 0.05)  # ramp-up
    beta = 0.5 ** (cfg.batch_size / max(ema_nimg, 1e-8))
    with torch.no_grad():
        for pe, p in zip(s.G_ema.parameters(), s.G.parameters()):
            pe.copy_(p.lerp(pe, beta))
        for be, b in zip(s.G_ema.buffers(), s.G.buffers()):
            be.copy_(b)


def model_config(arch: GanConfig, cfg: GanTrainConfig, data_meta: dict, s: _State) -> dict:
    return {
        "kind": KIND,
        "gan": arch.to_json(),
        "image": {"encoding": "sRGB, [-1, 1] = 2 x (8-bit value / 255) - 1", "layout": data_meta.get("layout")},
        "template": data_meta.get("template", {}),
        "data": {"source": data_meta.get("source"), "count": data_meta.get("count"),
                 "tile_px": data_meta.get("tile_px")},
        "train": cfg.to_json(),
        "progress": {"step": s.step, "kimg": round(s.nimg / 1000.0, 3), "augment_p": s.ada.p,
                     "seconds": round(s.seconds, 1)},
        "params": {"generator": count_params(s.G), "discriminator": count_params(s.D)},
    }


def save(out: Path, s: _State, arch: GanConfig, cfg: GanTrainConfig, data_meta: dict) -> None:
    """The EMA generator as the model (a low-rank one with its coefficients calibrated:
    gan.calibrate_coefficients), then the full training state (uncalibrated)."""
    model, config = s.G_ema, model_config(arch, cfg, data_meta, s)
    if arch.low_rank and not arch.coef_bank:  # (a coefficient bank's draws have the maps' moments already)
        model = copy.deepcopy(s.G_ema)
        config["coefficient_calibration"] = calibrate_coefficients(model, seed=cfg.seed)
    save_checkpoint(out, model.state_dict(), config)
    tensors = {}
    tensors.update(trainstate.module_tensors("G", s.G))
    tensors.update(trainstate.module_tensors("D", s.D))
    tensors.update(trainstate.module_tensors("G_ema", s.G_ema))
    tg, mg = trainstate.optimizer_tensors("opt_g", s.opt_g)
    td, md = trainstate.optimizer_tensors("opt_d", s.opt_d)
    tensors.update(tg)
    tensors.update(td)
    tensors["rng"] = runs.rng_tensor(s.gen)
    meta = {"kind": KIND, "gan": arch.to_json(), "train": cfg.to_json(), "opt_g": mg, "opt_d": md,
            "ada": s.ada.state(), "step": s.step, "nimg": s.nimg, "seconds": s.seconds}
    trainstate.save_train_state(out, tensors, meta)


def restore(out: Path, arch: GanConfig, cfg: GanTrainConfig) -> _State:
    tensors, meta = trainstate.read_train_state(out)
    if meta.get("gan") != arch.to_json():
        raise BadInputError("the run in this folder has another architecture; start a new folder or drop --resume",
                            path=out / trainstate.STATE_JSON, key="gan")
    saved = {k: v for k, v in meta.get("train", {}).items() if k not in ("kimg", "max_minutes")}
    now = {k: v for k, v in cfg.to_json().items() if k not in ("kimg", "max_minutes")}
    if saved != now:
        key = next(k for k in now if saved.get(k) != now[k])
        raise BadInputError(f"the run in this folder used {key}={saved.get(key)!r}, not {now[key]!r}",
                            path=out / trainstate.STATE_JSON, key=f"train.{key}")
    s = build_state(arch, cfg)
    for name, module in (("G", s.G), ("D", s.D), ("G_ema", s.G_ema)):
        for k, v in module.state_dict().items():
            # runs saved before the residual bound / the coefficient calibration existed
            if k in ("residual_bound", "coef_shift", "coef_matrix") and f"{name}/{k}" not in tensors:
                tensors[f"{name}/{k}"] = v
        trainstate.load_module(name, module, tensors, out / trainstate.STATE_TENSORS)
    trainstate.load_optimizer("opt_g", s.opt_g, tensors, meta["opt_g"])
    trainstate.load_optimizer("opt_d", s.opt_d, tensors, meta["opt_d"])
    s.gen.set_state(tensors["rng"])
    s.ada = AdaController.from_state(meta["ada"])
    s.step, s.nimg, s.seconds = int(meta["step"]), int(meta["nimg"]), float(meta["seconds"])
    return s


def write_grid(out: Path, s: _State, cfg: GanTrainConfig, reals: np.ndarray) -> Path:
    """Fixed-latent samples of the EMA generator above a row of training images (decoded to
    colour for a skin-parameter generator)."""
    n = cfg.grid_count
    z, noise = item_inputs(s.G_ema, cfg.seed, range(n))
    with torch.no_grad():
        fake = runs.to_uint8(s.G_ema.decode(s.G_ema(z, noise=noise)))
        if s.G_ema.cfg.output != "rgb":
            reals = runs.to_uint8(s.G_ema.decode(torch.from_numpy(np.array(reals[: min(n, 4)]))))
    cols = min(n, 4)
    grid = runs.image_grid(np.concatenate([np.asarray(reals[:cols]), fake]), cols)
    path = out / "samples" / f"step_{s.step:07d}.png"
    write_image(path, grid)
    return path


def train_texture_gan(data, out, arch: GanConfig = GanConfig(), cfg: GanTrainConfig = GanTrainConfig(), *,
                      resume: bool = False, progress: bool = True, template=None) -> dict:
    """Train on an albedo set (its ``train_<height>.npy`` stack, or shrunk PNGs) into run folder ``out``.

    A "skin-params" generator trains on the set's maps fitted per texel to skin parameters
    (:func:`facegen.texture.skinparams.skin_param_stack`, which needs ``template``); the
    discriminator sees parameter maps. Returns the last log record (step, kimg, losses, augment_p, r_t).
    """
    from tqdm import tqdm

    dataset = load_albedo_set(data)
    if arch.width != 2 * arch.height:
        raise BadInputError(f"an atlas GAN needs width = 2 x height, got {arch.width}x{arch.height}", key="gan.width")
    params = arch.output == "skin-params"
    if params:
        if template is None:
            raise BadInputError("a skin-parameter generator needs the template to fit the maps", key="template")
        from .masks import region_masks
        from .skinparams import skin_param_stack

        images = np.array(skin_param_stack(dataset, arch.height, template, progress=progress))  # in memory
        inside = torch.from_numpy(region_masks(template, arch.height).inside.astype(np.float32))
    else:
        images = dataset.stack(arch.height)  # (N, H, 2H, 3) uint8
    if len(images) < 2:
        raise BadInputError("needs at least 2 maps", path=dataset.path)
    out = runs.ensure_dir(out)
    resuming = runs.check_run_folder(out, resume)
    if params and arch.param_range is None:
        # the training maps' parameter range bounds the generator's output (skinparams.bound_params);
        # a run started before the bound existed resumes without it, as it was
        old = trainstate.read_train_state(out)[1].get("gan", {}) if resuming else {"param_range": True}
        if "param_range" in old:
            from .skinparams import fit_param_range

            arch = dataclasses.replace(arch, param_range=fit_param_range(images, inside.numpy() > 0.5))
    if resuming:
        s = restore(out, arch, cfg)
    else:
        s = build_state(arch, cfg)
        if arch.mean_base:  # the average atlas, in the networks' range; restored with the weights on --resume
            mean = torch.from_numpy(images.mean(0, keepdims=True)) if params else runs.to_model_range(images).mean(0, keepdim=True)
            for g in (s.G, s.G_ema):
                g.base.copy_(mean)
        if arch.low_rank:  # the training maps' own low-frequency modes (restored with the weights on --resume)
            maps = images if params else runs.to_model_range(images).numpy()
            basis, bound = low_rank_basis(maps, arch.low_rank, arch.low_sigma), high_pass_bound(maps, arch.low_sigma)
            for g in (s.G, s.G_ema):
                g.basis.copy_(basis)
                g.hp_bound.copy_(bound)
            if arch.coef_bank:
                if arch.coef_bank != len(maps):
                    raise BadInputError(f"coef_bank is {arch.coef_bank}, the data has {len(maps)} maps",
                                        path=dataset.path, key="coef_bank")
                coefs = low_rank_coefficients(maps, basis, arch.low_sigma)
                for g in (s.G, s.G_ema):
                    g.coef_values.copy_(coefs)
        if params:
            for g in (s.G, s.G_ema):
                g.inside.copy_(inside)
    if params:  # a function of the data: set on every start, a resumed older run included
        from .skinparams import residual_bound

        bound = torch.from_numpy(residual_bound(images))
        for g in (s.G, s.G_ema):
            g.residual_bound.copy_(bound)
    total = math.inf if cfg.kimg is None else cfg.kimg * 1000
    bar = tqdm(total=None if cfg.kimg is None else int(total), initial=min(s.nimg, int(total)) if cfg.kimg else s.nimg,
               unit="img", desc="texture GAN", disable=not progress)
    start = time.time()
    seconds0 = s.seconds
    last_ckpt = last_grid = start
    record = {}
    n_data = len(images)
    if s.step == 0:
        write_grid(out, s, cfg, images)
    while s.nimg < total:
        if cfg.max_minutes is not None and runs.minutes_since(start, time.time()) >= cfg.max_minutes:
            break
        idx = torch.randint(0, n_data, (cfg.batch_size,), generator=s.gen).numpy()
        real = torch.from_numpy(images[np.sort(idx)]) if params else runs.to_model_range(images[np.sort(idx)])
        rec = d_step(s, real, cfg)
        rec.update(g_step(s, cfg))
        s.step += 1
        s.nimg += cfg.batch_size
        s.seconds = seconds0 + time.time() - start
        bar.update(cfg.batch_size)
        if s.step % cfg.log_every == 0:
            record = {"step": s.step, "kimg": round(s.nimg / 1000, 3), **{k: round(v, 5) for k, v in rec.items()},
                      "augment_p": round(s.ada.p, 5), "rt": None if math.isnan(s.ada.last_rt) else round(s.ada.last_rt, 4),
                      "seconds": round(s.seconds, 1)}
            runs.append_log(out, record)
            bar.set_postfix(p=f"{s.ada.p:.3f}", d=f"{rec['loss_d']:.3f}", g=f"{rec['loss_g']:.3f}")
        now = time.time()
        if runs.minutes_since(last_grid, now) >= cfg.sample_minutes:
            write_grid(out, s, cfg, images)
            last_grid = now
        if runs.minutes_since(last_ckpt, now) >= cfg.checkpoint_minutes:
            save(out, s, arch, cfg, dataset.meta)
            last_ckpt = now
    bar.close()
    write_grid(out, s, cfg, images)
    save(out, s, arch, cfg, dataset.meta)
    return record or {"step": s.step, "kimg": round(s.nimg / 1000, 3), "augment_p": s.ada.p}
