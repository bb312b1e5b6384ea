"""Face assets: textured OBJ + MTL + PNG and glTF 2.0 binaries, ICT expression morph targets,
and the Khronos glTF validator (docs/assets-format.md)."""

from ..interior.expressions import expression_deltas
from .gltf_validator import ALLOWED_WARNINGS, ensure_validator, validate_glb, validate_glbs
from .writer import glb_bytes, obj_asset_bytes, split_seams, write_asset

__all__ = [
    "ALLOWED_WARNINGS",
    "ensure_validator",
    "expression_deltas",
    "glb_bytes",
    "obj_asset_bytes",
    "split_seams",
    "validate_glb",
    "validate_glbs",
    "write_asset",
]
