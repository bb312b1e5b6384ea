"""Where models live, and which are installed.

A model is a folder with ``config.json`` and ``weights.safetensors`` (models/README.md). Folders
are searched in ``$FACEGEN_MODELS`` (colon-separated), then ``./models``, then the ``models/``
folder shipped beside the facegen package.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import BadInputError, MissingInputError
from .checkpoint import read_config, read_weights

SHIPPED = Path(__file__).resolve().parents[2] / "models"


def model_dirs() -> list[Path]:
    dirs = [Path(p) for p in os.environ.get("FACEGEN_MODELS", "").split(os.pathsep) if p]
    dirs += [Path.cwd() / "models", SHIPPED]
    seen, out = set(), []
    for d in dirs:
        r = d.resolve()
        if r not in seen:
            seen.add(r)
            out.append(r)
    return out


@dataclass(frozen=True)
class InstalledModel:
    name: str
    path: Path
    kind: str
    template_hash: str | None
    metrics: dict


def installed_models() -> list[InstalledModel]:
    """Every model folder found, first occurrence of each name."""
    found: dict[str, InstalledModel] = {}
    for d in model_dirs():
        if not d.is_dir():
            continue
        for cfg in sorted(d.glob("*/config.json")):
            name = cfg.parent.name
            if name in found:
                continue
            try:
                meta = json.loads(cfg.read_text())
            except (OSError, json.JSONDecodeError):
                meta = {"kind": "unreadable config.json"}
            found[name] = InstalledModel(
                name=name,
                path=cfg.parent,
                kind=str(meta.get("kind", "?")),
                template_hash=meta.get("template", {}).get("hash") if isinstance(meta.get("template"), dict) else None,
                metrics=meta.get("metrics", {}) if isinstance(meta.get("metrics"), dict) else {},
            )
    return list(found.values())


def resolve_model(name_or_path: str | os.PathLike | None, default: str) -> Path:
    """A model folder from a path, or a name (``default`` when None) searched in the model folders."""
    try:
        if name_or_path is not None and (Path(name_or_path) / "config.json").exists():
            return Path(name_or_path)
        name = str(name_or_path or default)
        if name_or_path is not None and (os.sep in name or Path(name).exists()):
            raise MissingInputError("not a model folder (no config.json)", path=name)
        for folder in model_dirs():
            if (folder / name / "config.json").exists():
                return folder / name
    except OSError as e:  # a name too long for a file name, a folder we may not read
        raise BadInputError(f"cannot be a model folder or name ({e.strerror})", path=str(name_or_path)[:80],
                            key="model") from None
    raise MissingInputError(f"model '{name}' not found in {', '.join(str(d) for d in model_dirs())}")


def read_model(folder: str | os.PathLike, kind: str) -> tuple[Path, dict, dict]:
    """A model folder's config and tensors, refusing one of another ``kind`` (nothing unpickled)."""
    folder = Path(folder)
    config = read_config(folder)
    if config.get("kind") != kind:
        raise BadInputError(f"is a '{config.get('kind')}' model, expected '{kind}'", path=folder / "config.json",
                            key="kind")
    return folder, config, read_weights(folder)
