"""The ICT-FaceKit's 53 expression shapes as ARKit-named skin-vertex deltas, in mm.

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

from .. import kit
from ..errors import MissingInputError
from ..io.obj import read_obj_vertices

# ARKit has one browInnerUp and one cheekPuff; the kit splits each into a left and a right half,
# named browInnerUpLeft/Right and cheekPuffLeft/Right here (ARKit's own shape is their sum).
# ARKit's tongueOut has no counterpart in the kit.
SPLIT_IN_KIT = ("browInnerUp", "cheekPuff")


def arkit_name(kit_name: str) -> str:
    """'eyeBlink_L' -> 'eyeBlinkLeft', 'jawOpen' -> 'jawOpen'."""
    if kit_name.endswith("_L"):
        return kit_name[:-2] + "Left"
    if kit_name.endswith("_R"):
        return kit_name[:-2] + "Right"
    return kit_name


def expression_deltas(src: str | os.PathLike | None = None) -> list[tuple[str, np.ndarray]]:
    """[(ARKit name, delta (11248, 3) float32 mm)] for the kit's 53 expressions, in the kit's order.

    delta = expression shape - the kit's neutral, on the skin vertices 0-11247 (the template's
    vertices). ``src`` finds the kit as facegen.kit.find_kit does; MissingInputError when the kit
    or one of its expression files is absent. The arrays are shared and read-only.
    """
    return list(_deltas(kit.find_kit(src)))


@functools.lru_cache(maxsize=2)
def _deltas(folder: Path) -> tuple[tuple[str, np.ndarray], ...]:
    names = kit.read_vertex_indices(folder).get("expressions")
    if not names:
        raise MissingInputError("the kit's vertex_indices.json lists no expressions", path=folder / "vertex_indices.json")
    neutral = read_obj_vertices(folder / "generic_neutral_mesh.obj", kit.SKIN_VERTS)
    out = []
    for kit_name in names:
        path = folder / f"{kit_name}.obj"
        if not path.is_file():
            raise MissingInputError("expression shape missing from the kit", path=path)
        delta = ((read_obj_vertices(path, kit.SKIN_VERTS) - neutral) * kit.CM_TO_MM).astype(np.float32)
        delta.flags.writeable = False
        out.append((arkit_name(kit_name), delta))
    return tuple(out)
