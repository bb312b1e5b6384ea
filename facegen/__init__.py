"""facegen: batch generator of textured 3D face assets.

    import facegen
    template = facegen.load_template()               # the ICT-FaceKit skin, mm
    model = facegen.load_shape_model()               # the shipped part-based VAE
    faces = facegen.sample_faces(model, 10, seed=0)  # (10, 11248, 3) float32 mm
"""

import importlib

from .core.version import __version__

# Resolved on first use, so `facegen --help` does not import torch.
_PUBLIC = {
    "load_template": "facegen.template",
    "load_dataset": "facegen.data",
    "sample_ict": "facegen.data",
    "load_shape_model": "facegen.shape.load",
    "sample_faces": "facegen.shape.sample",
}
__all__ = [*_PUBLIC, "__version__"]


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'facegen' has no attribute '{name}'")
