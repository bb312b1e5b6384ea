"""Complete heads: the ICT-FaceKit's interior (mouth and eye sockets, gums and tongue, teeth,
eyeballs, lacrimal fluid, eye blend and occlusion, eyelashes) fitted to any skin of the
template's topology, with procedural maps for its materials (docs/interior.md)."""

from ..core.head import Component, Head
from .fit import (
    InteriorModel,
    complete_head,
    fit_identity,
    kit_head,
    load_interior_model,
    penetrations,
)
from .textures import InteriorLook, interior_materials, sample_look

__all__ = [
    "Component",
    "Head",
    "InteriorLook",
    "InteriorModel",
    "complete_head",
    "fit_identity",
    "interior_materials",
    "kit_head",
    "load_interior_model",
    "penetrations",
    "sample_look",
]
