"""Image files through OpenImageIO: PNG, EXR, TIFF; written atomically."""

from __future__ import annotations

import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np

from ..core.errors import BadInputError, MissingInputError, WriteError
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


def png_bytes(image: np.ndarray, level: int = 6) -> bytes:
    """PNG-encode (H, W, 3 | 4) uint8 (or (H, W) grey): deterministic, 'Up' filter on every row.

    ``level`` 0-3 deflates with ISA-L's igzip at that level, 4-9 with zlib: igzip level 2 packs
    a 2k albedo atlas in 19 ms to 1.49 MB here, zlib level 3 in 177 ms to 1.43 MB."""
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise BadInputError(f"expected (H, W[, 3 | 4]) uint8, got {img.shape} {img.dtype}", key="image")
    h, w = img.shape[:2]
    channels = 1 if img.ndim == 2 else img.shape[2]
    colour_type = {1: 0, 3: 2, 4: 6}[channels]
    rows = img.reshape(h, -1)
    up = rows.copy()
    up[1:] = rows[1:] - rows[:-1]  # uint8 wraps mod 256, as the filter wants
    raw = np.concatenate([np.full((h, 1), 2, np.uint8), up], 1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return b"".join([b"\x89PNG\r\n\x1a\n",
                     chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)),
                     chunk(b"IDAT", _deflate(raw, level)), chunk(b"IEND", b"")])


def _deflate(raw: bytes, level: int) -> bytes:
    if not 0 <= int(level) <= 9:
        raise BadInputError(f"must be 0-9, got {level}", key="level")
    if level <= 3:
        from isal import isal_zlib

        return isal_zlib.compress(raw, int(level))
    return zlib.compress(raw, int(level))


def _own_png(data: bytes) -> np.ndarray | None:
    """Decode a PNG as png_bytes writes it (8-bit grey or RGB, one IDAT, 'Up' filter on every
    row) in numpy, ~2x faster than through a file; None for any other PNG (RGBA too: OpenImageIO
    hands alpha back associated, and callers get what it gives)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
    channels = {0: 1, 2: 3}.get(colour)
    pos = 33
    (length,), tag = struct.unpack(">I", data[pos : pos + 4]), data[pos + 4 : pos + 8]
    if depth != 8 or channels is None or interlace or tag != b"IDAT" or data[pos + 12 + length + 4 : pos + 12 + length + 8] != b"IEND":
        return None
    try:
        raw = np.frombuffer(zlib.decompress(data[pos + 8 : pos + 8 + length]), np.uint8)
    except zlib.error:
        return None
    if raw.size != h * (1 + w * channels):
        return None
    rows = raw.reshape(h, 1 + w * channels)
    if not (rows[:, 0] == 2).all():
        return None
    img = np.cumsum(rows[:, 1:], axis=0, dtype=np.uint8)  # undo 'Up': wraps mod 256 as the filter did
    return img.reshape(h, w, channels)


def read_image_bytes(data: bytes) -> np.ndarray:
    """Decode image file bytes (any format OpenImageIO reads) through a temporary file; PNGs
    that png_bytes wrote are decoded directly."""
    own = _own_png(data)
    if own is not None:
        return own
    with tempfile.TemporaryDirectory(prefix="facegen-img-") as d:
        path = Path(d) / "image.png"
        path.write_bytes(data)
        return read_image(path)
