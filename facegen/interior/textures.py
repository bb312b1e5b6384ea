"""Procedural maps for a complete head's interior materials, in the kit's UV layout.

Every map is painted from the 3D point each texel shows on the kit's neutral (the component's
triangles rasterized in the material image with facegen.texture.atlas.rasterize, plus a gutter
of nearest-triangle texels for mip-mapping), so a pattern is where the anatomy is whatever the
UV island looks like. Layouts (docs/interior.md#uv-layout):

- ``eyes`` (2:1): left half the sclera's UVs (kit tile 1001, a polar map around the corneal
  apex: UV radius ~ 0.0045 per degree from the front), right half the iris's (the same tile: the
  iris disc fills the central circle, its inner shell the corner islands). Both eyes share it.
- ``teeth_gums`` (2:1): kit tile 1003 (gums and tongue) left, 1004 (the 32 teeth) right.
- ``sockets`` (1:1): kit tile 1002's corner islands: the mouth socket (top left), the left and
  right eye sockets (top right).
- ``eye_occlusion`` (1:1, RGBA): kit tile 1001; ``eyelashes`` (1:1, RGBA): kit tile 1007, six
  card strips per eye (right eye left half, left eye right half), lash roots along one edge.
- ``lacrimal_fluid`` and ``eye_blend`` carry no map (a flat, mostly transparent colour).

Only the eyes depend on the item: iris colour and pattern, sclera tint and vessels come from
``numpy.random.default_rng([seed, index, STREAM])``; everything else is painted once per kit
and map size and its PNG cached (the lash colour and the teeth shade are per-item material
factors, not pixels, so they cost nothing per item).
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..core.blas import single_threaded
from ..core.head import Material
from ..io import kit
from ..io.images import png_bytes
from ..io.npzcache import cache_dir, from_arrays, read_arrays, to_arrays, write_arrays
from ..io.obj import triangulate
from ..texture.atlas import closest_barycentric, rasterize
from .model import IRIS_POLYS, InteriorModel

STREAM = 7  # third word of the item's generator: default_rng([seed, index, STREAM])
EYES_PX = 256  # eyes map height (width 2x): 512 x 256, painted per item
# Map heights of the item-independent maps (painted and encoded once per kit): teeth_gums is
# 2:1 (512 x 256), the others square; lashes need the most (strands about a pixel wide).
STATIC_PX = {"teeth_gums": 256, "sockets": 256, "eye_occlusion": 128, "eyelashes": 512}
GUTTER_PX = 3
# png_bytes level of the per-item eyes map: igzip level 2, 1.0 ms and 111 KB here (zlib level 1
# took 4.7 ms for 110 KB).
EYES_PNG_LEVEL = 2

# Iris colour families: (probability, base sRGB, inner (collarette) sRGB, jitter). Probabilities
# follow rough world shares (brown most common), widened so every family shows in a batch.
IRIS_FAMILIES = {
    "brown": (0.50, (0.33, 0.19, 0.10), (0.22, 0.12, 0.06), 0.35),
    "hazel": (0.10, (0.45, 0.38, 0.20), (0.40, 0.24, 0.10), 0.25),
    "amber": (0.05, (0.62, 0.42, 0.15), (0.50, 0.30, 0.10), 0.20),
    "green": (0.09, (0.36, 0.47, 0.28), (0.48, 0.38, 0.18), 0.25),
    "blue": (0.18, (0.38, 0.52, 0.68), (0.55, 0.62, 0.70), 0.25),
    "grey": (0.08, (0.52, 0.56, 0.58), (0.58, 0.58, 0.54), 0.15),
}
SCLERA_RGB = np.array([0.90, 0.87, 0.83])
VESSEL_RGB = np.array([0.72, 0.30, 0.28])
PUPIL_RGB = np.array([0.02, 0.02, 0.025])
GUM_RGB = np.array([0.84, 0.49, 0.50])
TONGUE_RGB = np.array([0.76, 0.38, 0.40])
ENAMEL_RGB = np.array([0.95, 0.93, 0.87])
TOOTH_NECK_RGB = np.array([0.86, 0.79, 0.62])
MUCOSA_RGB = np.array([0.70, 0.36, 0.38])
THROAT_RGB = np.array([0.10, 0.03, 0.04])
CONJUNCTIVA_RGB = np.array([0.80, 0.55, 0.52])


def _built_once(fn):
    """Cache an item-independent builder (per model and size), built on one BLAS thread so its
    bits do not depend on the machine's thread count (facegen.core.blas)."""
    return functools.lru_cache(maxsize=4)(single_threaded(fn))


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """Every facegen source file: what the painters make may change with any of them."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=4)
def _model_digest(model: InteriorModel) -> str:
    """What the painters read of the model: the neutral, the components, the eyes' frames."""
    h = hashlib.sha256(np.ascontiguousarray(model.neutral).tobytes())
    for comp in model.components:
        h.update(comp.name.encode())
        for a in (comp.poly_index, comp.polys, comp.uvs, comp.poly_uvs):
            h.update(np.ascontiguousarray(a).tobytes())
    for side in sorted(model.eye_centres):
        h.update(np.asarray(model.eye_centres[side], np.float64).tobytes())
        h.update(np.asarray(model.eye_axes[side], np.float64).tobytes())
    return h.hexdigest()


