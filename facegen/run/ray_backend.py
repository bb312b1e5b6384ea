"""The optional Ray backend (`pip install facegen[ray]`, `--backend ray`).

The same per-item function as local runs (facegen.run.worker.run_item) as Ray tasks; every worker
loads the models once. The output folder must be on a file system all nodes share. Without a
running cluster (``RAY_ADDRESS`` unset) Ray starts a local one with ``jobs`` CPUs.
"""

from __future__ import annotations

import os

from ..core.errors import MissingInputError
from .worker import run_item


def run_ray(recipe, todo, out, pictures, src, model_name, jobs, record, stage=None) -> None:
    try:
        import ray
    except ImportError:
        raise MissingInputError("the Ray backend needs Ray: pip install 'facegen[ray]'", key="--backend") from None
    started = not ray.is_initialized()
    if started:
        if os.environ.get("RAY_ADDRESS"):
            ray.init(log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, jobs), include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_ray_item)
        recipe_ref = ray.put(recipe)
        pending = [task.remote(recipe_ref, i, str(out), pictures, src, model_name, None if stage is None else str(stage))
                   for i in todo]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            record(ray.get(ready[0]))
    finally:
        if started:
            ray.shutdown()


def _ray_item(recipe, index, out, pictures, src, model_name, stage=None):
    from pathlib import Path

    import torch

    torch.set_num_threads(1)
    return run_item(recipe, index, Path(out), pictures, src, model_name, None if stage is None else Path(stage))
