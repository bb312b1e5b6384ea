"""The picture of a finished run: the thumbnails of its first assets, labelled by id."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.images import read_image
from ..render import draw_text, grid


def thumbnail_sheet(out: str | Path, report: dict, count: int = 12, cols: int = 3) -> np.ndarray | None:
    """A grid of the thumbnails of the first ``count`` items of ``report`` (report.json of run
    folder ``out``), each labelled with its id; None when none of them has a thumbnail (a run
    with --no-pictures)."""
    out = Path(out)
    tiles = []
    for it in report["items"][:count]:
        thumb = out / it["id"] / f"{it['id']}_thumb.png"
        if thumb.is_file():
            tiles.append(draw_text(read_image(thumb), it["id"], 8, 20, 16))
    if not tiles:
        return None
    return grid(tiles, cols=min(len(tiles), cols))
