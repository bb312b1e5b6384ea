"""Shared pieces of the texture training loops: run folders, resumable state, sample grids.

A run folder holds

* ``config.json`` + ``weights.safetensors``: the model to sample from (written by
  :func:`facegen.io.checkpoint.save_checkpoint`; config last);
* ``train_state.safetensors`` + ``train_state.json``: everything else a resume needs (all
  networks, optimizer moments, the step, ADA's p, the data RNG), written by
  :mod:`facegen.io.trainstate` after the model, so a resumable state always has its weights;
* ``samples/step_<k>.png`` grids and ``log.jsonl`` (one JSON line per log interval).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from ..core.errors import BadInputError
from ..io.trainstate import STATE_JSON


def check_run_folder(out: Path, resume: bool) -> bool:
    """True when ``out`` holds a run to resume; refuse to start over an existing run."""
    has_state = (out / STATE_JSON).exists()
    if has_state and not resume:
        raise BadInputError("holds a training run already; pass --resume to continue it", path=out)
    return has_state and resume


def rng_tensor(g: torch.Generator) -> torch.Tensor:
    """A random generator's state, to store with the training state (``set_state`` restores it)."""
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