def _kept_on_disk(kind):
    """Keep an item-independent builder's result (of type ``kind``: np.ndarray, bytes or a
    dataclass of arrays) in ``$FACEGEN_CACHE/interior/``, keyed by the function, its arguments,
    the model's content and facegen's source, so a new process skips painting and rasterizing
    (about 1 s) and gets the same bits. Wraps the function it decorates; put the process cache
    (``_built_once`` / lru_cache) outside it."""

    def wrap(fn):
        @functools.wraps(fn)
        def cached(model: InteriorModel, *args):
            # The file is named without the code's digest, so a new version overwrites its
            # predecessor's file instead of adding one; the digest is in the key inside it.
            name = hashlib.sha256(repr((fn.__qualname__, args, _model_digest(model))).encode()).hexdigest()
            key = f"{name}:{_code_digest()}"
            path = cache_dir() / "interior" / f"{fn.__name__}-{name[:24]}.npz"
            arrays = read_arrays(path, key)
            if arrays is not None:
                try:
                    value = from_arrays(kind, arrays)
                except (KeyError, TypeError, ValueError):
                    value = None  # another layout of the same name: paint again
                if value is not None:
                    if isinstance(value, np.ndarray):
                        value.flags.writeable = False
                    return value
            value = fn(model, *args)
            write_arrays(path, key, to_arrays(value), f"interior {fn.__name__}")
            return value

        return cached

    return wrap


# --------------------------------------------------------------------------- the item's look


@dataclass(frozen=True)
class InteriorLook:
    """What an item's seed decides about its interior (sRGB in [0, 1])."""

    eye_color: str
    iris_rgb: tuple
    collarette_rgb: tuple
    limbal_ring: float  # darkening of the limbal ring, 0-1
    vessels: float  # sclera vessel visibility, 0-1
    sclera_tint: tuple
    pattern_seed: int
    lash_rgb: tuple
    teeth_shade: tuple  # multiplies the teeth_gums map (baseColorFactor / Kd)


