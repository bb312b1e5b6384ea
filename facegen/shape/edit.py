"""Vertex-drag editing by local latent optimization (thesis section 2.7, eq. 2.7).

An edit is a set of handles: a vertex (index or landmark name) with a displacement in mm or an
absolute target, optionally mirrored. Only the sub-latents of the parts the handles lie in are
optimized, on (eq. 2.7)

    l_E = mean_handles ||v'_h - c_h||_2 + w_reg * mean_{other vertices, xyz} |F(z') - F(z)|

where F(z) is the face before the edit. Options give the thesis's ablations: global
optimization (every sub-latent) and no regularization.

The default solver, ``local``, is Levenberg-Marquardt on the decoder restricted to what the
free sub-latent can change (facegen.shape.localedit), with the L1 term weighted by part
(fastedit.INSIDE_WEIGHT / OUTSIDE_WEIGHT): an edit in about 20 ms on the CPU, at a lower eq. 2.7
loss than the thesis's 50 Adam iterations and with less movement outside the part
(docs/editing.md). ``adam`` is the thesis's optimizer on the frozen fast decoder
(facegen.shape.fastedit), the reference of quality; ``solver="reference"`` is the
straightforward autograd loop that ``adam`` reproduces.

Pins (``edit(..., pins=...)``; ``edit_sequence`` pins each earlier edit's handles) are vertices
held where they are: extra handles whose targets are their current positions, with their own
mean in the handle term, which do not free any sub-latent.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
import torch

from .fastedit import FastEditor
from .problem import (
    EditOptions,
    EditResult,
    Handle,
    edit_result,
    edited_parts,
    free_mask,
    handle_weights,
    resolve_handles,
)

if TYPE_CHECKING:
    from ..template import Template


def fast_editor(model):
    """The model's FastEditor (facegen.shape.fastedit), built on first use and kept on the model."""
    editor = getattr(model, "_fast_editor", None)
    if editor is None:
        editor = FastEditor(model)
        model._fast_editor = editor
    return editor


def edit(model, template: Template, z: np.ndarray, handles: list[Handle], options: EditOptions = EditOptions(),
         pins=None) -> EditResult:
    """Apply one edit to the face with latent ``z`` (Z,). See the module docstring.

    solver "local" (default), "adam" and "lm" run on the frozen fast decoder
    (facegen.shape.fastedit); "reference" is the straightforward autograd loop below, which
    "adam" reproduces. pins: vertex indices held in place (see the module docstring).
    """
    if options.solver != "reference":
        return fast_editor(model).edit(template, z, handles, options, pins=pins)
    start = time.perf_counter()
    z0 = torch.as_tensor(np.asarray(z, dtype=np.float32)).reshape(1, -1)
    with torch.no_grad():
        face0 = model.decode(z0)[0]
    vertices, targets = resolve_handles(template, handles, face0.numpy().astype(np.float64))
    parts = edited_parts(template, vertices)
    free_t = torch.as_tensor(free_mask(model, template, parts, options.scope))
    handle_idx, handle_targets, weights = handle_weights(vertices, targets, pins, face0.numpy())
    param = z0[:, free_t].clone().requires_grad_(True)
    fixed = z0.clone()
    opt = torch.optim.Adam([param], lr=options.lr)
    hv = torch.as_tensor(handle_idx)
    tgt = torch.as_tensor(handle_targets, dtype=torch.float32)
    hw = None if weights is None else torch.as_tensor(weights, dtype=torch.float32)
    others = torch.ones(model.n_verts, dtype=torch.bool)
    others[hv] = False
    losses = []

    def assemble(p):
        full = fixed.clone()
        full[:, free_t] = p
        return full

    for _ in range(options.iterations):
        face = model.decode(assemble(param))[0]
        dist = (face[hv] - tgt).norm(dim=1)
        loss = dist.mean() if hw is None else (dist * hw).sum()
        if options.regularize:
            loss = loss + options.w_reg * (face[others] - face0[others]).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    with torch.no_grad():
        z_new = assemble(param.detach())
        face = model.decode(z_new)[0].numpy()
    return edit_result(template, z_new[0].numpy(), face0.numpy(), face, parts, vertices, targets,
                       options.iterations, time.perf_counter() - start, losses, pins=handle_idx[len(vertices):])


def edit_sequence(model, template: Template, z: np.ndarray, edits: list[list[Handle]],
                  options: EditOptions = EditOptions(), keep_handles: bool = True) -> list[EditResult]:
    """Apply edits in turn, each starting from the previous result (section 2.7).

    keep_handles: pin the vertices dragged by the earlier edits where they are, so a later edit
    (of a neighbouring part, or the same one) does not undo them; False: each edit alone.
    With the ``local`` solver each edit after the first starts from the previous result's
    activations (no full decoder pass), so a chained edit costs what a single one does.
    """
    results: list[EditResult] = []
    earlier: list[int] = []
    for handles in edits:
        result = edit(model, template, z, handles, options, pins=earlier if keep_handles and earlier else None)
        results.append(result)
        earlier = sorted(set(earlier) | set(int(v) for v in result.vertices))
        z = result.z
    return results
