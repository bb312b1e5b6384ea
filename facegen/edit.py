"""Vertex-drag editing by local latent optimization (thesis section 2.7, eq. 2.7).

An edit is a set of handles: a vertex (index or landmark name) with a displacement in mm or an
absolute target, optionally mirrored. Only the sub-latents of the parts the handles lie in are
optimized, with Adam, on

    l_E = mean_handles ||v'_h - c_h||_2 + w_reg * mean_{other vertices, xyz} |F(z') - F(z)|

where F(z) is the face before the edit. Options give the thesis's ablations: global
optimization (every sub-latent) and no regularization.

The default solver runs on the frozen fast decoder of facegen.fastedit; ``solver="reference"``
is the straightforward autograd loop it reproduces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from .errors import BadInputError

REFLECT = np.array([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Handle:
    """One dragged vertex. Exactly one of ``displacement`` / ``target`` (mm, template axes)."""

    vertex: int | str
    displacement: tuple[float, float, float] | None = None
    target: tuple[float, float, float] | None = None
    symmetric: bool = False

    def __post_init__(self):
        if (self.displacement is None) == (self.target is None):
            raise BadInputError("a handle needs exactly one of 'displacement' or 'target'", key="handle")
        for name in ("displacement", "target"):
            value = getattr(self, name)
            if value is not None:
                arr = np.asarray(value, dtype=np.float64)
                if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                    raise BadInputError("expected three finite numbers (x, y, z in mm)", key=name)


@dataclass(frozen=True)
class EditOptions:
    SOLVERS: ClassVar[tuple[str, ...]] = ("adam", "lm", "reference")

    iterations: int = 50
    lr: float = 0.1
    w_reg: float = 3.0
    scope: str = "part"  # "part": only the handles' parts' sub-latents (the method); "global": all of z
    regularize: bool = True
    solver: str = "adam"  # the thesis's Adam (fast path); "lm": Levenberg-Marquardt; "reference": plain autograd

    def __post_init__(self):
        if self.solver not in self.SOLVERS:
            raise BadInputError(f"'{self.solver}', expected one of {', '.join(self.SOLVERS)}", key="solver")
        if self.scope not in ("part", "global"):
            raise BadInputError(f"'{self.scope}', expected 'part' or 'global'", key="scope")
        if self.iterations < 0:
            raise BadInputError("must be >= 0", key="iterations")
        if not self.lr > 0:
            raise BadInputError("must be > 0", key="lr")


@dataclass(frozen=True)
class EditResult:
    """z: (Z,) latent after the edit; verts: (V, 3) mm; metrics in mm (section 3.3)."""

    z: np.ndarray
    verts: np.ndarray
    parts: tuple[str, ...]
    vertices: np.ndarray  # (H,) handle vertex indices, mirrors included
    targets: np.ndarray  # (H, 3) mm
    delta_in: float  # mean displacement inside the edited part(s)
    delta_out: float  # mean displacement outside them
    residual: float  # mean distance of the handles to their targets after the edit
    iterations: int
    seconds: float
    losses: list[float] = field(default_factory=list)


def resolve_handles(template, handles: list[Handle], verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Handle vertices (H,) and targets (H, 3) mm on the face ``verts`` (V, 3), mirrors added."""
    if not handles:
        raise BadInputError("an edit needs at least one handle", key="handles")
    index, target = [], []
    for h in handles:
        v = template.vertex(h.vertex)
        goal = verts[v] + np.asarray(h.displacement) if h.displacement is not None else np.asarray(h.target, float)
        index.append(v)
        target.append(goal)
        if h.symmetric:
            if template.mirror is None:
                raise BadInputError("the template has no mirror map", key="symmetric")
            m = int(template.mirror[v])
            if m != v:
                index.append(m)
                if h.displacement is not None:
                    target.append(verts[m] + np.asarray(h.displacement) * REFLECT)
                else:
                    target.append(np.asarray(h.target, float) * REFLECT)
    index = np.asarray(index)
    if len(set(index.tolist())) != len(index):
        raise BadInputError("two handles (or a handle and its mirror) pull the same vertex", key="handles")
    return index, np.asarray(target)


