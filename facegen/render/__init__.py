"""Headless pictures of meshes: renders (scene) and the pictures made of them (pictures)."""

from .pictures import colorbar, contact_sheet, draw_text, grid, heat_colors, heat_map, side_by_side, swatch_legend
from .scene import SUPERSAMPLE, VIEWS, Camera, render, view_rotation

__all__ = ["SUPERSAMPLE", "VIEWS", "Camera", "colorbar", "contact_sheet", "draw_text", "grid", "heat_colors",
           "heat_map", "render", "side_by_side", "swatch_legend", "view_rotation"]
