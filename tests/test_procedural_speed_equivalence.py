"""Issue 20: the fast procedural painter paints the bytes the albedo sets were painted with.

The painter was made about 4x faster (per-size plans, blocked noise and lookups, planar colour);
every float operation stays the same, so its maps are byte-identical to the painter before:
GOLDEN holds hashes of maps made by that painter (64, 128 px: no coarse fields; 320 px: the
coarse fields upsampled). The building blocks are also checked against straightforward
re-implementations of what they replaced, and an item's independence of what was painted
before it (its caches) is checked directly.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from facegen.texture import procedural
from facegen.texture.noise import _CHUNK, _LATTICE, _lattice, _value_noise
from facegen.texture.params import AlbedoOptions
from facegen.texture.pixels import _srgb8_reference, _srgb8_steps, from_srgb8, to_srgb8
from facegen.texture.skin import SkinLUT, srgb_to_linear
from facegen.texture.surface import texel_surface

RICH = AlbedoOptions(beard_probability=1.0, freckle_probability=1.0, grey_probability=0.5, mole_rate=6.0)

# (tile_px, seed, index, options) -> sha256[:24] of the float32 atlas and of its to_srgb8 bytes,
# made by the painter before issue 20 (facegen/texture/procedural.py as of data/albedo300).
GOLDEN = {
    (64, 0, 0, None): ("d11afd378591c4c8fdb80ebd", "89b54ea6e44aac8bcdf6be3d"),
    (64, 0, 1, None): ("2ca7cd43ac394aaf2738d23b", "a98ab486fb391eb4d2f667fe"),
    (64, 5, 2, "rich"): ("0f94695e7cdb4cb492329b0f", "f3272d513c29d73418efa465"),
    (128, 0, 3, None): ("814552dc066b8f51202a98e5", "e90a25ce9fa0cf895c5c7862"),
    (128, 5, 2, "rich"): ("df8c145281407d919a9552c0", "3676dd986b8e6b97d20ed25b"),
    (320, 0, 1, None): ("aa94e7daebe1e1f12dce2a5c", "efdaa1b83be75617c3722c7f"),
    (320, 5, 2, "rich"): ("da457f584356c48937687a65", "451b8b8c4dd650ccec1769b0"),
}


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:24]


@pytest.mark.parametrize("key", list(GOLDEN), ids=[f"{t}px-s{s}-i{i}-{o or 'default'}" for t, s, i, o in GOLDEN])
def test_maps_are_the_bytes_of_the_painter_before(template, key):
    tile, seed, index, tag = key
    img = procedural.make_albedo(template, seed, index, tile, RICH if tag else AlbedoOptions())
    assert img.dtype == np.float32 and img.shape == (tile, 2 * tile, 3)
    assert (_sha(img), _sha(to_srgb8(img))) == GOLDEN[key]


def test_an_item_depends_only_on_seed_and_index(template):
    """Whatever was painted before, in whatever order, with cold or warm caches: same bytes."""
    forward = [procedural.make_albedo(template, 3, i, 64) for i in range(3)]
    backward = [procedural.make_albedo(template, 3, i, 64) for i in reversed(range(3))][::-1]
    procedural._painter_plan.cache_clear()
    cold = procedural.make_albedo(template, 3, 1, 64)
    timed: dict[str, float] = {}
    with_timings = procedural.make_albedo(template, 3, 1, 64, timings=timed)
    for a, b in zip(forward, backward):
        assert np.array_equal(a, b)
    assert np.array_equal(cold, forward[1]) and np.array_equal(with_timings, forward[1])
    assert set(timed) <= set(procedural.STAGES) and all(v >= 0 for v in timed.values())


def _reference_value_noise(p: np.ndarray) -> np.ndarray:
    """The lookup the blocked one replaced: index arithmetic per corner on the padded table."""
    table = _lattice()
    cell = np.floor(p)
    f = p - cell
    f *= f * (3.0 - 2.0 * f)
    i = cell.astype(np.int32)
    i &= _LATTICE - 1
    sy = _LATTICE + 1
    sx = sy * sy
    a = i[0] * sx + i[1] * sy + i[2]
    fx, fy, fz = f
    v00 = table.take(a)
    v00 += (table.take(a + sx) - v00) * fx
    v10 = table.take(a + sy)
    v10 += (table.take(a + (sx + sy)) - v10) * fx
    v01 = table.take(a + 1)
    v01 += (table.take(a + (sx + 1)) - v01) * fx
    v11 = table.take(a + (sy + 1))
    v11 += (table.take(a + (sx + sy + 1)) - v11) * fx
    v00 += (v10 - v00) * fy
    v01 += (v11 - v01) * fy
    v00 += (v01 - v00) * fz
    return v00


def test_value_noise_is_the_straightforward_lookup_across_blocks():
    rng = np.random.default_rng(1)
    p = rng.uniform(-300, 300, (3, 2 * _CHUNK + 17)).astype(np.float32)
    offset = rng.uniform(0, _LATTICE, 3).astype(np.float32)
    divisor = np.array([0.5, 5.0, 0.35], dtype=np.float32)
    assert np.array_equal(_value_noise(p), _reference_value_noise(p))
    assert np.array_equal(_value_noise(p, offset=offset), _reference_value_noise(p + offset[:, None]))
    assert np.array_equal(_value_noise(p, offset=offset, divisor=divisor),
                          _reference_value_noise(p / divisor[:, None] + offset[:, None]))


def test_skin_lut_is_the_straightforward_bilinear_lookup():
    lut = SkinLUT(0.8, 0.7)
    rng = np.random.default_rng(2)
    n = 70001
    log_m = rng.uniform(-8, 1, n).astype(np.float32)
    log_h = rng.uniform(-9, 0.5, n).astype(np.float32)
    scale = (lut.size - 1) / (lut.hi - lut.lo)
    last = np.float32(lut.size - 1 - 1e-4)
    fm = np.clip((log_m - np.float32(lut.lo[0])) * np.float32(scale[0]), 0, last)
    fh = np.clip((log_h - np.float32(lut.lo[1])) * np.float32(scale[1]), 0, last)
    im, ih = fm.astype(np.int32), fh.astype(np.int32)
    am, ah = fm - im, fh - ih  # float64, as before
    k = im * lut.size + ih
    ref = np.empty((n, 3), dtype=np.float32)
    for c, plane in enumerate(lut.planes):
        top = plane.take(k)
        top += (plane.take(k + 1) - top) * ah
        bottom = plane.take(k + lut.size)
        bottom += (plane.take(k + lut.size + 1) - bottom) * ah
        top += (bottom - top) * am
        ref[:, c] = top
    assert np.array_equal(lut.lookup_log(log_m, log_h), ref)
    assert np.array_equal(lut.lookup_log_planes(log_m, log_h), ref.T)


def test_upsampling_is_the_bilinear_sum_at_every_texel_and_subset(template):
    surf = texel_surface(template, 320)
    assert surf.coarse is not None and surf.link is not None
    rng = np.random.default_rng(3)
    coarse = rng.uniform(-1, 1, (2, len(surf.coarse.tm.index))).astype(np.float32)
    h, w = surf.coarse.tm.shape
    img = np.zeros((h * w, 2), dtype=np.float32)
    img[surf.coarse.tm.index] = coarse.T
    first, wts = surf.link
    ref = img[first] * wts[0][:, None]
    for k, off in enumerate((1, w, w + 1), start=1):
        ref += img[first + off] * wts[k][:, None]
    assert np.array_equal(surf.upsample_planes(coarse), ref.T)
    sel = np.sort(rng.choice(len(first), 5000, replace=False))
    assert np.array_equal(surf.upsample_planes(coarse, sel), ref[sel].T)
    assert np.array_equal(surf.upsample(coarse.T), ref)


def test_the_gutter_fill_is_the_islands_mean_as_before(template):
    plan = procedural._painter_plan(template, 64, 2)
    tm = plan.surf.tm
    rgb = np.random.default_rng(4).uniform(-0.1, 1.1, (3, len(tm.index))).astype(np.float32)
    clipped = np.clip(rgb, 0.0, 1.0).T
    fill = clipped[tm.inside].mean(0)  # the expression the painter used
    img = procedural._atlas_image(plan, rgb.copy()).reshape(-1, 3)
    assert np.array_equal(img[tm.index], clipped)
    unmapped = np.ones(len(img), dtype=bool)
    unmapped[tm.index] = False
    assert np.array_equal(img[unmapped], np.broadcast_to(fill, (int(unmapped.sum()), 3)))


def test_srgb8_table_gives_the_float64_bytes():
    base, step = _srgb8_steps()
    edges = step[np.isfinite(step)].view(np.uint32).astype(np.int64)
    one = int(np.float32(1.0).view(np.uint32))
    near = np.concatenate([edges + d for d in range(-4, 5)] + [np.arange(0, 4096), np.arange(one - 4096, one + 8)])
    x = np.clip(near, 0, None).astype(np.uint32).view(np.float32)  # incl. values just above 1
    rng = np.random.default_rng(5)
    x = np.concatenate([x, rng.uniform(-0.5, 1.5, 100000).astype(np.float32),
                        np.array([0.0, -0.0, 1.0, np.inf, -np.inf, 1e-45, 0.0031308], dtype=np.float32)])
    assert np.array_equal(to_srgb8(x), _srgb8_reference(x))
    with_nan = x.copy()
    with_nan[7] = np.nan
    with np.errstate(invalid="ignore"):
        assert np.array_equal(to_srgb8(with_nan), _srgb8_reference(with_nan))
    assert np.array_equal(to_srgb8(x.astype(np.float64)), _srgb8_reference(x))
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16, 1)
    assert np.array_equal(from_srgb8(levels), srgb_to_linear(levels / 255.0).astype(np.float32))
