"""The edit problem of thesis section 2.7, eq. 2.7, shared by every solver.

An edit is a set of handles: a vertex (index or landmark name) with a displacement in mm or an
absolute target, optionally mirrored. The handles resolve to vertices and targets on the face
before the edit; only the sub-latents of the parts they lie in are free (``scope="part"``), or
every sub-latent (``scope="global"``, the thesis's ablation); the result reports delta_in,
delta_out and the handle residual. The solvers are in facegen.shape.fastedit (the frozen fast
decoder; ``local`` in facegen.shape.localedit) and facegen.shape.edit (the plain autograd
reference). Pins (``handle_weights``) are vertices held in place, with their own mean in the
handle term.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from ..core.errors import BadInputError

if TYPE_CHECKING:
    from ..template import Template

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
    SOLVERS: ClassVar[tuple[str, ...]] = ("adam", "lm", "local", "reference")

    iterations: int = 50
    lr: float = 0.1
    w_reg: float = 3.0
    scope: str = "part"  # "part": only the handles' parts' sub-latents (the method); "global": all of z
    regularize: bool = True
    # "local" (default): LM on the decoder restricted to the free sub-latent's support, the L1 term
    # weighted by part (facegen.shape.localedit, docs/editing.md); "adam": the thesis's Adam (the
    # reference of quality, fast path); "lm": Levenberg-Marquardt; "reference": plain autograd Adam
    solver: str = "local"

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
    pinned: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (P,) vertices held in place
    pin_drift: float = 0.0  # mean distance (mm) the pinned vertices moved


def resolve_handles(template: Template, handles: list[Handle], verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
            if m == v:  # docs/editing.md: a handle and its own mirror are two handles on one vertex
                raise BadInputError(f"vertex {v} lies on the mid-plane: it is its own mirror, so the pair would "
                                    "pull it twice; drop 'symmetric'", key="symmetric")
            index.append(m)
            if h.displacement is not None:
                target.append(verts[m] + np.asarray(h.displacement) * REFLECT)
            else:
                target.append(np.asarray(h.target, float) * REFLECT)
    if len(set(index)) != len(index):
        raise BadInputError("two handles (or a handle and its mirror) pull the same vertex", key="handles")
    return np.asarray(index), np.asarray(target)


def handle_weights(vertices: np.ndarray, targets: np.ndarray, pins, face0: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Handles and pins as one set of pulled vertices: (indices, targets (mm), weights or None).

    pins: vertices to hold where they are on ``face0`` (V, 3) (earlier edits' handles in a
    chain); those that are handles of this edit are dropped. Without pins the weights are None
    (eq. 2.7's mean over the handles); with them the handles keep that mean (1 / H each) and the
    pins get their own (1 / P each), so pinning does not weaken the drag.
    """
    if pins is None or len(pins) == 0:
        return vertices, targets, None
    pins = np.unique(np.asarray(pins, dtype=np.int64).reshape(-1))
    if pins.min() < 0 or pins.max() >= len(face0):
        raise BadInputError(f"pinned vertices must be in 0..{len(face0) - 1}", key="pins")
    pins = pins[~np.isin(pins, vertices)]
    if len(pins) == 0:
        return vertices, targets, None
    idx = np.concatenate([np.asarray(vertices, np.int64), pins])
    tgt = np.concatenate([np.asarray(targets, np.float64), np.asarray(face0, np.float64)[pins]])
    w = np.concatenate([np.full(len(vertices), 1.0 / len(vertices)), np.full(len(pins), 1.0 / len(pins))])
    return idx, tgt, w


def edited_parts(template: Template, vertices: np.ndarray) -> tuple[str, ...]:
    """The parts the handle vertices lie in, in latent order."""
    ids = sorted(set(template.part_ids[vertices].tolist()))
    return tuple(template.parts.names[i] for i in ids)


def free_mask(model, template: Template, parts: tuple[str, ...], scope: str) -> np.ndarray:
    """(Z,) bool: the latent dimensions an edit may move (its parts' sub-latents, or all)."""
    size = model.config.latent_size
    if scope == "global":
        return np.ones(size, bool)
    free = np.zeros(size, bool)
    for name in parts:
        free[model.config.part_slices()[template.parts.index(name)]] = True
    return free


def edit_metrics(template: Template, face0, face, parts, vertices, targets) -> tuple[float, float, float]:
    """Section 3.3: (delta_in, delta_out, residual) in mm for an edit of ``parts``."""
    moved = np.linalg.norm(np.asarray(face, np.float64) - np.asarray(face0, np.float64), axis=1)
    inside = np.isin(template.part_ids, [template.parts.index(p) for p in parts])
    delta_out = float(moved[~inside].mean()) if (~inside).any() else 0.0
    residual = float(np.linalg.norm(np.asarray(face, np.float64)[vertices] - targets, axis=1).mean())
    return float(moved[inside].mean()), delta_out, residual


def edit_result(template: Template, z_new, face0, face, parts, vertices, targets, iterations, seconds, losses,
                pins=None) -> EditResult:
    """Package an edit with the section 3.3 metrics (mm); pins: the vertices held in place."""
    face = np.asarray(face, np.float64)
    delta_in, delta_out, residual = edit_metrics(template, face0, face, parts, vertices, targets)
    pinned = np.zeros(0, np.int64) if pins is None else np.asarray(pins, np.int64)
    drift = float(np.linalg.norm(face[pinned] - np.asarray(face0, np.float64)[pinned], axis=1).mean()) if len(pinned) else 0.0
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
        pinned=pinned,
        pin_drift=drift,
    )
