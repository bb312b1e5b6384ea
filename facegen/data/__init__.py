"""Datasets: ICT-FaceKit sampling, studio imports, and the on-disk format."""

from .dataset import Dataset, load_dataset
from .ict import identity_weights, sample_ict
from .studio import import_scans

__all__ = ["Dataset", "load_dataset", "sample_ict", "identity_weights", "import_scans"]