def edited_parts(template, vertices: np.ndarray) -> tuple[str, ...]:
    """The parts the handle vertices lie in, in latent order."""
    ids = sorted(set(template.part_ids[vertices].tolist()))
    return tuple(template.parts.names[i] for i in ids)


def free_mask(model, template, parts: tuple[str, ...], scope: str) -> np.ndarray:
    """(Z,) bool: the latent dimensions an edit may move (its parts' sub-latents, or all)."""
    size = model.config.latent_size
    if scope == "global":
        return np.ones(size, bool)
    free = np.zeros(size, bool)
    for name in parts:
        free[model.config.part_slices()[template.parts.index(name)]] = True
    return free


def edit_metrics(template, face0, face, parts, vertices, targets) -> tuple[float, float, float]:
    """Section 3.3: (delta_in, delta_out, residual) in mm for an edit of ``parts``."""
    moved = np.linalg.norm(np.asarray(face, np.float64) - np.asarray(face0, np.float64), axis=1)
    inside = np.isin(template.part_ids, [template.parts.index(p) for p in parts])
    delta_out = float(moved[~inside].mean()) if (~inside).any() else 0.0
    residual = float(np.linalg.norm(np.asarray(face, np.float64)[vertices] - targets, axis=1).mean())
    return float(moved[inside].mean()), delta_out, residual


def edit_result(template, z_new, face0, face, parts, vertices, targets, iterations, seconds, losses) -> EditResult:
    """Package an edit with the section 3.3 metrics (mm)."""
    face = np.asarray(face, np.float64)
    delta_in, delta_out, residual = edit_metrics(template, face0, face, parts, vertices, targets)
    return EditResult(
        z=np.asarray(z_new, np.float32).reshape(-1),
        verts=face,
        parts=parts,
        vertices=vertices,
        targets=targets,
        delta_in=delta_in,
        delta_out=delta_out,
        residual=residual,
        iterations=iterations,
        seconds=seconds,
        losses=losses,
    )


def fast_editor(model):
    """The model's FastEditor (facegen.fastedit), built on first use and kept on the model."""
    editor = getattr(model, "_fast_editor", None)
    if editor is None:
        from .fastedit import FastEditor

        editor = FastEditor(model)
        model._fast_editor = editor
    return editor


def edit(model, template, z: np.ndarray, handles: list[Handle], options: EditOptions = EditOptions()) -> EditResult:
    """Apply one edit to the face with latent ``z`` (Z,). See the module docstring.

    solver "adam" (default) and "lm" run on the frozen fast decoder (facegen.fastedit);
    "reference" is the straightforward autograd loop below, which "adam" reproduces.
    """
    if options.solver != "reference":
        return fast_editor(model).edit(template, z, handles, options)
    start = time.perf_counter()
    z0 = torch.as_tensor(np.asarray(z, dtype=np.float32)).reshape(1, -1)
    with torch.no_grad():
        face0 = model.decode(z0)[0]
    vertices, targets = resolve_handles(template, handles, face0.numpy().astype(np.float64))
    parts = edited_parts(template, vertices)
    free_t = torch.as_tensor(free_mask(model, template, parts, options.scope))
    param = z0[:, free_t].clone().requires_grad_(True)
    fixed = z0.clone()
    opt = torch.optim.Adam([param], lr=options.lr)
    hv = torch.as_tensor(vertices)
    tgt = torch.as_tensor(targets, dtype=torch.float32)
    others = torch.ones(model.n_verts, dtype=torch.bool)
    others[hv] = False
    losses = []

    def assemble(p):
        full = fixed.clone()
        full[:, free_t] = p
        return full

    for _ in range(options.iterations):
        face = model.decode(assemble(param))[0]
        loss = (face[hv] - tgt).norm(dim=1).mean()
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
                       options.iterations, time.perf_counter() - start, losses)


def edit_sequence(model, template, z: np.ndarray, edits: list[list[Handle]],
                  options: EditOptions = EditOptions()) -> list[EditResult]:
    """Apply edits in turn, each starting from the previous result (section 2.7)."""
    results = []
    for handles in edits:
        result = edit(model, template, z, handles, options)
        results.append(result)
        z = result.z
    return results
