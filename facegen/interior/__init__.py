"""Complete heads: the ICT-FaceKit's interior (mouth and eye sockets, gums and tongue, teeth,
eyeballs, lacrimal fluid, eye blend and occlusion, eyelashes) fitted to any skin of the
template's topology, with procedural maps for its materials (docs/interior.md).

Modules, bottom to top: ``model`` (the kit's parts and the interior model), ``contacts`` (rims,
closed bodies, the exact inside test), ``penetration`` (measuring collisions), ``collisions``
(resolving them), ``fit`` (the identity fit and complete_head), ``textures`` (maps and
materials), ``expressions`` (the kit's expressions, skin and whole head).
"""

from ..core.head import Component, Head
from .fit import complete_head, fit_identity, kit_head
from .model import InteriorModel, load_interior_model
from .penetration import penetrations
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