def sample_look(seed: int, index: int) -> InteriorLook:
    """The item's interior look, from default_rng([seed, index, STREAM]) alone; every value is
    drawn in a fixed order."""
    rng = np.random.default_rng([int(seed), int(index), STREAM])
    names = list(IRIS_FAMILIES)
    probs = np.array([IRIS_FAMILIES[n][0] for n in names])
    u = rng.random()
    family = names[int(np.searchsorted(np.cumsum(probs / probs.sum()), u, side="right").clip(0, len(names) - 1))]
    _, base, inner, jitter = IRIS_FAMILIES[family]
    scale = np.exp(rng.normal(0.0, jitter * 0.5))  # lighter / darker within the family
    hue = rng.normal(0.0, 0.04, 3)
    iris = np.clip(np.array(base) * scale + hue, 0.02, 0.95)
    coll = np.clip(np.array(inner) * np.exp(rng.normal(0.0, 0.15)) + rng.normal(0.0, 0.03, 3), 0.02, 0.95)
    limbal = float(rng.uniform(0.25, 0.7))
    vessels = float(rng.uniform(0.15, 0.8))
    tint = np.clip(SCLERA_RGB + rng.normal(0.0, 0.015, 3) + [0.0, 0.0, -abs(rng.normal(0.0, 0.02))], 0, 1)
    pattern_seed = int(rng.integers(0, 2**31 - 1))
    # Lashes: near-black to dark brown, now and then lighter.
    dark = rng.uniform(0.03, 0.12)
    lash = np.array([dark * 1.15, dark, dark * 0.85]) if rng.random() > 0.06 else np.array([0.42, 0.33, 0.22])
    shade = np.clip(1.0 - np.array([0.0, 0.02, 0.06]) * rng.uniform(0.0, 1.5), 0.85, 1.0)
    return InteriorLook(eye_color=family, iris_rgb=tuple(iris), collarette_rgb=tuple(coll), limbal_ring=limbal,
                        vessels=vessels, sclera_tint=tuple(tint), pattern_seed=pattern_seed,
                        lash_rgb=tuple(np.round(lash, 4)), teeth_shade=tuple(np.round(shade, 4)))


# --------------------------------------------------------------------------- texel layout


@dataclass(frozen=True, eq=False)
class _Layout:
    """Which surface point each texel of a material image shows (kit neutral, mm)."""

    height: int
    width: int
    index: np.ndarray  # (N,) flat texel indices (row * width + column)
    positions: np.ndarray  # (N, 3)
    label: np.ndarray  # (N,) which of the painted parts the texel's triangle belongs to


def _layout(model: InteriorModel, parts: tuple, height: int, width: int, gutter: int = GUTTER_PX) -> _Layout:
    """Rasterize ``parts`` [(component name, kit polygon range or None)] into an image."""
    uv_parts, v_parts, label_parts = [], [], []
    for k, (name, prange) in enumerate(parts):
        comp = model.component(name)
        keep = np.ones(len(comp.poly_index), bool)
        if prange is not None:
            keep = (comp.poly_index >= prange[0]) & (comp.poly_index <= prange[1])
        tris_uv = triangulate(comp.poly_uvs[keep])
        tris_v = triangulate(comp.polys[keep])
        uv_parts.append(comp.uvs[tris_uv])
        v_parts.append(tris_v)
        label_parts.append(np.full(len(tris_v), k))
    tri_uv = np.concatenate(uv_parts)
    tri_v = np.concatenate(v_parts)
    labels = np.concatenate(label_parts)
    px = np.stack([tri_uv[..., 0] * width, (1.0 - tri_uv[..., 1]) * height], -1)
    tri_img, bary_img = rasterize(px, height, width)
    covered = tri_img >= 0
    if gutter > 0:
        dist, (ny, nx) = ndimage.distance_transform_edt(~covered, return_indices=True)
        gy, gx = np.nonzero(~covered & (dist <= gutter))
        gtri = tri_img[ny[gy, gx], nx[gy, gx]]
        tri_img[gy, gx] = gtri
        centres = np.stack([gx + 0.5, gy + 0.5], 1).astype(np.float64)
        bary_img[gy, gx] = closest_barycentric(centres, px[gtri]).astype(np.float32)
    flat = tri_img.ravel()
    index = np.nonzero(flat >= 0)[0]
    tri = flat[index]
    bary = bary_img.reshape(-1, 3)[index].astype(np.float64)
    positions = np.einsum("nk,nkc->nc", bary, model.neutral[tri_v[tri]])
    return _Layout(height=height, width=width, index=index, positions=positions, label=labels[tri])


def _scatter(layout: _Layout, values: np.ndarray, fill) -> np.ndarray:
    img = np.empty((layout.height * layout.width, values.shape[1]), dtype=np.float64)
    img[:] = fill
    img[layout.index] = values
    return img.reshape(layout.height, layout.width, values.shape[1])


def _to8(img: np.ndarray) -> np.ndarray:
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)


