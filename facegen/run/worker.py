"""One item of a run, in whichever process computes it (the run's own, a pool worker, a Ray
task): the models are loaded once per process, the item is computed in ``.staging/`` and
renamed into place, and a log row says how it went."""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import time
import traceback
from pathlib import Path

from ..core.errors import FacegenError, WriteError
from ..io.atomic import move_into_place
from .names import STAGING_DIR
from .recipe import Recipe, item_id, item_spec, spec_hash

_WORKER: dict = {}


def _worker_models(recipe: Recipe, src, model_name):
    if "models" not in _WORKER:
        from .heads import load_models  # torch and the models only where items are made

        _WORKER["models"] = load_models(recipe, src, model_name)
        _WORKER["named"] = {}
    return _WORKER["models"], _WORKER["named"]


def use_models(models) -> None:
    """Run this process's items on ``models`` (already loaded by the run itself)."""
    _WORKER["models"], _WORKER["named"] = models, {}


def init_worker(recipe, src, model_name):
    import torch

    torch.set_num_threads(1)
    _worker_models(recipe, src, model_name)


def run_item(recipe: Recipe, index: int, out: Path, pictures: bool, src=None, model_name=None,
             stage_root: Path | None = None) -> dict:
    """Compute item ``index`` into a staging folder (under ``stage_root``, default
    ``out/.staging``) and move it to ``out/<id>``.

    Returns a log row: status "ok" with the manifest line, or "failed" with the error. A full
    or unwritable disk gives a failed row marked ``fatal`` (it would fail every item): the run
    logs it and stops.
    """
    from .heads import make_item

    models, named = _worker_models(recipe, src, model_name)
    aid = item_id(recipe, index)
    start = time.perf_counter()
    stage_root = Path(stage_root) if stage_root is not None else out / STAGING_DIR
    try:
        stage_root.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f"{aid}.", dir=stage_root))
    except OSError as e:
        return _failed(index, aid, WriteError(f"cannot write here ({e.strerror})", path=stage_root), start)
    try:
        result = make_item(models, recipe, index, stage, pictures=pictures, named=named)
        move_into_place(stage, out / aid, stage_root / f"{aid}.old.{os.getpid()}")
    except OSError as e:
        shutil.rmtree(stage, ignore_errors=True)
        if e.errno in FATAL_ERRNOS:
            return _failed(index, aid, WriteError(f"cannot write ({e.strerror})", path=out / aid), start)
        return _failed(index, aid, e, start)
    except Exception as e:  # one bad item must not stop a crowd of thousands (a WriteError does, above)
        shutil.rmtree(stage, ignore_errors=True)
        return _failed(index, aid, e, start)
    entry = {"index": index, "id": aid, "recipe": spec_hash(item_spec(recipe, index)), "models": models.hashes,
             "files": result["files"], "metrics": result["metrics"]}
    return {"status": "ok", "index": index, "id": aid, "entry": entry, "seconds": result["seconds"],
            "wall_seconds": time.perf_counter() - start}


# Errors of the disk, not of the item: every later item would fail the same way.
FATAL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES)


def _failed(index, aid, e, start) -> dict:
    message = str(e) if isinstance(e, FacegenError) else f"{type(e).__name__}: {e}"
    row = {"status": "failed", "index": index, "id": aid, "error": message,
           "traceback": traceback.format_exc(limit=4), "wall_seconds": time.perf_counter() - start}
    if isinstance(e, WriteError):
        row["fatal"] = True
    return row
