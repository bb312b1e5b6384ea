"""The studio's state: one face of a recipe, its edits in order, undo and redo.

Every number the page shows is computed the way `facegen edit` computes it for the saved
recipe (facegen.run.heads.make_item): the face's latent from ``item_latent``, its mesh from
``decode_one``, then ``facegen.shape.edit.edit`` with each edit's options, each edit from the
previous result, on one torch thread and one BLAS thread. So the saved recipe reproduces the
meshes the page showed to the last bit on the same machine, not only to round-off.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..core.blas import one_thread
from ..core.errors import BadInputError, FacegenError
from ..run.heads import Models, decode_one, item_latent
from ..run.recipe import BaseFace, EditStep, FaceRecipe, Recipe, parse_recipe
from ..shape.edit import edit
from ..shape.problem import EditOptions, Handle

if TYPE_CHECKING:
    from ..template import Template

# Displacements typed or dragged are kept to 1 um: the saved recipe then holds short numbers,
# and the page's edit is computed from exactly the numbers the recipe holds.
DISPLACEMENT_DECIMALS = 3


@contextlib.contextmanager
def item_threads() -> Iterator[None]:
    """One torch thread and one BLAS thread, as `facegen edit` runs each item (same bits)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with one_thread():
            yield
    finally:
        torch.set_num_threads(threads)


@dataclass(frozen=True)
class Applied:
    """One edit as applied: the recipe step and what it gave.

    z: (Z,) latent after it; verts: (V, 3) mm after it; moved: (V,) mm each vertex moved.
    """

    step: EditStep
    z: np.ndarray
    verts: np.ndarray
    moved: np.ndarray
    parts: tuple[str, ...]
    delta_in: float
    delta_out: float
    residual: float
    seconds: float


@dataclass(frozen=True)
class Document:
    """What Save writes: the recipe and which of its faces the studio edits (its edits are the
    session's, not the recipe's)."""

    recipe: Recipe
    index: int


class Session:
    """The face being edited. Thread-safe: the server's request threads share one session and
    the lock serializes every change (an edit runs while the lock is held)."""

    def __init__(self, models: Models, document: Document, model_name: str | None = None, *,
                 model_override: bool = False):
        self.models = models
        self.model_name = model_name  # what a saved recipe's 'model' says (None: the default model)
        self.model_override = model_override  # --model given: a recipe's own 'model' is ignored, as in `facegen edit`
        self.lock = threading.RLock()
        self.version = 0  # bumped by every change, so a page can tell that another tab changed it
        self.saved_to: Path | None = None
        self._open(document)

    @property
    def template(self):
        return self.models.template

    @property
    def face(self) -> FaceRecipe:
        return self.document.recipe.faces[self.document.index]

    def _open(self, document: Document) -> None:
        """Load the document's face and replay its edits (all or nothing: a failing edit leaves
        the previous face open)."""
        recipe = document.recipe
        face = recipe.faces[document.index]
        with item_threads():
            z, error = item_latent(self.models, recipe, document.index)
            verts = decode_one(self.models, z)
            applied: list[Applied] = []
            for step in face.edits:
                applied.append(self._compute(applied[-1].z if applied else z,
                                             applied[-1].verts if applied else verts, step))
        bare = replace(face, edits=())  # the face's edits live in self.applied from here on
        faces = tuple(bare if i == document.index else f for i, f in enumerate(recipe.faces))
        self.document = Document(replace(recipe, faces=faces), document.index)
        self.base_z, self.base_verts, self.encoding_error = z, verts, error
        self.applied = applied
        self.undone: list[Applied] = []
        self.version += 1

    def _compute(self, z: np.ndarray, verts: np.ndarray, step: EditStep) -> Applied:
        # The call of facegen.run.heads.make_item's loop over a face's edits: should that loop
        # change (pinning earlier handles, say), this changes with it. tests/test_studio.py
        # compares the two on a chain of two edits.
        start = time.perf_counter()
        result = edit(self.models.shape, self.template, z, list(step.handles), step.options)
        moved = np.linalg.norm(result.verts - verts, axis=1)
        return Applied(step, result.z, result.verts, moved, result.parts, result.delta_in, result.delta_out,
                       result.residual, time.perf_counter() - start)

    # --- what the page reads ------------------------------------------------------------------

    @property
    def verts(self) -> np.ndarray:
        """(V, 3) mm: the face after the edits applied so far."""
        return self.applied[-1].verts if self.applied else self.base_verts

    @property
    def z(self) -> np.ndarray:
        return self.applied[-1].z if self.applied else self.base_z

    @property
    def moved(self) -> np.ndarray:
        """(V,) mm each vertex moved in the latest edit (zeros before the first)."""
        return self.applied[-1].moved if self.applied else np.zeros(self.template.n_verts)

    def steps(self) -> tuple[EditStep, ...]:
        return tuple(a.step for a in self.applied)

    # --- changes --------------------------------------------------------------------------------

    def apply(self, handles: list[Handle], name: str | None = None, options: EditOptions | None = None) -> Applied:
        """Apply one edit to the current face (the redo list is dropped, as in any editor). Its
        options default to the recipe's top-level ones, as `facegen edit` reads an edit without its
        own (so Save writes none for it); without those, the interactive solver `local`."""
        with self.lock:
            name = name or f"edit {len(self.applied) + 1}"
            step = EditStep(name, tuple(handles), options or self.document.recipe.options)
            with item_threads():
                applied = self._compute(self.z, self.verts, step)
            self.applied.append(applied)
            self.undone.clear()
            self.version += 1
            return applied

    def undo(self) -> None:
        with self.lock:
            if not self.applied:
                raise BadInputError("nothing to undo", key="undo")
            self.undone.append(self.applied.pop())
            self.version += 1

    def redo(self) -> None:
        with self.lock:
            if not self.undone:
                raise BadInputError("nothing to redo", key="redo")
            self.applied.append(self.undone.pop())
            self.version += 1

    def open(self, document: Document, models: Models | None = None, model_name: str | None = None) -> None:
        """Open another face (a recipe's, or a new base) and replay its edits; with ``models`` (a
        recipe's own model, ``model_name`` as the recipe names it), on them. All or nothing: a failed
        replay leaves the previous face and models."""
        with self.lock:
            before = self.models, self.model_name
            if models is not None:
                self.models, self.model_name = models, model_name
            try:
                self._open(document)
            except BaseException:
                self.models, self.model_name = before
                raise
            self.saved_to = None

    def document_now(self) -> Recipe:
        """The recipe Save writes: the document with this face's edits the applied ones."""
        recipe, index = self.document.recipe, self.document.index
        face = replace(recipe.faces[index], edits=self.steps())
        return replace(recipe, faces=tuple(face if i == index else f for i, f in enumerate(recipe.faces)))


