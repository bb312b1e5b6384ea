"""Ship a training run as a model folder: weights without the optimizer state, optionally
float16, with the sampling prior fitted to the run's training faces (docs/shape-model.md)."""

from __future__ import annotations

import numpy as np
import torch

from ..core.errors import BadInputError
from ..data import load_dataset
from ..io.checkpoint import export_model, read_config
from .load import load_shape_model
from .partvae import fit_prior


def export_shape_model(run, out, *, half: bool = True, prior: bool = True, data=None, src=None) -> dict | None:
    """Copy training run ``run`` to model folder ``out``.

    With ``prior`` the latent is first standardized and the full-Gaussian prior fitted on the
    training split of ``data`` (default: the dataset the run recorded; BadInputError keyed
    ``--data`` when it recorded none). Returns the prior's record as stored in config.json
    (``faces`` is the number of training faces it was fitted on), or None without ``prior``.
    """
    if not prior:
        export_model(run, out, half=half)
        return None
    data = data or read_config(run).get("data", {}).get("path")
    if not data:
        raise BadInputError("the run records no dataset; pass --data", key="--data")
    dataset = load_dataset(data)
    template = dataset.template(src)
    model = load_shape_model(run, template)
    train_idx, _ = dataset.split(model.training_val_fraction)
    stats = fit_prior(model, torch.from_numpy(np.array(dataset.vertices[train_idx], np.float32)))
    record = {"data": str(data), "faces": stats["faces"], "method": "standardized latent, full Gaussian",
              "mean_abs_correlation": stats["mean_abs_correlation"],
              "max_abs_correlation": stats["max_abs_correlation"]}
    export_model(run, out, half=half, state=model.state_dict(), extra={"prior": record})
    return record
