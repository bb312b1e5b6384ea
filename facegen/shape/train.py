"""Training the shape model (thesis sections 2.4-2.5): step, evaluate, save, resume.

Runs in one process or under ``torchrun --nproc-per-node N`` (DistributedDataParallel, gloo
on the CPU, NCCL on a GPU); each rank takes a slice of every global batch, so the results
format and the schedule are the same for any N. Rank 0 writes everything.

The output folder holds a loadable model at every checkpoint (``config.json`` +
``weights.safetensors``), ``train_state.safetensors`` + ``train_state.json`` (optimizer and
position, for ``--resume``) and ``metrics.jsonl`` (one line per epoch).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ..core.errors import BadInputError
from ..io import trainstate
from ..io.atomic import atomic_path
from ..io.checkpoint import save_checkpoint
from .allocation import Allocation, allocate, floors
from .losses import contrastive_locality, kl_divergence, reconstruction_l1
from .mixing import blend_weights, part_mix
from .partvae import ShapeModelConfig, ShapeVAE, build_model

if TYPE_CHECKING:
    from ..template import Template

CONTRASTIVE_MODES = ("sampled", "all", "none")
AUGMENT_MODES = ("none", "rotate")


def rotation_mix(faces: torch.Tensor, mean_face: torch.Tensor, batch: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
    """The "rotate" augmentation (TrainConfig.augment) for the faces of one global batch.

    faces (N, V, 3) mm, all training faces; batch: indices into faces. Returns (len(batch), V, 3)
    mm: mean + cos(t) (x_i - mean) + sin(t) (x_j - mean), j another training face drawn at random.
    """
    n = len(faces)
    partner = (batch + rng.integers(1, n, size=len(batch))) % n  # never the face itself
    theta = rng.uniform(0.0, 2.0 * np.pi, size=len(batch))
    c = torch.from_numpy(np.cos(theta)).float()[:, None, None]
    s = torch.from_numpy(np.sin(theta)).float()[:, None, None]
    return mean_face + c * (faces[batch] - mean_face) + s * (faces[partner] - mean_face)


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe. Defaults are the thesis's (section 2.5) unless noted."""

    epochs: int = 70
    batch_size: int = 16
    lr: float = 8e-4
    lr_decay: float = 0.99  # per epoch
    warmup_steps: int = 100  # linear LR warm-up (not in the thesis: Adam at 8e-4 from step 0 diverged)
    w_kl: float = 1e-3
    w_con: float = 1e-4  # at epoch 0, times w_con_growth per epoch
    w_con_growth: float = 1.1
    contrastive: str = "sampled"  # "all": every part every step (eq. 2.6 as written); "sampled": one random part per face, x P; "none"
    contrastive_range: float = 10.0  # z_i replaced by U(-r, r)
    # "mean": L1 terms averaged over vertices and coordinates; "sum": eq. 2.4 and 2.6 as written,
    # L1 norms summed over the V x 3 coordinates (mean over the batch). The two differ only in
    # how strong the KL term is: under "sum" 1e-3 KL is 1/(3V) as strong against the L1 terms.
    reduction: str = "sum"
    # "none": the training faces as they are (the thesis); "rotate": each face of a batch is
    # replaced by mean + cos(t) (x_i - mean) + sin(t) (x_j - mean) with another training face j and
    # t ~ U(0, 2 pi). Two independent draws of a Gaussian N(mean, S) mixed this way are again a draw
    # of N(mean, S), so for Gaussian shape data (ICT's identity modes) this makes fresh faces of the
    # training distribution from the training faces alone (docs/shape-model.md measures it).
    augment: str = "none"
    # Share of every batch replaced by part-mixed faces (facegen/shape/mixing.py): each part from
    # another face of the batch, blended across a band of mix_band_mm around the part boundaries.
    part_mix: float = 0.0
    mix_band_mm: float = 8.0
    val_fraction: float = 0.2
    seed: int = 0
    checkpoint_minutes: float = 3.0
    threads: int = 0  # 0: all cores, shared among the ranks

    def __post_init__(self):
        if self.reduction not in ("mean", "sum"):
            raise BadInputError(f"'{self.reduction}', expected 'mean' or 'sum'", key="reduction")
        if self.augment not in AUGMENT_MODES:
            raise BadInputError(f"'{self.augment}', expected one of {', '.join(AUGMENT_MODES)}", key="augment")
        if self.contrastive not in CONTRASTIVE_MODES:
            raise BadInputError(f"'{self.contrastive}', expected one of {', '.join(CONTRASTIVE_MODES)}", key="contrastive")
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise BadInputError("must be at least 1", key=name)
        if not 0.0 <= self.part_mix <= 1.0:
            raise BadInputError("must be between 0 and 1", key="part_mix")
        if not self.mix_band_mm > 0:
            raise BadInputError("must be > 0", key="mix_band_mm")

    def recipe(self) -> dict:
        """What defines the run (resume refuses another): threads and checkpoint cadence do not;
        keys added since the first runs are left out at their defaults, so those runs resume."""
        out = {k: v for k, v in asdict(self).items() if k not in ("threads", "checkpoint_minutes")}
        for name, default in NEW_TRAIN_KEYS.items():
            if out[name] == default:
                del out[name]
        return out

    def w_con_at(self, epoch: int) -> float:
        return 0.0 if self.contrastive == "none" else self.w_con * self.w_con_growth**epoch

    def lr_at(self, epoch: int, step: int) -> float:
        warm = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps else 1.0
        return self.lr * self.lr_decay**epoch * warm


