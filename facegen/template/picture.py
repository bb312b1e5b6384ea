"""The segmentation picture: the template coloured by part, front and side, with a legend."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..render import Camera, render, side_by_side, swatch_legend

if TYPE_CHECKING:
    from . import Template

# Distinct, print-friendly colours, one per part in the default order.
PART_COLORS = np.array([
    [0.90, 0.70, 0.30],  # forehead
    [0.30, 0.55, 0.90],  # eyes
    [0.85, 0.35, 0.60],  # ears
    [0.95, 0.45, 0.25],  # nose
    [0.45, 0.80, 0.45],  # cheeks
    [0.85, 0.25, 0.25],  # mouth
    [0.60, 0.45, 0.85],  # chin
    [0.75, 0.75, 0.72],  # scalp and neck
])


def part_colors(n: int) -> np.ndarray:
    """n distinct colours: the default palette, then evenly spaced hues."""
    if n <= len(PART_COLORS):
        return PART_COLORS[:n]
    hues = np.linspace(0, 1, n, endpoint=False)
    return np.stack([0.55 + 0.35 * np.cos(2 * np.pi * (hues + s)) for s in (0, 1 / 3, 2 / 3)], 1)


def parts_picture(template: Template, size: int = 560) -> np.ndarray:
    """(size, ~3 * size, 3) uint8: front view, side view, legend."""
    colors = part_colors(len(template.parts.names))[template.part_ids]
    views = [render(template.verts, template.tris, colors, Camera(view=v, width=size, height=size))
             for v in ("front", "side")]
    legend = swatch_legend([n.replace("_", " and ") if n == "scalp_neck" else n for n in template.parts.names],
                           part_colors(len(template.parts.names)), height=size)
    return side_by_side(views + [legend])
