"""facegen: batch generator of textured 3D face assets."""
__version__ = "0.1.0"
