"""Checkpoints are data: ``weights.safetensors`` (tensors only) beside ``config.json``.

config.json holds everything needed to rebuild and trust the model: its kind and
architecture, the template hash, the data normalization, the training recipe, the torch
version and the metrics. Loading never unpickles; a checkpoint for another template, a
truncated file, or a config that does not match the weights is refused with a clear message.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..core.errors import BadInputError, MissingInputError
from .atomic import atomic_path

WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
FORMAT_VERSION = 1


def save_checkpoint(folder: str | os.PathLike, state: dict[str, torch.Tensor], config: dict) -> None:
    """Write weights then config (config last: a folder with a config has complete weights)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    with atomic_path(folder / WEIGHTS) as tmp:
        save_file(tensors, str(tmp), metadata={"format_version": str(FORMAT_VERSION)})
    body = {"format_version": FORMAT_VERSION, "torch_version": torch.__version__, **config}
    with atomic_path(folder / CONFIG) as tmp:
        tmp.write_text(json.dumps(body, indent=2, sort_keys=False) + "\n")


def read_config(folder: str | os.PathLike) -> dict:
    folder = Path(folder)
    path = folder / CONFIG
    if not folder.exists():
        raise MissingInputError("model folder not found", path=folder)
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise BadInputError(f"not a model folder (no {CONFIG})", path=folder) from None
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e.msg}, line {e.lineno})", path=path) from None
    if config.get("format_version") != FORMAT_VERSION:
        raise BadInputError(f"unsupported format_version {config.get('format_version')!r}", path=path, key="format_version")
    return config


def read_weights(folder: str | os.PathLike) -> dict[str, torch.Tensor]:
    path = Path(folder) / WEIGHTS
    if not path.exists():
        raise BadInputError(f"{WEIGHTS} is missing", path=folder)
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise BadInputError(f"weights are damaged or truncated ({e})", path=path) from None


def check_template(config: dict, template_hash: str, folder) -> None:
    want = config.get("template", {}).get("hash")
    if want != template_hash:
        raise BadInputError(
            f"was trained on template {want}, this template is {template_hash} "
            "(another mesh or part segmentation); retrain or pass the matching template",
            path=Path(folder) / CONFIG, key="template.hash",
        )


def load_state_into(module: torch.nn.Module, state: dict[str, torch.Tensor], folder,
                    optional: tuple[str, ...] = ()) -> None:
    """Load weights strictly; a name or shape mismatch means config and weights disagree.
    Tensors named in ``optional`` may be absent (they keep the module's defaults)."""
    own = module.state_dict()
    state = {**{k: own[k] for k in optional if k in own and k not in state}, **state}
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if missing or extra:
        detail = f"missing {missing[:3]}" if missing else f"unexpected {extra[:3]}"
        raise BadInputError(f"weights do not match config.json ({detail})", path=Path(folder) / WEIGHTS)
    for name, tensor in state.items():
        if tuple(own[name].shape) != tuple(tensor.shape):
            raise BadInputError(
                f"weights do not match config.json: '{name}' is {tuple(tensor.shape)}, the config builds "
                f"{tuple(own[name].shape)}",
                path=Path(folder) / WEIGHTS,
            )
    module.load_state_dict(state, strict=True)


def export_model(src: str | os.PathLike, dst: str | os.PathLike, *, half: bool = True,
                 keep_full: tuple[str, ...] = ("mean_face", "std", "prior_mean", "prior_scale"),
                 state: dict[str, torch.Tensor] | None = None, extra: dict | None = None) -> None:
    """Copy a trained model to ``dst`` for shipping: weights (optionally float16) and config.

    Tensors named in ``keep_full`` stay float32 (the mean face needs better than fp16's
    0.06 mm steps at 100 mm). The training state is not copied. ``state`` replaces the run's
    weights (a model changed after training, e.g. by fit_prior); ``extra`` adds config keys.
    """
    config = read_config(src)
    state = read_weights(src) if state is None else {k: v.detach().contiguous() for k, v in state.items()}
    if half:
        state = {k: v if k in keep_full or not v.is_floating_point() else v.half() for k, v in state.items()}
    body = {k: v for k, v in config.items() if k not in ("format_version", "torch_version")}
    body["weights_dtype"] = "float16" if half else "float32"
    body.update(extra or {})
    save_checkpoint(dst, state, body)
    if (Path(src) / "template").is_dir():  # a studio template travels with its model
        import shutil

        shutil.copytree(Path(src) / "template", Path(dst) / "template", dirs_exist_ok=True)
    metrics = Path(src) / "metrics.jsonl"
    if metrics.exists():
        with atomic_path(Path(dst) / "metrics.jsonl") as tmp:
            tmp.write_bytes(metrics.read_bytes())
