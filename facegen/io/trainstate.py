"""What a training run needs to resume: ``train_state.safetensors`` beside ``train_state.json``.

The tensors (optimizer moments, networks, generator states) go into safetensors, everything
else into a JSON document; both are written atomically, tensors first, so a folder with a
``train_state.json`` has the tensors that belong to it. Nothing is pickled and loading never
unpickles.

An optimizer is stored under a name: tensor ``<name>/<parameter index>/<key>`` for each entry
of its per-parameter state (a 0-d value as shape (1,)) and ``{"param_groups": [...]}``, its
hyper-parameters without the parameters, which the caller puts into the JSON document (usually
under the same name). Shape runs written before this module stored their one optimizer as
``<parameter name>::<key>`` with the groups at the top of the document;
:func:`tensors_by_parameter_index` reads those.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from ..core.errors import BadInputError
from .atomic import atomic_path, atomic_write_bytes

STATE_TENSORS = "train_state.safetensors"
STATE_JSON = "train_state.json"


def save_train_state(folder: str | os.PathLike, tensors: dict[str, torch.Tensor], doc: dict) -> None:
    """Write ``tensors`` then ``doc`` (JSON, one-space indent) into ``folder``, each atomically."""
    folder = Path(folder)
    with atomic_path(folder / STATE_TENSORS) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    atomic_write_bytes(folder / STATE_JSON, (json.dumps(doc, indent=1) + "\n").encode())


def read_train_state(folder: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, doc) of a run folder; damaged JSON or tensors are a BadInputError naming the file."""
    folder = Path(folder)
    try:
        doc = json.loads((folder / STATE_JSON).read_text())
    except json.JSONDecodeError as e:
        raise BadInputError(f"not valid JSON ({e.msg})", path=folder / STATE_JSON) from None
    try:
        tensors = load_file(str(folder / STATE_TENSORS))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise BadInputError(f"training state is damaged or missing ({e})", path=folder / STATE_TENSORS) from None
    return tensors, doc


def optimizer_tensors(name: str, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer's state as named tensors and its JSON-able ``{"param_groups": [...]}``."""
    state = opt.state_dict()
    tensors = {}
    for idx, pstate in state["state"].items():
        for key, value in pstate.items():
            t = value if torch.is_tensor(value) else torch.tensor(value)
            tensors[f"{name}/{idx}/{key}"] = t.detach().cpu().reshape(-1) if t.dim() == 0 else t.detach().cpu()
    groups = [{k: v for k, v in g.items() if k != "params"} for g in state["param_groups"]]
    return tensors, {"param_groups": groups}


def load_optimizer(name: str, opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], desc: dict) -> None:
    """Restore ``opt`` from the tensors named ``<name>/...`` and its ``{"param_groups": [...]}``."""
    own = opt.state_dict()
    state: dict[str, Any] = {"state": {}, "param_groups": []}
    for group, saved in zip(own["param_groups"], desc["param_groups"]):
        state["param_groups"].append({**saved, "params": group["params"]})
    params = [p for g in opt.param_groups for p in g["params"]]
    for full, t in tensors.items():
        parts = full.split("/", 2)
        if len(parts) != 3 or parts[0] != name:
            continue  # another optimizer's, or a module's
        _, idx, key = parts
        entry = state["state"].setdefault(int(idx), {})
        if key == "step":
            t = t.reshape(())
        elif t.numel() == params[int(idx)].numel():
            t = t.reshape(params[int(idx)].shape)  # 0-d moments were stored as (1,)
        entry[key] = t
    opt.load_state_dict(state)


def tensors_by_parameter_index(name: str, tensors: dict[str, torch.Tensor],
                               parameter_names: list[str]) -> dict[str, torch.Tensor]:
    """The tensors of an old shape-run state, ``<parameter name>::<key>``, renamed
    ``<name>/<index>/<key>`` (index: the parameter's place in ``parameter_names``), for
    :func:`load_optimizer`. Tensors of parameters not in the list are left out, as before."""
    index = {n: i for i, n in enumerate(parameter_names)}
    out = {}
    for full, t in tensors.items():
        param, sep, key = full.partition("::")
        if sep and param in index:
            out[f"{name}/{index[param]}/{key}"] = t
    return out


def module_tensors(prefix: str, module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A module's state dict as tensors ``<prefix>/<state name>``."""
    return {f"{prefix}/{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def load_module(prefix: str, module: torch.nn.Module, tensors: dict[str, torch.Tensor], path) -> None:
    """Load the tensors ``<prefix>/...`` into ``module`` strictly; ``path`` names the file in errors."""
    state = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
    missing = set(module.state_dict()) - set(state)
    if missing:
        raise BadInputError(f"training state lacks {prefix}/{sorted(missing)[0]}", path=path)
    module.load_state_dict(state, strict=True)