NEW_TRAIN_KEYS = {"part_mix": 0.0, "mix_band_mm": 8.0}


class TrainingLoss(torch.nn.Module):
    """One step's loss as a module, so DistributedDataParallel sees a single forward.

    forward(x (B, V, 3) normalized, w_con, generator) -> (total, terms dict of floats)
    """

    def __init__(self, model: ShapeVAE, config: TrainConfig):
        super().__init__()
        self.model = model
        self.config = config
        outside = torch.ones(len(model.config.part_names), model.n_verts)
        if model.config.kind == "part":
            for i in range(len(model.config.part_names)):
                outside[i, getattr(model, f"part_vertices_{i}")] = 0.0
        self.register_buffer("outside", outside, persistent=False)

    def forward(self, x: torch.Tensor, w_con: float, generator: torch.Generator):
        cfg = self.config
        mu, logvar = self.model.encode_normalized(x)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        z = mu + eps * (0.5 * logvar).exp()
        face = self.model.decode_normalized(z)
        scale = float(x.shape[1] * 3) if cfg.reduction == "sum" else 1.0
        rec = reconstruction_l1(face, x)
        kl = kl_divergence(mu, logvar)
        total = scale * rec + cfg.w_kl * kl
        terms = {"rec": rec.detach(), "kl": kl.detach()}
        if cfg.contrastive != "none" and w_con > 0:
            slices = self.model.config.part_slices()
            parts = None
            if cfg.contrastive == "sampled":
                parts = torch.randint(len(slices), (x.shape[0],), generator=generator)
            con = contrastive_locality(self.model.decode_normalized, z, face, slices, self.outside, parts,
                                       -cfg.contrastive_range, cfg.contrastive_range, generator)
            total = total + scale * w_con * con
            terms["con"] = con.detach()
        return total, terms


