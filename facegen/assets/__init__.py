"""Face assets: textured OBJ + MTL + PNG and glTF 2.0 binaries, ICT expression morph targets,
the per-model layouts the writers share, and the Khronos glTF validator (docs/assets-format.md)."""

from ..interior.expressions import expression_deltas
from .gltf_validator import ALLOWED_WARNINGS, ensure_validator, validate_glb, validate_glbs
from .layout import HeadLayout, SkinLayout, head_layout, skin_layout, split_seams
from .writer import glb_bytes, obj_asset_bytes, write_asset

__all__ = [
    "ALLOWED_WARNINGS",
    "HeadLayout",
    "SkinLayout",
    "ensure_validator",
    "expression_deltas",
    "glb_bytes",
    "head_layout",
    "obj_asset_bytes",
    "skin_layout",
    "split_seams",
    "validate_glb",
    "validate_glbs",
    "write_asset",
]
