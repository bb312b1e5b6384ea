"""The ICT-FaceKit's 53 expression shapes as ARKit-named deltas, in mm: skin only (expression_deltas)
or the whole head (head_expression_deltas, see the end of this module).

The kit's model is linear: shape = neutral + sum_i w_i (identity_i - neutral)
+ sum_j e_j (expression_j - neutral). The expression offsets do not depend on the identity
weights, so ``expression_j - neutral`` added to ANY face on the template's topology is that
face making expression j: these deltas are the transferred expression, ready to be glTF morph
targets (facegen.assets.writer.glb_bytes).

The 53 shapes are the kit's fitting expressions (``vertex_indices.json`` "expressions"); the
kit's extra files (cheekRaiser_L/R, PupilDilate_L/R) are not among them. The kit names them the
ARKit way with ``_L`` / ``_R`` for Left / Right; ``_L`` moves the subject's left side (+x,
measured). Reading the 53 OBJs takes about a second, so the result is cached per kit folder.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from ..core.errors import MissingInputError
from ..io import kit
from ..io.obj import read_obj_vertices


def arkit_name(kit_name: str) -> str:
    """'eyeBlink_L' -> 'eyeBlinkLeft', 'jawOpen' -> 'jawOpen'.

    ARKit has one browInnerUp and one cheekPuff; the kit splits each into a left and a right
    half, named browInnerUpLeft/Right and cheekPuffLeft/Right here (ARKit's own shape is their
    sum). ARKit's tongueOut has no counterpart in the kit.
    """
    if kit_name.endswith("_L"):
        return kit_name[:-2] + "Left"
    if kit_name.endswith("_R"):
        return kit_name[:-2] + "Right"
    return kit_name


def expression_deltas(src: str | os.PathLike | None = None) -> list[tuple[str, np.ndarray]]:
    """[(ARKit name, delta (11248, 3) float32 mm)] for the kit's 53 expressions, in the kit's order.

    delta = expression shape - the kit's neutral, on the skin vertices 0-11247 (the template's
    vertices). ``src`` finds the kit as facegen.io.kit.find_kit does; MissingInputError when the kit
    or one of its expression files is absent. The arrays are shared and read-only.
    """
    return list(_deltas(kit.find_kit(src)))


@functools.lru_cache(maxsize=2)
def _deltas(folder: Path) -> tuple[tuple[str, np.ndarray], ...]:
    names = kit.read_vertex_indices(folder).get("expressions")
    if not names:
        raise MissingInputError("the kit's vertex_indices.json lists no expressions", path=folder / "vertex_indices.json")
    neutral = read_obj_vertices(folder / "generic_neutral_mesh.obj", kit.SKIN_VERTS)
    shapes = _expression_vertices(folder, names, kit.SKIN_VERTS)
    out = []
    for kit_name, shape in zip(names, shapes):
        delta = ((shape - neutral) * kit.CM_TO_MM).astype(np.float32)
        delta.flags.writeable = False
        out.append((arkit_name(kit_name), delta))
    return tuple(out)


def _expression_vertices(folder: Path, names, vertex_count: int) -> np.ndarray:
    return kit.vertex_stack([folder / f"{n}.obj" for n in names], vertex_count,
                            missing="expression shape missing from the kit")


# --------------------------------------------------------------------------- complete heads

# The kit's eye-look shapes move the eyelids, lacrimal fluid, occlusion and lashes but leave
# the eyeballs where they are (measured: every eyeball vertex moves 0.0 mm in all 57 shapes; the
# kit expects an eye rig). head_expression_deltas adds the eyeball's rotation about its centre,
# by this angle at weight 1 (ARKit does not state one; 25 degrees is a typical full gaze).
EYE_LOOK_DEGREES = 25.0
_LOOK_AXES = {  # rotation axis (kit axes) per (shape, eye): the gaze (+z) turns toward the target
    ("eyeLookUp", "left"): (-1, 0, 0), ("eyeLookUp", "right"): (-1, 0, 0),
    ("eyeLookDown", "left"): (1, 0, 0), ("eyeLookDown", "right"): (1, 0, 0),
    # the subject's left eye sits at +x: "out" turns it toward +x, "in" toward -x (the nose)
    ("eyeLookOut", "left"): (0, 1, 0), ("eyeLookIn", "left"): (0, -1, 0),
    ("eyeLookOut", "right"): (0, -1, 0), ("eyeLookIn", "right"): (0, 1, 0),
}


def head_expression_deltas(src: str | os.PathLike | None = None) -> list[tuple[str, np.ndarray]]:
    """[(ARKit name, delta (26719, 3) float32 mm)] for the kit's 53 expressions on the whole
    head (skin and interior), in the kit's frame, in expression_deltas' order and names.

    - every deformable vertex (skin, sockets, gums and tongue, eye layers, lashes): the kit's
      own delta (jawOpen opens the mouth socket and moves the tongue; eyeBlink closes the lashes);
    - the teeth: the rigid motion closest to the kit's delta (Kabsch; the kit's lower teeth turn
      25.3 degrees in jawOpen, rigid to 0.23 mm), so the teeth stay rigid;
    - the eyeballs: still in every kit shape, so eyeLook{Up,Down,In,Out}{Left,Right} get a
      rotation of EYE_LOOK_DEGREES about the eyeball's centre (facegen.interior fits it);
    - interior vertices that coincide with a skin vertex take that vertex's delta.

    Put them on a fitted head with ``Head.morph_targets`` (it turns the rigid pieces' deltas by
    the head's own rotation). The arrays are shared and read-only.
    """
    return list(_head_deltas(kit.find_kit(src)))


def _rotation(axis, degrees: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    t = np.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)


@functools.lru_cache(maxsize=2)
def _head_deltas(folder: Path) -> tuple[tuple[str, np.ndarray], ...]:
    from ..meshops.geometry import kabsch
    from .model import KIT_VERTS, load_interior_model

    model = load_interior_model(folder)
    names = kit.read_vertex_indices(folder).get("expressions")
    if not names:
        raise MissingInputError("the kit's vertex_indices.json lists no expressions", path=folder / "vertex_indices.json")
    neutral = model.neutral
    shapes = _expression_vertices(folder, names, KIT_VERTS)
    out = []
    for kit_name, shape in zip(names, shapes):
        delta = shape * kit.CM_TO_MM - neutral
        for comp in model.components:
            if not comp.rigid:
                continue
            a, b = comp.vertex_range
            x0 = neutral[a : b + 1]
            if np.abs(delta[a : b + 1]).max() > 0:
                x1 = x0 + delta[a : b + 1]
                c0, c1 = x0.mean(0), x1.mean(0)
                r = kabsch((x0 - c0).T @ (x1 - c1))
                delta[a : b + 1] = (x0 - c0) @ r.T + c1 - x0
            base = kit_name[:-2] if kit_name.endswith(("_L", "_R")) else kit_name
            side = {"_L": "left", "_R": "right"}.get(kit_name[-2:])
            if side is not None and comp.name == f"eyeball_{side}" and (base, side) in _LOOK_AXES:
                r = _rotation(_LOOK_AXES[(base, side)], EYE_LOOK_DEGREES)
                c = model.eye_centres[side]
                delta[a : b + 1] += (x0 - c) @ r.T + c - x0
        delta[model.twins] = delta[model.twin_skin]
        delta = delta.astype(np.float32)
        delta.flags.writeable = False
        out.append((arkit_name(kit_name), delta))
    return tuple(out)