@dataclass
class Run:
    """Where a training run stands."""

    epoch: int = 0  # next epoch to run
    step: int = 0  # optimizer steps taken
    seconds: float = 0.0  # training time so far, over all sessions
    history: list = field(default_factory=list)


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed() -> tuple[int, int]:
    """Join the process group torchrun set up (if any). Returns (rank, world size)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return _dist_info()


def evaluate(model: ShapeVAE, verts_mm: torch.Tensor, part_ids: np.ndarray | None = None,
             part_names=(), batch: int = 64) -> dict:
    """Mean per-vertex Euclidean error (mm) of reconstructions from mu, overall and per part."""
    errors = []
    model.eval()
    with torch.no_grad():
        for start in range(0, len(verts_mm), batch):
            x = verts_mm[start : start + batch]
            mu, _ = model.encode(x)
            errors.append((model.decode(mu) - x).norm(dim=2))
    model.train()
    err = torch.cat(errors)  # (N, V)
    out = {"mean_mm": float(err.mean()), "per_face_max_mm": float(err.mean(1).max())}
    if part_ids is not None:
        out["parts"] = {name: float(err[:, torch.as_tensor(part_ids == k)].mean()) for k, name in enumerate(part_names)}
    return out


def _save_train_state(out: Path, optimizer: torch.optim.Optimizer, run: Run, recipe: dict) -> None:
    tensors, opt = trainstate.optimizer_tensors("opt", optimizer)
    trainstate.save_train_state(out, tensors, {"run": asdict(run), "recipe": recipe, "opt": opt})


def _load_train_state(out: Path, optimizer: torch.optim.Optimizer, names: list[str]) -> tuple[Run, dict]:
    """Resume position and recipe; ``names`` (the model's parameter names, in order) read the
    states written before io.trainstate, keyed by parameter name with the groups at the top."""
    tensors, doc = trainstate.read_train_state(out)
    if "opt" in doc:
        trainstate.load_optimizer("opt", optimizer, tensors, doc["opt"])
    else:
        old = trainstate.tensors_by_parameter_index("opt", tensors, names)
        trainstate.load_optimizer("opt", optimizer, old, {"param_groups": doc["param_groups"]})
    return Run(**doc["run"]), doc["recipe"]


def train_shape(
    data: str | os.PathLike,
    out: str | os.PathLike,
    *,
    model_config: ShapeModelConfig | None = None,
    kind: str = "part",
    latent_budget: int | None = None,
    config: TrainConfig = TrainConfig(),
    resume: bool = False,
    src=None,
    progress: bool = True,
    stop_after_epochs: int | None = None,
) -> dict:
    """Train a shape model on a dataset; returns the final metrics. See the module docstring.

    stop_after_epochs: end this call after that many epochs (the run stays resumable).
    latent_budget: split this many latent numbers over the parts from the training split
    (facegen/shape/allocation.py) instead of ``model_config``'s sizes. The sizes and their
    per-part floors are stored in config.json under "allocation" (printed with ``progress``).
    """
    from ..data import load_dataset

    rank, world = init_distributed()
    threads = config.threads or os.cpu_count() or 1
    torch.set_num_threads(max(1, threads // world))
    out = Path(out)
    dataset = load_dataset(data)
    template = dataset.template(src)
    train_idx, val_idx = dataset.split(config.val_fraction)
    verts = torch.from_numpy(np.array(dataset.vertices, dtype=np.float32))  # a writable copy of the memmap
    train_x, val_x = verts[train_idx], verts[val_idx]
    mean_face = train_x.mean(0)
    std = float((train_x - mean_face).std())
    mc = model_config or ShapeModelConfig(kind=kind, part_names=template.parts.names)
    if mc.kind == "global" and config.contrastive != "none":
        raise BadInputError("the global baseline has no part encoders; train it with contrastive 'none'",
                            key="contrastive")
    allocation = _allocation(mc, latent_budget, train_x, val_x, template)
    if allocation is not None:
        mc = replace(mc, part_dims=allocation.dims)
        if progress and rank == 0:
            tqdm.write(f"latent sizes ({allocation.method}) and each part's linear floor on the validation split:\n"
                       + "\n".join(allocation.lines()))
    recipe = {"train": config.recipe(), "architecture": mc.to_dict()}

    torch.manual_seed(config.seed)
    model = build_model(mc, template, mean_face.numpy(), std)
    loss_module = TrainingLoss(model, config)
    if world > 1:
        # Every rank builds the same sparse operators; DDP cannot broadcast CSR tensors.
        sparse = [n for n, b in loss_module.named_buffers() if b.layout != torch.strided]
        torch.nn.parallel.DistributedDataParallel._set_params_and_buffers_to_ignore_for_model(loss_module, sparse)
        loss_module = torch.nn.parallel.DistributedDataParallel(loss_module, broadcast_buffers=False)
    names = [n for n, _ in model.named_parameters()]
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    run = Run()
    if resume and (out / "train_state.json").exists():
        run, saved_recipe = _load_train_state(out, optimizer, names)
        if saved_recipe != json.loads(json.dumps(recipe)):
            raise BadInputError("the run in this folder used another recipe; start a new folder or drop --resume",
                                path=out / "train_state.json", key="recipe")
        from ..io.checkpoint import load_state_into, read_weights
        from .partvae import OPTIONAL_BUFFERS

        load_state_into(model, read_weights(out), out, optional=OPTIONAL_BUFFERS)
        if rank == 0:  # epochs logged after the last checkpoint are run again: drop their lines
            with atomic_path(out / "metrics.jsonl") as tmp:
                tmp.write_text("".join(json.dumps(line) + "\n" for line in run.history))
    elif (out / "train_state.json").exists() and rank == 0:
        raise BadInputError("holds a training run already; pass --resume to continue it", path=out)

    template_info = {"name": template.name, "hash": template.hash}
    studio = dataset.meta["template"].get("files")
    if studio and rank == 0:
        # A studio template travels with the model, so it can be loaded without the dataset.
        import shutil

        shutil.copytree(dataset.path / "template", out / "template", dirs_exist_ok=True)
        template_info.update(files=studio, units=dataset.meta["template"].get("units", "mm"))
    meta = {
        "kind": "shape",
        "architecture": mc.to_dict(),
        "template": template_info,
        "normalization": {"mean_face": "buffer 'mean_face' (V, 3) mm, mean of the training split",
                          "std_mm": std, "input": "(verts_mm - mean_face) / std_mm"},
        "data": {"path": str(Path(data)), "count": len(dataset), "train": len(train_idx), "val": len(val_idx),
                 "source": dataset.meta.get("source"), "seed": dataset.meta.get("seed"),
                 "template_hash": dataset.template_hash},
        "training": recipe["train"],
    }
    if allocation is not None:
        meta["allocation"] = allocation.to_dict()
    mix_weights = None
    if config.part_mix > 0:
        if mc.kind != "part":
            raise BadInputError("part mixing needs a part-based model", key="part_mix")
        mix_weights = torch.from_numpy(blend_weights(template.verts, template.part_ids, len(template.parts.names),
                                                     config.mix_band_mm)).float()
    steps_per_epoch = math.ceil(len(train_idx) / config.batch_size)
    last_save = time.monotonic()
    epochs_this_call = 0
    n_train = len(train_idx)
    while run.epoch < config.epochs:
        epoch = run.epoch
        started = time.monotonic()
        order = np.random.default_rng([config.seed, epoch]).permutation(n_train)
        w_con = config.w_con_at(epoch)
        sums: dict[str, float] = {}
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}", unit="step",
                   disable=not progress or rank != 0, leave=False)
        for s in bar:
            batch = order[s * config.batch_size : (s + 1) * config.batch_size]
            mine = batch[rank::world]
            for group in optimizer.param_groups:
                group["lr"] = config.lr_at(epoch, run.step)
            gen = torch.Generator().manual_seed(int(np.random.default_rng([config.seed, epoch, s, rank]).integers(2**62)))
            if config.augment == "rotate" or mix_weights is not None:
                # Drawn for the whole global batch, then sliced, so any world size sees the same faces.
                faces = train_x[batch]
                if config.augment == "rotate":
                    faces = rotation_mix(train_x, mean_face, batch, np.random.default_rng([config.seed, epoch, s, 7]))
                if mix_weights is not None:
                    faces = part_mix(faces, mix_weights, config.part_mix, np.random.default_rng([config.seed, epoch, s, 11]))
                x = model.normalize(faces[rank::world])
            else:
                x = model.normalize(train_x[mine])
            loss, terms = loss_module(x, w_con, gen)
            optimizer.zero_grad(set_to_none=True)
            # Each rank's loss is a mean over its slice; DDP averages gradients over ranks.
            loss.backward()
            optimizer.step()
            run.step += 1
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            bar.set_postfix(rec_mm=f"{sums['rec'] / (s + 1) * std:.2f}")
        run.seconds += time.monotonic() - started
        run.epoch += 1
        epochs_this_call += 1
        if rank == 0:
            val = evaluate(model, val_x)
            line = {"epoch": run.epoch, "step": run.step, "seconds": round(run.seconds, 1),
                    "lr": config.lr_at(epoch, run.step), "w_con": w_con,
                    **{f"train_{k}": v / steps_per_epoch for k, v in sums.items()},
                    "train_rec_mm_l1": sums["rec"] / steps_per_epoch * std, "val_mm": val["mean_mm"]}
            run.history.append(line)
            out.mkdir(parents=True, exist_ok=True)
            with open(out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(line) + "\n")
            if progress:
                tqdm.write(f"epoch {run.epoch:3d}  val {val['mean_mm']:.3f} mm  rec(L1) {line['train_rec_mm_l1']:.3f} mm"
                           f"  {run.seconds / 60:.1f} min")
            done = run.epoch == config.epochs
            stopping = stop_after_epochs is not None and epochs_this_call >= stop_after_epochs
            if done or stopping or time.monotonic() - last_save > 60 * config.checkpoint_minutes:
                _checkpoint(out, model, optimizer, run, recipe, meta, template, val_x, train_x, final=done)
                last_save = time.monotonic()
        if stop_after_epochs is not None and epochs_this_call >= stop_after_epochs:
            break
    if world > 1:
        dist.barrier()
    return run.history[-1] if run.history else {}


def parse_part_dims(text: str, names, default: int) -> tuple[int, ...]:
    """'nose=16,ears=17' -> one size per part in ``names`` order (``default`` for the others)."""
    sizes = dict.fromkeys(names, default)
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in sizes:
            raise BadInputError(f"'{item}': expected PART=SIZE with PART one of {', '.join(names)}", key="--part-dims")
        try:
            size = int(value)
        except ValueError:
            size = 0
        if size < 1:
            raise BadInputError(f"'{item}': the size must be a positive integer", key="--part-dims")
        sizes[name] = size
    return tuple(sizes[n] for n in names)


def shape_model_config(data, *, kind: str = "part", part_dims: str | None = None, decoder_fc: str = "dense",
                       fc_band_mm: float = 10.0, encoder_head_channels: int | None = None,
                       src=None) -> ShapeModelConfig:
    """The architecture for a dataset's template from the command's options (defaults: the thesis's)."""
    from ..data import load_dataset

    names = tuple(load_dataset(data).template(src).parts.names)
    base = ShapeModelConfig(kind=kind, part_names=names)
    dims = parse_part_dims(part_dims, names, base.latent_per_part) if part_dims else None
    try:
        return replace(base, part_dims=dims, decoder_fc=decoder_fc, fc_band_mm=float(fc_band_mm),
                       encoder_head_channels=encoder_head_channels)
    except ValueError as e:
        raise BadInputError(str(e), key="--decoder-fc") from None


def _allocation(mc: ShapeModelConfig, budget: int | None, train_x, val_x, template: Template) -> Allocation | None:
    """The latent sizes of a run and their floors: allocated from ``budget``, or the config's own
    ``part_dims`` measured; None for the thesis's equal sizes (nothing to record)."""
    if budget is None and mc.part_dims is None:
        return None
    if mc.kind != "part":
        raise BadInputError("per-part latent sizes need a part-based model", key="latent_budget")
    train, val = train_x.numpy(), val_x.numpy()
    if budget is not None:
        try:
            return allocate(train, val, template.part_ids, template.parts.names, budget)
        except ValueError as e:
            raise BadInputError(str(e), key="latent_budget") from None
    return floors(train, val, template.part_ids, template.parts.names, mc.dims)


def _checkpoint(out, model, optimizer, run, recipe, meta, template: Template, val_x, train_x, final: bool) -> None:
    metrics = {"epochs_done": run.epoch, "steps": run.step, "train_minutes": round(run.seconds / 60, 2),
               "val_mm": run.history[-1]["val_mm"] if run.history else None}
    if final:
        pid = template.part_ids
        metrics["final"] = {
            "train": evaluate(model, train_x, pid, template.parts.names),
            "val": evaluate(model, val_x, pid, template.parts.names),
        }
    # The model first, the resume state last: a resumable state always has its weights.
    save_checkpoint(out, model.state_dict(), {**meta, "metrics": metrics})
    _save_train_state(out, optimizer, run, recipe)
