"""The typed core of a complete head, which the interior fit builds and the writers write.

A ``Head`` is ``verts`` (V, 3) mm and ``components``: pieces (skin, sockets, eyeballs, teeth,
...) each with its polygons into ``verts``, its UVs in its material's image and one material's
name. A ``Material`` says how that image is shaded and written. Nothing here computes; the
interior (facegen.interior) makes heads, the writers (facegen.assets) write them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import BadInputError

MATERIAL = "skin"  # the skin's material, whose map is written as <id>_albedo.png
ROUGHNESS = 0.6


@dataclass(frozen=True, eq=False)
class Component:
    """One piece of a complete head.

    name:         'skin', 'mouth_socket', 'eyeball_left', ... (SPECS order)
    material:     its material's name (one material per component)
    poly_index:   (F,) int64 the kit's polygon indices
    polys:        (F, 4) int64 vertex indices into the head's 26,719 vertices, -1 pads triangles
    uvs:          (U, 2) float64 coordinates in the material's image, origin bottom-left
    poly_uvs:     (F, 4) int64 indices into ``uvs``, -1 pads
    vertex_range: (first, last) inclusive: the component's own vertices (sockets also use skin
                  vertices along the seam)
    rigid:        True for the eyeballs and the two sets of teeth
    rest_normals: rigid pieces: (n, 3) unit vertex normals of its own vertices in the kit's
                  neutral, which Head.rigid's R turns into the head's (the writer uses them)
    """

    name: str
    material: str
    poly_index: np.ndarray
    polys: np.ndarray
    uvs: np.ndarray
    poly_uvs: np.ndarray
    vertex_range: tuple[int, int]
    rigid: bool
    rest_normals: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Head:
    """A complete head.

    verts:            (26719, 3) float64 mm; rows 0-11247 are the given skin, unchanged but
                      for lips pushed out of the teeth (``lip_push_mm``)
    components:       the model's components (name, polygons, UVs, material)
    weights:          (100,) the fitted identity weights
    skin_residual_mm: mean distance between the given skin and its fit, mm
    skin_residual_max_mm: the largest such distance
    rigid:            {component name: (R (3, 3), t (3,))}, head = neutral @ R.T + t for
                      the eyeballs and the teeth
    retreat_mm:       {'eyelids_left' | 'eyelids_right' | 'lips': mm} how far collision
                      resolution moved the left / right eyeball and the teeth (with gums and
                      tongue) back; empty when not resolved
    lip_push_mm:      the largest move of a lip vertex out of a tooth, where moving the
                      teeth back MAX_RETREAT_MM was not enough (0 for most heads)
    """

    verts: np.ndarray
    components: tuple[Component, ...]
    weights: np.ndarray
    skin_residual_mm: float
    skin_residual_max_mm: float
    rigid: dict
    retreat_mm: dict = field(default_factory=dict)
    lip_push_mm: float = 0.0

    def component(self, name: str) -> Component:
        for c in self.components:
            if c.name == name:
                return c
        raise BadInputError(f"unknown component '{name}'")

    def morph_targets(self, deltas) -> list[tuple[str, np.ndarray]]:
        """The kit-frame full-head deltas (facegen.interior.expressions.head_expression_deltas)
        on this head: each rigid piece's delta is turned by its rotation, so an expression moves
        the head's own teeth and eyeballs rigidly; deformable vertices keep the kit's delta.

        deltas: [(name, (26719, 3) mm)] -> [(name, (26719, 3) float32 mm)].
        """
        out = []
        for name, d in deltas:
            d = np.asarray(d, dtype=np.float32)
            if d.shape != self.verts.shape:
                raise BadInputError(f"has shape {d.shape}, expected {self.verts.shape}", key=f"deltas '{name}'")
            turned = None
            for comp in self.components:
                if not comp.rigid:
                    continue
                a, b = comp.vertex_range
                block = d[a : b + 1]
                if not block.any():
                    continue
                if turned is None:
                    turned = d.copy()
                r = self.rigid[comp.name][0].astype(np.float32)
                turned[a : b + 1] = block @ r.T
            out.append((name, d if turned is None else turned))
        return out


ALPHA_MODES = ("OPAQUE", "MASK", "BLEND")


@dataclass(frozen=True)
class Material:
    """One material of a multi-component asset.

    texture_png: the base colour map (PNG bytes; RGBA for alpha) or None for a flat colour
    base_color:  RGBA factor (multiplies the map), linear in glTF, ``Kd`` / ``d`` in the MTL
    alpha_mode:  'OPAQUE', 'MASK' (with alpha_cutoff) or 'BLEND'
    image:       optionally the map as the (H, W, C) uint8 array it was encoded from, so previews
                 need not decode it (not written; the PNG is what the files carry)
    The map is written as ``<id>_<name>.png`` (``<id>_albedo.png`` for ``skin``).
    """

    name: str
    texture_png: bytes | None = None
    base_color: tuple = (1.0, 1.0, 1.0, 1.0)
    roughness: float = ROUGHNESS
    metallic: float = 0.0
    alpha_mode: str = "OPAQUE"
    alpha_cutoff: float = 0.5
    double_sided: bool = False
    image: np.ndarray | None = field(default=None, compare=False, repr=False)

    def file_name(self, asset_id: str) -> str | None:
        if self.texture_png is None:
            return None
        return f"{asset_id}_albedo.png" if self.name == MATERIAL else f"{asset_id}_{self.name}.png"
