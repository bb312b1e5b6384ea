"""Headless pictures of meshes: moderngl on an EGL context (Mesa llvmpipe on the CPU).

Used for the part picture, heat maps and thumbnails. Orthographic cameras in template axes
(+y up, +z forward, +x toward the subject's left), so "front" looks down -z.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

VIEWS = {
    # name: (azimuth about +y in degrees, elevation in degrees); 0 = looking at the face.
    "front": (0.0, 0.0),
    "side": (90.0, 0.0),  # the subject's left profile (camera on +x)
    "right": (-90.0, 0.0),
    "three_quarter": (35.0, 8.0),
}

_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
uniform mat3 rot;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_normal = rot * in_normal;
    v_color = in_color;
}
"""

_FRAGMENT_SHADER = """
#version 330
in vec3 v_normal;
in vec3 v_color;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    vec3 key = normalize(vec3(0.35, 0.45, 1.0));
    vec3 fill = normalize(vec3(-0.6, 0.1, 0.5));
    float light = 0.28 + 0.62 * max(dot(n, key), 0.0) + 0.18 * max(dot(n, fill), 0.0);
    f_color = vec4(v_color * light, 1.0);
}
"""


SUPERSAMPLE = 2  # each output pixel averages SUPERSAMPLE x SUPERSAMPLE rendered samples


@dataclass(frozen=True)
class Camera:
    view: str = "front"
    width: int = 512
    height: int = 512
    margin: float = 0.06  # fraction of the frame left empty around the mesh


@functools.lru_cache(maxsize=1)
def _context():
    import moderngl

    try:
        ctx = moderngl.create_standalone_context(backend="egl")
    except Exception as e:  # pragma: no cover - depends on the machine's GL stack
        raise RuntimeError(
            "headless rendering needs EGL (Debian packages libegl1 libegl-mesa0 libgl1-mesa-dri): " + str(e)
        ) from e
    prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
    return ctx, prog


def normal_sums(verts: np.ndarray, tris: np.ndarray, incidence=None) -> np.ndarray:
    """(V, 3) float64: per vertex, the sum of its triangles' cross products (twice their
    area-weighted normals); vertices without triangles get 0. ``incidence``: the
    vertex-by-triangle matrix of ``tris`` (incidence(tris, V)) when the caller keeps one:
    one sparse product instead of three bincounts (a complete head's normals 8.8 -> 4.3 ms)."""
    v = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris)
    a = v[tris[:, 0]]
    fn = np.cross(v[tris[:, 1]] - a, v[tris[:, 2]] - a)
    if incidence is not None:
        return incidence @ fn
    idx = tris.ravel()
    return np.stack([np.bincount(idx, weights=np.repeat(fn[:, k], 3), minlength=len(v)) for k in range(3)], 1)


def incidence(tris: np.ndarray, n_verts: int):
    """The (n_verts, T) sparse 0/1 matrix of which vertex each triangle uses (for normal_sums)."""
    import scipy.sparse as sp

    tris = np.asarray(tris)
    rows = tris.ravel()
    cols = np.repeat(np.arange(len(tris)), tris.shape[1])
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(int(n_verts), len(tris)))


def vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals. verts (V, 3), tris (T, 3) -> (V, 3) float32."""
    n = normal_sums(verts, tris)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0, length, 1.0)).astype(np.float32)


def _rotation(view: str) -> np.ndarray:
    if view not in VIEWS:
        raise ValueError(f"unknown view '{view}', expected one of {sorted(VIEWS)}")
    az, el = np.radians(VIEWS[view])
    # Turn the mesh by -azimuth about y, then tilt by elevation about x.
    ry = np.array([[np.cos(az), 0, -np.sin(az)], [0, 1, 0], [np.sin(az), 0, np.cos(az)]])
    rx = np.array([[1, 0, 0], [0, np.cos(el), -np.sin(el)], [0, np.sin(el), np.cos(el)]])
    return rx @ ry


def render(
    verts: np.ndarray,
    tris: np.ndarray,
    colors: np.ndarray | None = None,
    camera: Camera = Camera(),
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    bounds: np.ndarray | None = None,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """Render a lit, vertex-coloured mesh.

    verts:  (V, 3) positions (mm, template axes)
    tris:   (T, 3) triangle vertex indices
    colors: (V, 3) linear RGB in [0, 1] per vertex, or None for light grey
    bounds: optional (2, 3) box to frame instead of the mesh's own (keeps scale across pictures)
    normals: optional (V, 3) vertex normals (vertex_normals), to share between views
    Returns (height, width, 3) uint8, row 0 at the top.
    """
    ctx, prog = _context()
    verts = np.asarray(verts, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int32)
    if colors is None:
        colors = np.full((len(verts), 3), 0.78)
    rot = _rotation(camera.view)
    box = np.asarray(bounds) if bounds is not None else np.stack([verts.min(0), verts.max(0)])
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    rc = corners @ rot.T
    lo, hi = rc.min(0), rc.max(0)
    center = (lo + hi) / 2
    aspect = camera.width / camera.height
    half = max((hi[0] - lo[0]) / 2 / aspect, (hi[1] - lo[1]) / 2) / (1 - 2 * camera.margin)
    depth = max(hi[2] - lo[2], 1e-6)
    proj = np.diag([1 / (half * aspect), 1 / half, -2 / (depth * 1.2), 1.0])
    view = np.eye(4)
    view[:3, :3] = rot
    view[:3, 3] = -center
    mvp = (proj @ view).astype(np.float32)

    normals = vertex_normals(verts, tris) if normals is None else np.asarray(normals, dtype=np.float32)
    data = np.hstack([verts.astype(np.float32), normals, np.asarray(colors, dtype=np.float32)])
    vbo = ctx.buffer(data.tobytes())
    ibo = ctx.buffer(tris.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f 3f 3f", "in_pos", "in_normal", "in_color")], ibo)
    # Antialiasing by rendering SUPERSAMPLE x larger and averaging: on llvmpipe this costs less
    # than 4x MSAA (whose resolve dominates at thumbnail sizes: 17 against 24 ms at 256 px) and
    # the same at 512 px, and it shades every sample.
    s = SUPERSAMPLE
    w, h = camera.width * s, camera.height * s
    fbo = ctx.simple_framebuffer((w, h), components=3)
    try:
        fbo.use()
        ctx.enable(ctx.DEPTH_TEST)
        fbo.clear(*background, 1.0)
        prog["mvp"].write(mvp.T.tobytes())
        prog["rot"].write(rot.astype(np.float32).T.tobytes())
        vao.render()
        raw = fbo.read(components=3, alignment=1)
    finally:
        for obj in (vao, vbo, ibo, fbo):
            obj.release()
    return _downsample(np.frombuffer(raw, dtype=np.uint8).reshape(h, w, 3), s)[::-1].copy()


def _downsample(img: np.ndarray, s: int) -> np.ndarray:
    """(H s, W s, 3) uint8 -> (H, W, 3) uint8, the rounded mean of each s x s block (rows first:
    adding strided row views is ~7x faster than a 4-d sum)."""
    h, w = img.shape[0] // s, img.shape[1] // s
    rows = img.reshape(h, s, w * s * 3)
    acc = rows[:, 0].astype(np.uint16)
    for k in range(1, s):
        acc += rows[:, k]
    cols = acc.reshape(h, w, s, 3)
    out = cols[:, :, 0].copy()
    for k in range(1, s):
        out += cols[:, :, k]
    out += (s * s) // 2
    out //= s * s
    return out.astype(np.uint8)


def side_by_side(images: list[np.ndarray], gap: int = 8, background: int = 255) -> np.ndarray:
    """Place (H, W, 3) uint8 images of equal height in a row."""
    h = max(im.shape[0] for im in images)
    parts = []
    for i, im in enumerate(images):
        if i:
            parts.append(np.full((h, gap, 3), background, np.uint8))
        parts.append(im)
    return np.concatenate(parts, axis=1)


def write_png(path, image: np.ndarray) -> None:
    """Write an (H, W, 3|4) uint8 image as PNG atomically (OpenImageIO)."""
    from .io.images import write_image

    write_image(path, image)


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
