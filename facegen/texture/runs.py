"""Shared pieces of the texture training loops: run folders, resumable state, sample grids.

A run folder holds

* ``config.json`` + ``weights.safetensors``: the model to sample from (written by
  :func:`facegen.io.checkpoint.save_checkpoint`; config last);
* ``train_state.safetensors`` + ``train_state.json``: everything else a resume needs (all
  networks, optimizer moments, the step, ADA's p, the data RNG), tensors only, never pickled;
  written after the model, so a resumable state always has its weights;
* ``samples/step_<k>.png`` grids and ``log.jsonl`` (one JSON line per log interval).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..core.errors import BadInputError
from ..io.atomic import atomic_path, atomic_write_bytes

STATE_TENSORS = "train_state.safetensors"
STATE_JSON = "train_state.json"


def check_run_folder(out: Path, resume: bool) -> bool:
    """True when ``out`` holds a run to resume; refuse to start over an existing run."""
    has_state = (out / STATE_JSON).exists()
    if has_state and not resume:
        raise BadInputError("holds a training run already; pass --resume to continue it", path=out)
    return has_state and resume


def optimizer_tensors(prefix: str, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Flatten an optimizer's state into named tensors and a JSON-able description."""
    state = opt.state_dict()
    tensors = {}
    for idx, pstate in state["state"].items():
        for key, value in pstate.items():
            t = value if torch.is_tensor(value) else torch.tensor(value)
            tensors[f"{prefix}/{idx}/{key}"] = t.detach().cpu().reshape(-1) if t.dim() == 0 else t.detach().cpu()
    groups = [{k: v for k, v in g.items() if k != "params"} for g in state["param_groups"]]
    return tensors, {"param_groups": groups}


def load_optimizer(prefix: str, opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    own = opt.state_dict()
    state = {"state": {}, "param_groups": []}
    for group, saved in zip(own["param_groups"], meta["param_groups"]):
        state["param_groups"].append({**saved, "params": group["params"]})
    params = [p for g in opt.param_groups for p in g["params"]]
    for name, t in tensors.items():
        head, idx, key = name.split("/", 2) if name.count("/") >= 2 else (None, None, None)
        if head != prefix:
            continue
        entry = state["state"].setdefault(int(idx), {})
        if key == "step":
            t = t.reshape(())
        elif t.numel() == params[int(idx)].numel():
            t = t.reshape(params[int(idx)].shape)  # 0-d moments were stored as (1,)
        entry[key] = t
    opt.load_state_dict(state)


def module_tensors(prefix: str, module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {f"{prefix}/{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def load_module(prefix: str, module: torch.nn.Module, tensors: dict[str, torch.Tensor], path) -> None:
    state = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
    missing = set(module.state_dict()) - set(state)
    if missing:
        raise BadInputError(f"training state lacks {prefix}/{sorted(missing)[0]}", path=path)
    module.load_state_dict(state, strict=True)


def save_state(out: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    with atomic_path(out / STATE_TENSORS) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    atomic_write_bytes(out / STATE_JSON, (json.dumps(meta, indent=1) + "\n").encode())


def load_state(out: Path) -> tuple[dict[str, torch.Tensor], dict]:
    try:
        meta = json.loads((out / STATE_JSON).read_text())
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e.msg})", path=out / STATE_JSON) from None
    try:
        tensors = load_file(str(out / STATE_TENSORS))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise BadInputError(f"training state is damaged or missing ({e})", path=out / STATE_TENSORS) from None
    return tensors, meta


def rng_tensor(g: torch.Generator) -> torch.Tensor:
    return g.get_state().clone()


def append_log(out: Path, record: dict) -> None:
    with open(out / "log.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def image_grid(images: np.ndarray, cols: int, gap: int = 2) -> np.ndarray:
    """Images (N, H, W, 3) uint8 -> one (rows H + gaps, cols W + gaps, 3) uint8 grid on white."""
    n, h, w, _ = images.shape
    rows = -(-n // cols)
    out = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), 255, np.uint8)
    for i in range(n):
        r, c = divmod(i, cols)
        out[r * (h + gap): r * (h + gap) + h, c * (w + gap): c * (w + gap) + w] = images[i]
    return out


def to_uint8(x: torch.Tensor) -> np.ndarray:
    """Images (N, 3, H, W) in [-1, 1] (encoded sRGB) -> (N, H, W, 3) uint8."""
    x = ((x.detach().float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return x.permute(0, 2, 3, 1).contiguous().numpy()


def to_model_range(images: np.ndarray) -> torch.Tensor:
    """uint8 sRGB (N, H, W, 3) -> float32 (N, 3, H, W) in [-1, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    return t / 127.5 - 1.0


def minutes_since(t0: float, now: float) -> float:
    return (now - t0) / 60.0


def ensure_dir(path: str | os.PathLike) -> Path:
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        from ..core.errors import WriteError

        raise WriteError(f"cannot create the folder ({e.strerror})", path=path) from None
    return path
