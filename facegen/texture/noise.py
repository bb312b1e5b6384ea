"""Smooth value noise on the head's surface, and the ramps that shape and band-limit its fields.

Noise is a function of the 3D surface point, never of UV position, so a field is continuous
across UV seams wherever the surface is.
"""

from __future__ import annotations

import functools

import numpy as np

_LATTICE = 64  # lattice cells per period along each axis


@functools.lru_cache(maxsize=1)
def _lattice() -> np.ndarray:
    """A fixed periodic 64^3 table of uniform values in [-1, 1], padded to 65^3 so a cell's far
    corners need no wrap-around; flat float32. Items differ by their fields' rotation and offset."""
    base = np.random.default_rng(0x5EED).uniform(-1, 1, (_LATTICE,) * 3).astype(np.float32)
    return np.pad(base, ((0, 1),) * 3, mode="wrap").ravel()


class SurfaceNoise:
    """Smooth 3D value noise with one random rotation and offset per named field.

    ``noise(name, positions, spacing_mm)`` returns (N,) float32, roughly in [-1, 1] (standard
    deviation about 0.37), with lattice spacing ``spacing_mm``. It is a function of 3D position
    only, hence identical on both sides of a UV seam. Fields are keyed by name so that adding a
    field never changes another.
    """

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def _frame(self, name: str):
        if name not in self._frames:
            key = int.from_bytes(name.encode()[:16].ljust(16, b"\0"), "little")
            rng = np.random.default_rng([self.seed, key])
            q, r = np.linalg.qr(rng.standard_normal((3, 3)))
            q = q * np.sign(np.diag(r))
            self._frames[name] = (q.astype(np.float32), rng.uniform(0, _LATTICE, 3).astype(np.float32))
        return self._frames[name]

    def __call__(self, name: str, points: np.ndarray, spacing_mm: float) -> np.ndarray:
        """Noise at points (3, N) float32 mm (coordinates in rows) -> (N,) float32."""
        rot, offset = self._frame(name)
        return _value_noise(points, offset=offset, rotation=rot.T / np.float32(spacing_mm))

    def stretched(self, name: str, points: np.ndarray, spacing_xyz_mm) -> np.ndarray:
        """Noise with a lattice spacing per template axis (no rotation), points (3, N) -> (N,)."""
        _, offset = self._frame(name)
        return _value_noise(points, offset=offset, divisor=np.asarray(spacing_xyz_mm, dtype=np.float32))

    def fbm(self, name: str, points: np.ndarray, spacing_mm: float, octaves: int) -> np.ndarray:
        """Sum of octaves at spacing, spacing / 2, ...; amplitudes halve; points (3, N) -> (N,) float32."""
        total = np.zeros(points.shape[1], dtype=np.float32)
        amp, norm = 1.0, 0.0
        for k in range(octaves):
            total += np.float32(amp) * self(f"{name}{k}", points, spacing_mm / 2 ** k)
            norm += amp * amp
            amp *= 0.5
        return total / np.float32(np.sqrt(norm))


_CHUNK = 8192  # points per block: a block's temporaries (about 0.5 MB) stay in the core's L2 cache


@functools.lru_cache(maxsize=1)
def _corner_views() -> tuple[np.ndarray, ...]:
    """The lattice seen from each of a cell's eight corners: ``views[k].take(a)`` is the value at
    corner k of the cell with flat index ``a``, so a lookup needs no index arithmetic. Offsets
    0, z, y, y+z (the near ends of the cell's four x-edges), then + x of each (their far ends).
    Views of one table, not copies, so that it stays in cache."""
    table = _lattice()
    sy = _LATTICE + 1
    sx = sy * sy
    near = (0, 1, sy, sy + 1)
    return tuple(table[o:] for o in near) + tuple(table[o + sx:] for o in near)


