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
        return _value_noise((rot.T / np.float32(spacing_mm)) @ points, offset=offset)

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


_CHUNK = 32768  # points per block: a block's temporaries stay in the core's cache

@functools.lru_cache(maxsize=1)
def _corner_views() -> tuple[np.ndarray, ...]:
    """The lattice seen from each of a cell's eight corners: ``views[k].take(a)`` is the value at
    corner k of the cell with flat index ``a`` (offsets 0, x, y, x+y, z, x+z, y+z, x+y+z), so a
    lookup needs no index arithmetic."""
    table = _lattice()
    sy = _LATTICE + 1
    sx = sy * sy
    return tuple(table[o:] for o in (0, sx, sy, sx + sy, 1, sx + 1, sy + 1, sx + sy + 1))


def _value_noise(p: np.ndarray, offset: np.ndarray | None = None, divisor: np.ndarray | None = None) -> np.ndarray:
    """Trilinear value noise with smoothstep fade on the periodic lattice. p: (3, N) float32 in
    lattice units (``p / divisor + offset`` with those given, (3,) float32 each) -> (N,) float32.

    Evaluated in blocks of _CHUNK points, every point on its own, so a value does not depend on
    the blocking or on which other points are evaluated with it.
    """
    views = _corner_views()
    n = p.shape[1]
    out = np.empty(n, dtype=np.float32)
    sy = _LATTICE + 1
    sx = sy * sy

    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        q = p[:, s:e]
        if divisor is not None:
            q = q / divisor[:, None]
        if offset is not None:
            q = q + offset[:, None]
        cell = np.floor(q)
        f = q - cell
        f *= f * (3.0 - 2.0 * f)
        i = cell.astype(np.int32)
        i &= _LATTICE - 1
        a32 = i[0] * sx
        a32 += i[1] * sy
        a32 += i[2]
        a = a32.astype(np.intp)
        fx, fy, fz = f[0], f[1], f[2]
        v00 = views[0].take(a)
        v00 += (views[1].take(a) - v00) * fx
        v10 = views[2].take(a)
        v10 += (views[3].take(a) - v10) * fx
        v01 = views[4].take(a)
        v01 += (views[5].take(a) - v01) * fx
        v11 = views[6].take(a)
        v11 += (views[7].take(a) - v11) * fx
        v00 += (v10 - v00) * fy
        v01 += (v11 - v01) * fy
        v00 += (v01 - v00) * fz
        out[s:e] = v00
    return out


def smoothstep(lo, hi, x):
    """Hermite ramp of x from 0 at ``lo`` to 1 at ``hi`` (falling when lo > hi), clamped."""
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def detail_weight(spacing_mm: float, texel_mm: np.ndarray) -> np.ndarray:
    """Anti-aliasing weight of a noise octave: 0 below 1 texel per lattice cell, 1 from 2 up."""
    return np.clip(np.float32(spacing_mm) / texel_mm - 1.0, 0.0, 1.0)
