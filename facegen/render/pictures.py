"""Pictures made of renders: side by side and in grids, with text, swatch legends, heat maps
(a colour per vertex from a displacement) and their colour bars, and contact sheets of faces."""

from __future__ import annotations

import numpy as np

from .scene import Camera, render


def side_by_side(images: list[np.ndarray], gap: int = 8, background: int = 255) -> np.ndarray:
    """Place (H, W, 3) uint8 images of equal height in a row."""
    h = max(im.shape[0] for im in images)
    parts = []
    for i, im in enumerate(images):
        if i:
            parts.append(np.full((h, gap, 3), background, np.uint8))
        parts.append(im)
    return np.concatenate(parts, axis=1)


def draw_text(image: np.ndarray, text: str, x: int, y: int, size: int = 18, color=(0.1, 0.1, 0.1)) -> np.ndarray:
    """Return a copy of an (H, W, 3) uint8 image with ``text`` drawn at (x, y) (baseline, top-left origin)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(np.ascontiguousarray(image))
    oiio.ImageBufAlgo.render_text(buf, int(x), int(y), text, int(size), "", tuple(float(c) for c in color))
    return np.asarray(buf.get_pixels(oiio.UINT8)).reshape(image.shape)


def swatch_legend(names: list[str], colors: np.ndarray, height: int, width: int = 200, size: int = 20) -> np.ndarray:
    """A white column with a coloured square and a name per entry. colors (N, 3) in [0, 1]."""
    img = np.full((height, width, 3), 255, np.uint8)
    step = size + 14
    top = max((height - step * len(names)) // 2, 0)
    for i, (name, c) in enumerate(zip(names, colors)):
        y = top + i * step
        img[y : y + size, 10 : 10 + size] = (np.asarray(c) * 255).astype(np.uint8)
        img = draw_text(img, name, 10 + size + 10, y + size - 3, size)
    return img


def grid(images: list[np.ndarray], cols: int, gap: int = 6, background: int = 255) -> np.ndarray:
    """Tile equal-sized (H, W, 3) uint8 images into rows of ``cols``."""
    h, w = images[0].shape[:2]
    rows = -(-len(images) // cols)
    out = np.full((rows * h + (rows - 1) * gap, cols * w + (cols - 1) * gap, 3), background, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = im
    return out


def contact_sheet(faces: np.ndarray, tris: np.ndarray, views=("front", "three_quarter"), size: int = 256,
                  cols: int = 4, labels: list[str] | None = None) -> np.ndarray:
    """A grid of faces (N, V, 3) mm, each rendered in ``views`` side by side, on one common scale."""
    bounds = np.stack([faces.min((0, 1)), faces.max((0, 1))])
    tiles = []
    for i, verts in enumerate(faces):
        tile = side_by_side([render(verts, tris, None, Camera(view=v, width=size, height=size), bounds=bounds)
                             for v in views], gap=0)
        if labels:
            tile = draw_text(tile, labels[i], 8, 20, 16)
        tiles.append(tile)
    return grid(tiles, cols)


# Light grey at zero keeps the shape readable where nothing moved; then yellow, orange, red, wine.
_HEAT_ANCHORS = np.array([
    [0.86, 0.86, 0.86],
    [1.00, 0.86, 0.35],
    [1.00, 0.55, 0.12],
    [0.86, 0.18, 0.10],
    [0.45, 0.00, 0.18],
])


def heat_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """(V,) magnitudes -> (V, 3) colours in [0, 1], 0 grey .. vmax wine (values above clip)."""
    t = np.clip(np.asarray(values, np.float64) / max(float(vmax), 1e-12), 0.0, 1.0) * (len(_HEAT_ANCHORS) - 1)
    lo = np.minimum(np.floor(t).astype(int), len(_HEAT_ANCHORS) - 2)
    w = (t - lo)[:, None]
    return _HEAT_ANCHORS[lo] * (1 - w) + _HEAT_ANCHORS[lo + 1] * w


def colorbar(height: int, vmax: float, unit: str = "mm", width: int = 110, size: int = 16) -> np.ndarray:
    """A vertical scale for ``heat_colors``: vmax at the top, 0 at the bottom."""
    img = np.full((height, width, 3), 255, np.uint8)
    top, bottom = 24, height - 24
    ramp = heat_colors(np.linspace(vmax, 0.0, bottom - top), vmax)
    img[top:bottom, 10:34] = (ramp[:, None, :] * 255).astype(np.uint8)
    img = draw_text(img, f"{vmax:.2f} {unit}", 40, top + size // 2, size)
    img = draw_text(img, f"{vmax / 2:.2f}", 40, (top + bottom) // 2 + size // 2, size)
    return draw_text(img, f"0 {unit}", 40, bottom, size)


def heat_map(verts: np.ndarray, tris: np.ndarray, values: np.ndarray, vmax: float | None = None,
             views=("front", "side"), size: int = 320, title: str | None = None) -> np.ndarray:
    """Displacement-magnitude picture like the thesis's figures 3.3-3.10: the mesh coloured by
    ``values`` (V,) in each view, with a colour bar. vmax defaults to the largest value."""
    vmax = float(np.max(values)) if vmax is None else float(vmax)
    colors = heat_colors(values, vmax if vmax > 0 else 1.0)
    tiles = [render(verts, tris, colors, Camera(view=v, width=size, height=size)) for v in views]
    out = side_by_side(tiles + [colorbar(size, vmax)], gap=0)
    if title:
        out = draw_text(out, title, 8, 20, 16)
    return out