def _value_noise(p: np.ndarray, offset: np.ndarray | None = None, divisor: np.ndarray | None = None,
                 rotation: np.ndarray | None = None) -> np.ndarray:
    """Trilinear value noise with smoothstep fade on the periodic lattice. p: (3, N) float32 in
    lattice units (``rotation @ p``, ``p / divisor``, ``+ offset`` with those given: (3, 3) and
    (3,) float32) -> (N,) float32.

    Evaluated in blocks of _CHUNK points, every point on its own, so a value does not depend on
    the blocking or on which other points are evaluated with it (the rotation is a BLAS product
    per block: a column of a product does not depend on the other columns, as the painter's
    noise on subsets of texels relied on before). The float32 operations are those of the
    straightforward lookup (tests/test_procedural_speed_equivalence.py), written into buffers
    reused from block to block, the four x-edges (then the two y-edges) of a cell in one call
    each: fewer temporaries and numpy calls.
    """
    given = [a for a in (p, offset, divisor, rotation) if a is not None]
    if np.result_type(*given) != np.float32:  # the buffers are float32: other types would round differently
        raise TypeError(f"value noise takes float32 points and transforms, got {[a.dtype for a in given]}")
    views = _corner_views()
    n = p.shape[1]
    out = np.empty(n, dtype=np.float32)
    sy = _LATTICE + 1
    sx = sy * sy
    m = min(n, _CHUNK)
    q_buf, cell_buf, f_buf, t_buf = (np.empty((3, m), dtype=np.float32) for _ in range(4))
    near_buf, far_buf = np.empty((4, m), dtype=np.float32), np.empty((4, m), dtype=np.float32)

    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        k = e - s
        q = p[:, s:e]
        if rotation is not None:
            q = np.matmul(rotation, q, out=q_buf[:, :k])
        if divisor is not None:
            q = np.divide(q, divisor[:, None], out=q_buf[:, :k])
        if offset is not None:
            q = np.add(q, offset[:, None], out=q_buf[:, :k])
        cell = np.floor(q, out=cell_buf[:, :k])
        f = np.subtract(q, cell, out=f_buf[:, :k])
        t = np.multiply(f, 2.0, out=t_buf[:, :k])  # f *= f * (3 - 2 f)
        t = np.subtract(3.0, t, out=t)
        t = np.multiply(f, t, out=t)
        f *= t
        i = cell.astype(np.int32)  # (int32 throughout: mixed-type ufuncs are slower)
        i &= _LATTICE - 1
        a32 = i[0] * sx
        a32 += i[1] * sy
        a32 += i[2]
        a = a32.astype(np.intp)
        v, w = near_buf[:, :k], far_buf[:, :k]
        for j in range(4):
            # mode="wrap" (the indices are in range) spares take its buffered copy of ``out``.
            views[j].take(a, out=v[j], mode="wrap")
            views[4 + j].take(a, out=w[j], mode="wrap")
        # Rows v00, v01, v10, v11 (by y, z): v += (far - near) fx along x, then the pairs
        # (v00, v01) += ((v10, v11) - (v00, v01)) fy along y, then v00 += (v01 - v00) fz.
        w -= v
        w *= f[0]
        v += w
        dy = np.subtract(v[2:], v[:2], out=w[:2])
        dy *= f[1]
        v[:2] += dy
        dz = np.subtract(v[1], v[0], out=w[0])
        dz *= f[2]
        np.add(v[0], dz, out=out[s:e])
    return out


def smoothstep(lo, hi, x, out: np.ndarray | None = None):
    """Hermite ramp of x from 0 at ``lo`` to 1 at ``hi`` (falling when lo > hi), clamped.

    ``t * t * (3 - 2 t)`` of ``t = clip((x - lo) / (hi - lo), 0, 1)``; for arrays the same float
    operations in place, with one temporary instead of five, and into ``out`` if given (an
    array of the result's shape and dtype; it may be ``x``).
    """
    span = hi - lo
    dtype = np.result_type(x, lo, span)
    shape = np.broadcast_shapes(np.shape(x), np.shape(lo), np.shape(span))
    if out is not None and (out.dtype != dtype or out.shape != shape):
        raise ValueError(f"smoothstep: out must be {dtype} {shape}, got {out.dtype} {out.shape}")
    if not shape or np.result_type(x, lo) != dtype or np.broadcast_shapes(np.shape(x), np.shape(lo)) != shape:
        t = np.clip((x - lo) / span, 0.0, 1.0)  # scalars, or x - lo of another dtype or shape
        result = t * t * (3.0 - 2.0 * t)
        if out is None:
            return result
        out[...] = result
        return out
    t = np.subtract(x, lo, out=out)
    np.divide(t, span, out=t)
    np.clip(t, 0.0, 1.0, out=t)
    rise = np.multiply(t, 2.0)
    np.subtract(3.0, rise, out=rise)
    t *= t
    t *= rise
    return t


def detail_weight(spacing_mm: float, texel_mm: np.ndarray) -> np.ndarray:
    """Anti-aliasing weight of a noise octave: 0 below 1 texel per lattice cell, 1 from 2 up."""
    return np.clip(np.float32(spacing_mm) / texel_mm - 1.0, 0.0, 1.0)
