"""Image files through OpenImageIO: PNG, EXR, TIFF; written atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import BadInputError, MissingInputError, WriteError
from .atomic import atomic_path


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write (H, W, C) uint8 (PNG/TIFF) or float (EXR as half) to ``path`` atomically."""
    import OpenImageIO as oiio

    path = Path(path)
    image = np.ascontiguousarray(image)
    h, w = image.shape[:2]
    c = 1 if image.ndim == 2 else image.shape[2]
    fmt = oiio.UINT8 if image.dtype == np.uint8 else oiio.HALF
    with atomic_path(path) as tmp:
        # OIIO picks the format from the extension; keep it on the temporary name.
        tmp_ext = tmp.with_name(tmp.name + path.suffix)
        out = oiio.ImageOutput.create(str(tmp_ext))
        if out is None:
            raise WriteError(f"no image writer for '{path.suffix}'", path=path)
        spec = oiio.ImageSpec(w, h, c, fmt)
        if path.suffix.lower() == ".png":
            spec.attribute("png:compressionLevel", 3)
        ok = out.open(str(tmp_ext), spec) and out.write_image(image)
        out.close()
        if not ok:
            tmp_ext.unlink(missing_ok=True)
            raise WriteError(f"cannot write image ({oiio.geterror() or 'unknown error'})", path=path)
        os.replace(tmp_ext, tmp)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as (H, W, C) uint8 for 8-bit files or float32 otherwise."""
    import OpenImageIO as oiio

    path = Path(path)
    if not path.exists():
        raise MissingInputError("file not found", path=path)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BadInputError(f"not a readable image ({oiio.geterror()})", path=path)
    try:
        spec = inp.spec()
        fmt = oiio.UINT8 if spec.format == oiio.UINT8 else oiio.FLOAT
        data = inp.read_image(fmt)
    finally:
        inp.close()
    if data is None:
        raise BadInputError("image data could not be read", path=path)
    return np.asarray(data).reshape(spec.height, spec.width, spec.nchannels)
