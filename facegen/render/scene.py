"""Headless pictures of meshes: moderngl on an EGL context (Mesa llvmpipe on the CPU).

The renders under the part picture, heat maps and thumbnails (facegen.render.pictures). Orthographic cameras in template axes
(+y up, +z forward, +x toward the subject's left), so "front" looks down -z.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..meshops.normals import vertex_normals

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


def view_rotation(view: str) -> np.ndarray:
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
    rot = view_rotation(camera.view)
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