def base_face(template: Template, spec) -> BaseFace:
    """A base from {seed, index} / {obj: PATH} / {dataset: PATH, index}, checked as a recipe's
    'base' is (one parser, one set of messages), through a one-face recipe in a temporary folder.
    Relative paths are taken from the current folder."""
    if not isinstance(spec, dict):
        raise BadInputError("expected {seed, index}, {obj} or {dataset, index}", key="base")
    spec = dict(spec)
    for k in ("obj", "dataset"):
        if isinstance(spec.get(k), str):
            spec[k] = str(Path(spec[k]).expanduser().absolute())
    with tempfile.TemporaryDirectory(prefix="facegen-studio-") as tmp:
        p = Path(tmp) / "base.yaml"
        p.write_text(f"version: 1\nfaces:\n  - name: face\n    base: {json.dumps(spec)}\n")
        try:
            recipe = parse_recipe(p, template)
        except FacegenError as e:
            key = (e.key or "").replace("faces[0].", "", 1) or "base"
            raise type(e)(e.detail, key=key) from None
    return recipe.faces[0].base


def face_name(base: BaseFace) -> str:
    """A face name (a recipe name: letters, digits, . _ -) that says where the face comes from."""
    if base.kind == "seed":
        return f"seed-{base.seed}-{base.index}" if base.index else f"seed-{base.seed}"
    stem = Path(str(base.path)).name if base.kind == "dataset" else Path(str(base.path)).stem
    name = "".join(c if c.isalnum() and c.isascii() or c in "._-" else "-" for c in stem)[:60].strip(".")
    name = name if name[:1].isalnum() else f"face-{name}".rstrip("-.")
    return f"{name}-{base.index}" if base.kind == "dataset" else name


def new_document(base: BaseFace, name: str | None = None, *, model: str | None = None) -> Document:
    """A one-face recipe around ``base``, for a studio started without a recipe."""
    name = name or face_name(base)
    return Document(Recipe(None, model, Path("out") / name, (FaceRecipe(name, base),)), 0)


def face_index(recipe: Recipe, name: str | None) -> int:
    """The index of the face named ``name`` (default: the first listed face)."""
    if not recipe.faces:
        raise BadInputError("the recipe lists no faces to edit (only random heads); add one under 'faces'",
                            path=recipe.file, key="faces")
    if name is None:
        return 0
    for i, f in enumerate(recipe.faces):
        if f.name == name:
            return i
    raise BadInputError(f"no face named '{name}'; the recipe lists {', '.join(f.name for f in recipe.faces)}",
                        path=recipe.file, key="faces")