def _value_noise(points: np.ndarray, cell_mm: float, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [-1, 1] at points (N, 3): trilinear over a hashed lattice."""
    q = points / cell_mm
    base = np.floor(q).astype(np.int64)
    f = q - base
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(points))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                c = base + [dx, dy, dz]
                h = (c[:, 0] * 73856093) ^ (c[:, 1] * 19349663) ^ (c[:, 2] * 83492791) ^ (seed * 2654435761)  # type: ignore[operator]  # int64 lattice
                h = (h ^ (h >> 13)) * 1274126177
                val = ((h >> 8) & 0xFFFF) / 32767.5 - 1.0
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out += w * val
    return out


# --------------------------------------------------------------------------- eyes


PUPIL_FRACTION = 0.3  # pupil radius / iris radius (moderate light)
N_FIBRES, N_CRYPTS = 16, 24  # pattern banks painted once; an item mixes them


@dataclass(frozen=True, eq=False)
class _EyeGeometry:
    """Item-independent fields of the eyes map (left eyeball; the right shares its UVs)."""

    layout: _Layout
    collar: np.ndarray  # (M, 1) inner-zone weight
    ring: np.ndarray  # (M, 1) limbal ring profile
    to_sclera: np.ndarray  # (M, 1) blend into the sclera past the limbus
    pupil: np.ndarray  # (M, 1) pupil weight
    fibres: np.ndarray  # (N_FIBRES, M) float32 radial streak patterns
    crypts: np.ndarray  # (N_CRYPTS, M) float32 crypt blobs
    shade_img: np.ndarray  # (H * W,) float32 sclera shading over the whole image (1 off the islands)
    vessel_px: np.ndarray  # image pixels with a vessel, and their weights (V, 1) float32
    vessel_w: np.ndarray
    k_px: np.ndarray  # (M,) image pixels that show iris / pupil
    dark_px: np.ndarray  # image pixels of the iris mesh's inner shell (painted as pupil)


@_built_once
@_kept_on_disk(_EyeGeometry)
def _eye_geometry(model: InteriorModel, px: int) -> _EyeGeometry:
    name = "eyeball_left"
    comp = model.component(name)
    i0, i1 = IRIS_POLYS[name]
    layout = _layout(model, ((name, (comp.poly_index[0], i0 - 1)), (name, (i0, i1))), px, 2 * px)
    c, a = model.eye_centres["left"], model.eye_axes["left"]
    e1 = np.cross(a, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    d = layout.positions - c
    along = d @ a
    radial = d - along[:, None] * a
    r_axis = np.linalg.norm(radial, axis=1)
    phi = np.arctan2(radial @ e2, radial @ e1)
    dist_c = np.linalg.norm(d, axis=1)
    # The iris disc: iris vertices in front of the sclera's ball; its rim sets the iris radius.
    iris_verts = np.unique(comp.polys[comp.poly_index >= i0])
    iris_verts = iris_verts[iris_verts >= 0]
    sclera_verts = np.unique(comp.polys[comp.poly_index < i0])
    xs = model.neutral[sclera_verts] - c
    ball = float(np.median(np.linalg.norm(xs, axis=1)[xs @ a < 0]))  # behind the cornea
    xi = model.neutral[iris_verts] - c
    disc = (np.linalg.norm(xi, axis=1) > ball) & (xi @ a > 0)
    ri = np.linalg.norm(xi[disc] - (xi[disc] @ a)[:, None] * a, axis=1)
    iris_mm = float(np.percentile(ri, 99)) * 0.92
    pupil_mm = PUPIL_FRACTION * iris_mm
    front = along > 0
    dark = (layout.label == 1) & (dist_c < ball - 0.3)
    shows_iris = front & (r_axis < iris_mm + 0.8) & ~dark
    # Sclera: a little darker away from the limbus; a few fine vessels running in from the
    # corners (horizontal), fading before the limbus; fixed per kit (the item scales them).
    rng = np.random.default_rng(12345)
    t = np.clip((r_axis - iris_mm) / 7.0, 0, 1)  # 0 at the limbus, 1 about 7 mm out
    vessel = np.zeros(len(r_axis))
    for _ in range(14):
        phi0 = rng.choice([0.0, np.pi]) + rng.normal(0, 0.45)
        wave, amp, width = rng.uniform(1.0, 2.5), rng.uniform(0.03, 0.1), rng.uniform(0.008, 0.018)
        centre = phi0 + amp * np.sin(wave * t * np.pi + rng.uniform(0, 2 * np.pi))
        dphi = np.mod(phi - centre + np.pi, 2 * np.pi) - np.pi
        start = rng.uniform(0.15, 0.5)  # vessels fade in from this far out
        fade = np.clip((t - start * 0.3) * 3, 0, 1)
        vessel += np.exp(-((dphi / (width * (0.5 + t))) ** 2)) * fade * rng.uniform(0.3, 0.8)
    vessel = np.clip(vessel, 0, 1) * (front & ~shows_iris & (layout.label == 0))
    shade = np.clip(1.0 - 0.12 * t, 0.8, 1.0)
    shade_img = np.ones(layout.height * layout.width, np.float32)
    shade_img[layout.index] = shade
    has_vessel = vessel > 0.01
    # Iris fields.
    k = np.nonzero(shows_iris)[0]
    r, ph = r_axis[k], phi[k]
    rho = np.clip((r - pupil_mm) / (iris_mm - pupil_mm), 0.0, 1.0)
    fibres = np.stack([np.cos(m * ph + rng.uniform(0, 2 * np.pi) + rng.uniform(-3, 3) * rho)
                       for m in rng.integers(18, 90, N_FIBRES)]).astype(np.float32)
    crypts = []
    for _ in range(N_CRYPTS):
        p0, r0 = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 0.85)
        dphi = np.mod(ph - p0 + np.pi, 2 * np.pi) - np.pi
        crypts.append(np.exp(-((dphi / rng.uniform(0.08, 0.16)) ** 2 + ((rho - r0) / 0.08) ** 2)))
    geo = _EyeGeometry(
        layout=layout,
        collar=np.clip(1.0 - (rho - 0.3) / 0.12, 0.0, 1.0)[:, None].astype(np.float32),
        ring=np.exp(-(((r - iris_mm) / 0.55) ** 2))[:, None].astype(np.float32),
        to_sclera=np.clip((r - iris_mm) / 0.6, 0.0, 1.0)[:, None].astype(np.float32),
        pupil=np.clip((pupil_mm + 0.15 - r) / 0.3, 0.0, 1.0)[:, None].astype(np.float32),
        fibres=fibres / 4.0, crypts=np.stack(crypts).astype(np.float32),
        shade_img=shade_img, vessel_px=layout.index[has_vessel], vessel_w=vessel[has_vessel, None].astype(np.float32),
        k_px=layout.index[k], dark_px=layout.index[dark],
    )
    for arr in (geo.collar, geo.ring, geo.to_sclera, geo.pupil, geo.fibres, geo.crypts, geo.shade_img,
                geo.vessel_px, geo.vessel_w, geo.k_px, geo.dark_px):
        arr.flags.writeable = False
    return geo


def eyes_image(model: InteriorModel, look: InteriorLook, px: int = EYES_PX) -> np.ndarray:
    """(px, 2 px, 3) uint8 sRGB: sclera (left half) and iris (right half) of both eyes.

    The iris is painted where the surface lies in front of the iris disc, on the sclera's
    corneal bulge as well as on the iris mesh, so the eye looks right with an opaque cornea.

    Every texel is a mix of five colours (sclera tint, vessel, iris, collarette, pupil), so the
    item's scalars go into five weight fields and one (texels x 5) @ (5 x 3) product paints the
    image: a quarter of the time of blending colour images step by step."""
    g = _eye_geometry(model, int(px))
    f32 = np.float32
    w = np.zeros((5, g.layout.height * g.layout.width), f32)  # tint, vessel, iris, collarette, pupil
    w[0] = g.shade_img
    v = g.vessel_w[:, 0] * f32(0.6 * look.vessels)
    w[0, g.vessel_px] *= 1 - v
    w[1, g.vessel_px] = v
    rng = np.random.default_rng(look.pattern_seed)
    fib = (rng.uniform(0.2, 1.0, N_FIBRES) * rng.choice([-1.0, 1.0], N_FIBRES)).astype(f32) @ g.fibres
    crypt = (rng.random(N_CRYPTS) < 0.3).astype(f32) @ g.crypts
    # iris colour = (iris (1 - collar) + collarette collar) x fibre / crypt texture x limbal ring,
    # blended into the sclera (itself darkened by the ring) past the limbus, then into the pupil.
    ring = g.ring[:, 0] * f32(look.limbal_ring)
    ts, pupil = g.to_sclera[:, 0], g.pupil[:, 0]
    own = (1.0 + f32(0.28) * fib - f32(0.25) * np.minimum(crypt, 1)) * (1 - ring) * (1 - ts) * (1 - pupil)
    collar = g.collar[:, 0]
    w[0, g.k_px] = g.shade_img[g.k_px] * (1 - ring * f32(0.6)) * ts * (1 - pupil)
    w[2, g.k_px] = own * (1 - collar)
    w[3, g.k_px] = own * collar
    w[4, g.k_px] = pupil
    w[:, g.dark_px] = 0.0
    w[4, g.dark_px] = 1.0
    colours = np.stack([np.asarray(look.sclera_tint), VESSEL_RGB, np.asarray(look.iris_rgb),
                        np.asarray(look.collarette_rgb), PUPIL_RGB]).astype(f32)
    img = w.T @ (colours * f32(255))
    img += f32(0.5)
    return np.clip(img, 0, 255).astype(np.uint8).reshape(g.layout.height, g.layout.width, 3)


# --------------------------------------------------------------------------- static maps


@_built_once
def teeth_gums_image(model: InteriorModel, px: int = STATIC_PX["teeth_gums"]) -> np.ndarray:
    """(px, 2 px, 3) uint8: gums and tongue (left), teeth (right). Gums are pinker within 3 mm
    of a tooth, the tongue and floor redder, both darker towards the throat; enamel is whiter
    away from the gum line, yellower at the neck."""
    lay = _layout(model, (("gums_tongue", None), ("teeth_upper", None), ("teeth_lower", None)), px, 2 * px)
    n = model.neutral
    g0, g1 = model.component("gums_tongue").vertex_range
    t0, t1 = model.component("teeth_upper").vertex_range[0], model.component("teeth_lower").vertex_range[1]
    d_tooth, _ = cKDTree(n[t0 : t1 + 1]).query(lay.positions)
    d_gum, _ = cKDTree(n[g0 : g1 + 1]).query(lay.positions)
    is_gum = lay.label == 0
    noise = _value_noise(lay.positions, 1.2, 1) * 0.5 + _value_noise(lay.positions, 0.35, 2) * 0.5
    gum_mix = np.clip((d_tooth - 2.0) / 4.0, 0.0, 1.0)[:, None]
    mouth = n[g0 : g1 + 1]
    z_front, z_back = np.percentile(mouth[:, 2], 95), np.percentile(mouth[:, 2], 5)
    depth = np.clip((z_front - lay.positions[:, 2]) / max(z_front - z_back, 1e-6), 0.0, 1.0)[:, None]
    gums = (GUM_RGB * (1 - gum_mix) + TONGUE_RGB * gum_mix) * (1 - 0.45 * depth) * (1 + 0.06 * noise[:, None])
    crown = np.clip((d_gum - 0.4) / 4.5, 0.0, 1.0)[:, None]
    teeth = (TOOTH_NECK_RGB * (1 - crown) + ENAMEL_RGB * crown) * (1 + 0.025 * noise[:, None])
    colour = np.where(is_gum[:, None], gums, teeth)
    img = _to8(_scatter(lay, colour, 0.5))
    img.flags.writeable = False
    return img


@_built_once
def sockets_image(model: InteriorModel, px: int = STATIC_PX["sockets"]) -> np.ndarray:
    """(px, px, 3) uint8: mouth socket mucosa darkening with depth behind the lips (throat
    dark), eye sockets a conjunctiva pink darkening behind the eyelid margin."""
    lay = _layout(model, (("mouth_socket", None), ("eye_socket_left", None), ("eye_socket_right", None)), px, px)
    out = np.zeros((len(lay.index), 3))
    for k, (name, rgb, fade_mm) in enumerate((("mouth_socket", MUCOSA_RGB, 14.0),
                                              ("eye_socket_left", CONJUNCTIVA_RGB, 5.0),
                                              ("eye_socket_right", CONJUNCTIVA_RGB, 5.0))):
        polys = model.component(name).polys
        seam = np.unique(polys[(polys >= 0) & (polys < kit.SKIN_VERTS)])
        sel = lay.label == k
        d, _ = cKDTree(model.neutral[seam]).query(lay.positions[sel])
        f = np.exp(-d / fade_mm)[:, None]
        out[sel] = rgb * f + THROAT_RGB * (1 - f)
    img = _to8(_scatter(lay, out, 0.1))
    img.flags.writeable = False
    return img


@_built_once
def eye_occlusion_image(model: InteriorModel, px: int = STATIC_PX["eye_occlusion"]) -> np.ndarray:
    """(px, px, 4) uint8: a dark film whose alpha falls off away from the eyelids (the contact
    shadow a real lid casts on the eye)."""
    lay = _layout(model, (("eye_occlusion_left", None),), px, px)
    d, _ = cKDTree(model.neutral[: kit.SKIN_VERTS]).query(lay.positions)
    alpha = 0.75 * np.exp(-((d / 1.2) ** 2))
    rgba = np.concatenate([np.tile([0.06, 0.03, 0.03], (len(d), 1)), alpha[:, None]], 1)
    img = _to8(_scatter(lay, rgba, [0.06, 0.03, 0.03, 0.0]))
    img.flags.writeable = False
    return img


@functools.lru_cache(maxsize=4)
def _cards(comp) -> list[np.ndarray]:
    """Polygon index lists of the connected pieces (lash cards) of a component."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    polys = comp.polys
    f = np.repeat(np.arange(len(polys)), 4)
    v = polys.ravel()
    ok = v >= 0
    a = sp.coo_matrix((np.ones(ok.sum()), (f[ok], v[ok]))).tocsr()
    n, label = connected_components(a @ a.T, directed=False)
    return [np.nonzero(label == k)[0] for k in range(n)]


def eyelashes_image(model: InteriorModel, px: int = STATIC_PX["eyelashes"]) -> np.ndarray:
    """(px, px, 4) uint8: lash strands on the kit's 12 lash cards, white (the lash colour is the
    material's factor) with alpha; roots along the card edge nearest the eyelid."""
    img = np.zeros((px, px, 4))
    img[..., :3] = 1.0
    rng = np.random.default_rng(2024)
    skin_tree = cKDTree(model.neutral[: kit.SKIN_VERTS])
    for name in ("eyelashes_right", "eyelashes_left"):
        comp = model.component(name)
        cards = _cards(comp)
        for polys_of_card in cards:
            pu = comp.poly_uvs[polys_of_card]
            pv = comp.polys[polys_of_card]
            corner = pu >= 0
            uv = comp.uvs[pu[corner]]
            d_skin, _ = skin_tree.query(model.neutral[pv[corner]])
            (u0, v0), (u1, v1) = uv.min(0), uv.max(0)
            top = uv[:, 1] > (v0 + v1) / 2
            root_top = d_skin[top].mean() < d_skin[~top].mean()
            reach = d_skin.max()
            x0, x1 = int(np.floor(u0 * px)), int(np.ceil(u1 * px))
            y0, y1 = int(np.floor((1 - v1) * px)), int(np.ceil((1 - v0) * px))
            hh, ww = y1 - y0, x1 - x0
            if hh < 2 or ww < 2:
                continue
            yy, xx = np.mgrid[0:hh, 0:ww]
            s = (xx + 0.5) / ww
            t = (yy + 0.5) / hh if root_top else 1 - (yy + 0.5) / hh  # 0 root .. 1 card's far edge
            alpha = np.zeros((hh, ww))
            count = int(40 + 25 * min(reach, 8.0))  # longer (upper) lashes: denser cards
            for _ in range(count):
                s0 = rng.uniform(0.02, 0.98)
                length = rng.uniform(0.55, 1.0)
                slant = rng.normal(0.0, 0.03)
                curl = rng.normal(0.0, 0.02)
                width = rng.uniform(0.6, 1.1) / ww  # in s units: about a pixel
                gain = rng.uniform(0.7, 1.0)
                # Only the columns within 6 widths of the strand's path: beyond, exp(-36) is 0 in 8 bits.
                reach_s = abs(slant) + abs(curl) + 6 * width
                c0 = max(int(np.floor((s0 - reach_s) * ww - 0.5)), 0)
                c1 = min(int(np.ceil((s0 + reach_s) * ww + 0.5)) + 1, ww)
                if c1 <= c0:
                    continue
                sb, tb = s[:, c0:c1], t[:, c0:c1]
                centre = s0 + slant * tb + curl * tb * tb
                w_t = width * (1.0 - 0.65 * np.clip(tb / length, 0, 1))
                a = np.exp(-(((sb - centre) / w_t) ** 2)) * (tb <= length) * np.clip((length - tb) / 0.1, 0, 1)
                np.maximum(alpha[:, c0:c1], a * gain, out=alpha[:, c0:c1])
            shade = 1.0 - 0.25 * t  # tips a little lighter in alpha, darker roots
            img[y0:y1, x0:x1, 3] = np.maximum(img[y0:y1, x0:x1, 3], alpha * shade)
    out = _to8(img)
    out.flags.writeable = False
    return out


# --------------------------------------------------------------------------- PNG and materials


@functools.lru_cache(maxsize=8)
@single_threaded
@_kept_on_disk(bytes)
def _static_png(model: InteriorModel, which: str, px: int) -> bytes:
    image = {"teeth_gums": teeth_gums_image, "sockets": sockets_image, "eye_occlusion": eye_occlusion_image,
             "eyelashes": eyelashes_image}[which](model, px)
    return png_bytes(image)


def interior_materials(model: InteriorModel, seed: int, index: int, *, eyes_px: int = EYES_PX,
                       static_px: dict | None = None, look: InteriorLook | None = None) -> list:
    """The interior's materials (facegen.core.head.Material) for item (seed, index).

    The skin's material is the writer's (from the albedo); these are ``sockets``,
    ``teeth_gums``, ``eyes``, ``lacrimal_fluid``, ``eye_blend``, ``eye_occlusion``,
    ``eyelashes``. Only the eyes map is painted per item (``eyes_px`` high, twice as wide); the
    others are painted and PNG-encoded once per (kit, size) (``static_px`` overrides STATIC_PX).
    The teeth shade and the lash colour are per-item factors (baseColorFactor / Kd).
    """
    look = look or sample_look(seed, index)
    px = {**STATIC_PX, **(static_px or {})}
    shade = tuple(float(x) for x in look.teeth_shade) + (1.0,)
    eyes = eyes_image(model, look, eyes_px)
    eyes.flags.writeable = False
    return [
        Material("sockets", texture_png=_static_png(model, "sockets", px["sockets"]), roughness=0.5, double_sided=True),
        Material("teeth_gums", texture_png=_static_png(model, "teeth_gums", px["teeth_gums"]), base_color=shade,
                 roughness=0.3),
        Material("eyes", texture_png=png_bytes(eyes, level=EYES_PNG_LEVEL), image=eyes, roughness=0.08),
        Material("lacrimal_fluid", base_color=(0.92, 0.92, 0.95, 0.18), roughness=0.05, alpha_mode="BLEND",
                 double_sided=True),
        Material("eye_blend", base_color=(0.72, 0.50, 0.46, 0.3), roughness=0.5, alpha_mode="BLEND",
                 double_sided=True),
        Material("eye_occlusion", texture_png=_static_png(model, "eye_occlusion", px["eye_occlusion"]), roughness=0.9,
                 alpha_mode="BLEND", double_sided=True),
        Material("eyelashes", texture_png=_static_png(model, "eyelashes", px["eyelashes"]),
                 base_color=tuple(float(x) for x in look.lash_rgb) + (1.0,), roughness=0.7, alpha_mode="BLEND",
                 double_sided=True),
    ]
