"""facegen's version, where every stage can read it."""

__version__ = "0.1.0"
