"""A spectral chromophore model of skin and hair colour.

Skin is two Kubelka-Munk layers (the layering of Donner & Jensen 2006, with diffuse
Kubelka-Munk transport in place of their multipole diffusion):

* **epidermis**, thickness ``EPIDERMIS_MM``: melanosome volume fraction ``melanin`` (a blend of
  eumelanin and pheomelanin, ``eumelanin_fraction``) over a bloodless baseline absorption, and
  the skin's reduced scattering. Its reflectance ``R_e`` and transmittance ``T_e`` are the
  Kubelka-Munk values of a finite layer: with ``a = 1 + K/S``, ``b = sqrt(a² - 1)``,
  ``x = b S d``: ``R_e = sinh x / (a sinh x + b cosh x)``, ``T_e = b / (a sinh x + b cosh x)``.
* **dermis**, semi-infinite: blood volume fraction ``hemoglobin`` with oxygen saturation
  ``oxygenation`` over the same baseline, same scattering. Its reflectance is the
  Kubelka-Munk value for an infinitely thick layer, ``R_d = 1 + K/S - sqrt((K/S)² + 2 K/S)``.
* In both, ``K = 2 μa`` and ``S = μs'``. The layers combine with inter-reflections:
  ``R = R_e + T_e² R_d / (1 - R_e R_d)``.

Diffuse albedo ``R(λ)`` is integrated against CIE 1931 colour matching functions under a
6504 K Planckian illuminant (close to D65) and converted to linear sRGB, white-balanced so that
a perfect reflector gives (1, 1, 1). The surface (specular) reflection of about 4 % is not part
of an albedo map and is left out. Over melanin 0.005-0.45 (hemoglobin 0.03) this gives CIELAB
L* from about 80 to 27 and individual typology angles from about +72° to -66°, which spans the
measured range of human skin (very light to dark).

Published curves used (values written out here, no data files):

* melanosome (eumelanin) absorption ``6.6e11 λ^-3.33 cm^-1`` and the skin baseline
  ``0.244 + 85.3 exp(-(λ - 154) / 66.2) cm^-1``: S. L. Jacques, "Skin optics", Oregon Medical
  Laser Center News, 1998;
* pheomelanin ``2.9e15 λ^-4.75`` in the same units as the eumelanin term: C. Donner and
  H. W. Jensen, "A spectral BSSRDF for shading human skin", EGSR 2006;
* oxy- and deoxy-haemoglobin molar extinction, 400-700 nm every 10 nm: S. Prahl, "Tabulated
  molar extinction coefficient for hemoglobin in water" (OMLC, 1999, from W. B. Gratzer and
  N. Kollias), for whole blood at 150 g/L and 64,500 g/mol;
* reduced scattering ``46.0 (λ / 500 nm)^-1.421 cm^-1``: S. L. Jacques, "Optical properties of
  biological tissues: a review", Phys. Med. Biol. 58 (2013), table 2 (skin), used for both
  layers (Jacques' 1998 summary treats epidermal and dermal scattering alike);
* CIE 1931 2° matching functions as the piecewise-Gaussian fit of C. Wyman, P.-P. Sloan and
  P. Shirley, "Simple analytic approximations to the CIE XYZ color matching functions", JCGT
  2(2), 2013;
* hair fibre absorption per unit eumelanin / pheomelanin concentration in linear RGB,
  (0.419, 0.697, 1.37) and (0.187, 0.4, 1.05): E. d'Eon, G. Francois, M. Hill, J. Letteri and
  J.-M. Aubry, "An energy-conserving hair reflectance model", EGSR 2011.

Units: wavelengths in nm, absorption and scattering in mm^-1, thickness in mm; ``melanin`` and
``hemoglobin`` are volume fractions in [0, 1].
"""

from __future__ import annotations

import functools

import numpy as np

WAVELENGTHS_NM = np.arange(400.0, 701.0, 10.0)  # (31,)
EPIDERMIS_MM = 0.08
# The lips' vermilion: a thin, well-perfused epidermis over oxygenated blood (effective values).
LIP_EPIDERMIS_MM = 0.04
LIP_OXYGENATION = 0.95
ILLUMINANT_K = 6504.0

# Prahl's table, cm^-1 / (mol/L), at WAVELENGTHS_NM.
_HBO2 = np.array([
    266232, 466840, 480360, 246072, 102580, 62816, 44480, 33209.2, 26629.2, 23684.4, 20932.8,
    20035.2, 24202.4, 39956.8, 53236, 43016, 32613.2, 44496, 50104, 14400.8, 3200, 1506, 942,
    610, 442, 368, 319.6, 294, 277.6, 276, 290,
])
_HB = np.array([
    223296, 303956, 407560, 528600, 413280, 103292, 23388.8, 16156.4, 14550, 16684, 20035.2,
    25773.6, 31589.6, 39036.4, 46592, 53412, 53788, 45072, 37020, 28324.4, 14677.2, 9443.6,
    6509.6, 5148.8, 4345.2, 3750.12, 3226.56, 2795.12, 2407.92, 2051.96, 1794.28,
])
_BLOOD_MOLAR = 150.0 / 64500.0  # mol/L of haemoglobin in whole blood

XYZ_TO_LINEAR_SRGB = np.array([
    [3.2406, -1.5372, -0.4986],
    [-0.9689, 1.8758, 0.0415],
    [0.0557, -0.2040, 1.0570],
])
# The white point implied by the matrix (D65 to four digits), so linear (1, 1, 1) is L* = 100, a* = b* = 0.
D65_WHITE_XYZ = np.linalg.solve(XYZ_TO_LINEAR_SRGB, np.ones(3))

HAIR_EUMELANIN_RGB = np.array([0.419, 0.697, 1.37])
HAIR_PHEOMELANIN_RGB = np.array([0.187, 0.4, 1.05])


def eumelanin_absorption(wl_nm: np.ndarray) -> np.ndarray:
    """Melanosome (eumelanin) absorption coefficient, mm^-1, at wavelengths (L,) nm."""
    return 6.6e10 * wl_nm ** -3.33


def pheomelanin_absorption(wl_nm: np.ndarray) -> np.ndarray:
    """Pheomelanin absorption coefficient, mm^-1, at wavelengths (L,) nm."""
    return 2.9e14 * wl_nm ** -4.75


def baseline_absorption(wl_nm: np.ndarray) -> np.ndarray:
    """Bloodless, melanin-free skin absorption, mm^-1, at wavelengths (L,) nm."""
    return 0.0244 + 8.53 * np.exp(-(wl_nm - 154.0) / 66.2)


def blood_absorption(oxygenation: float) -> np.ndarray:
    """Whole-blood absorption coefficient, mm^-1, at WAVELENGTHS_NM (31,)."""
    eps = oxygenation * _HBO2 + (1.0 - oxygenation) * _HB
    return np.log(10.0) * eps * _BLOOD_MOLAR / 10.0


def skin_scattering(wl_nm: np.ndarray) -> np.ndarray:
    """Reduced scattering coefficient of skin (both layers), mm^-1, at wavelengths (L,) nm."""
    return 4.60 * (wl_nm / 500.0) ** -1.421


def _piecewise_gaussian(wl, mu, s_low, s_high):
    s = np.where(wl < mu, s_low, s_high)
    return np.exp(-0.5 * ((wl - mu) / s) ** 2)


def cie_xyz_matching(wl_nm: np.ndarray) -> np.ndarray:
    """CIE 1931 2° colour matching functions (L, 3), Wyman-Sloan-Shirley multi-lobe fit."""
    g = functools.partial(_piecewise_gaussian, wl_nm)
    x = 1.056 * g(599.8, 37.9, 31.0) + 0.362 * g(442.0, 16.0, 26.7) - 0.065 * g(501.1, 20.4, 26.2)
    y = 0.821 * g(568.8, 46.9, 40.5) + 0.286 * g(530.9, 16.3, 31.1)
    z = 1.217 * g(437.0, 11.8, 36.0) + 0.681 * g(459.0, 26.0, 13.8)
    return np.stack([x, y, z], 1)


def planck(wl_nm: np.ndarray, kelvin: float) -> np.ndarray:
    """Relative black-body spectral radiance at wavelengths (L,) nm (arbitrary scale)."""
    c2 = 1.4388e7  # nm K
    return wl_nm ** -5.0 / np.expm1(c2 / (wl_nm * kelvin))


@functools.lru_cache(maxsize=1)
def _spectrum_to_rgb() -> np.ndarray:
    """(L, 3) weights: linear sRGB of a reflectance spectrum sampled at WAVELENGTHS_NM."""
    w = cie_xyz_matching(WAVELENGTHS_NM) * planck(WAVELENGTHS_NM, ILLUMINANT_K)[:, None]
    w = w / w[:, 1].sum()
    to_rgb = w @ XYZ_TO_LINEAR_SRGB.T
    white = to_rgb.sum(0)  # a perfect reflector
    return to_rgb / white


def _km_layer(k: np.ndarray, s: np.ndarray, thickness: float) -> tuple[np.ndarray, np.ndarray]:
    """Kubelka-Munk reflectance and transmittance of a finite layer (same shapes as k, s)."""
    a = 1.0 + k / s
    b = np.sqrt(a * a - 1.0)
    x = b * s * thickness
    den = a * np.sinh(x) + b * np.cosh(x)
    return np.sinh(x) / den, b / den


def _km_infinite(k: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Kubelka-Munk reflectance of a semi-infinite layer."""
    ks = k / s
    return 1.0 + ks - np.sqrt(ks * ks + 2.0 * ks)


def skin_reflectance(melanin, hemoglobin, eumelanin_fraction: float = 0.7, oxygenation: float = 0.75,
                     epidermis_mm: float = EPIDERMIS_MM) -> np.ndarray:
    """Diffuse reflectance spectra (..., L) for volume fractions ``melanin`` and ``hemoglobin`` (...)."""
    wl = WAVELENGTHS_NM
    m = np.asarray(melanin, dtype=np.float64)[..., None]
    h = np.asarray(hemoglobin, dtype=np.float64)[..., None]
    mel = eumelanin_fraction * eumelanin_absorption(wl) + (1 - eumelanin_fraction) * pheomelanin_absorption(wl)
    base = baseline_absorption(wl)
    scatter = skin_scattering(wl)
    r_epi, t_epi = _km_layer(2.0 * (m * mel + (1 - m) * base), scatter, epidermis_mm)
    r_derm = _km_infinite(2.0 * (h * blood_absorption(oxygenation) + (1 - h) * base), scatter)
    # r_epi + t_epi² r_derm / (1 - r_epi r_derm), the full-size terms in place.
    den = r_epi * r_derm
    np.subtract(1.0, den, out=den)
    out = t_epi * t_epi * r_derm
    out /= den
    out += r_epi
    return out


def spectrum_to_linear_rgb(spectra: np.ndarray) -> np.ndarray:
    """Reflectance spectra (..., L) at WAVELENGTHS_NM -> linear sRGB (..., 3)."""
    return np.asarray(spectra) @ _spectrum_to_rgb()


def skin_rgb(melanin, hemoglobin, eumelanin_fraction: float = 0.7, oxygenation: float = 0.75,
             epidermis_mm: float = EPIDERMIS_MM) -> np.ndarray:
    """Linear sRGB albedo (..., 3) of skin with the given chromophore volume fractions (...)."""
    return spectrum_to_linear_rgb(skin_reflectance(melanin, hemoglobin, eumelanin_fraction, oxygenation, epidermis_mm))


# Ranges of the lookup table (volume fractions); values outside are clamped.
MELANIN_RANGE = (0.002, 0.8)
HEMOGLOBIN_RANGE = (0.0005, 0.4)


class SkinLUT:
    """Bilinear lookup of :func:`skin_rgb` over log-melanin x log-hemoglobin.

    The per-texel cost of the spectral model is one table lookup; 64 x 64 entries keep the
    interpolation error under 1/1000 in linear RGB.
    """

    def __init__(self, eumelanin_fraction: float, oxygenation: float, epidermis_mm: float = EPIDERMIS_MM,
                 size: int = 64):
        self.lo = np.log(np.array([MELANIN_RANGE[0], HEMOGLOBIN_RANGE[0]]))
        self.hi = np.log(np.array([MELANIN_RANGE[1], HEMOGLOBIN_RANGE[1]]))
        self.size = size
        m = np.exp(np.linspace(self.lo[0], self.hi[0], size))
        h = np.exp(np.linspace(self.lo[1], self.hi[1], size))
        self.table = skin_rgb(m[:, None], h[None, :], eumelanin_fraction, oxygenation, epidermis_mm).astype(np.float32)
        self.planes = [np.ascontiguousarray(self.table[..., c]).ravel() for c in range(3)]
        self._corners: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None

    def __call__(self, melanin: np.ndarray, hemoglobin: np.ndarray) -> np.ndarray:
        """melanin, hemoglobin: (N,) volume fractions -> (N, 3) float32 linear sRGB."""
        return self.lookup_log(np.log(np.asarray(melanin, dtype=np.float32)),
                               np.log(np.asarray(hemoglobin, dtype=np.float32)))

    def lookup_log(self, log_melanin: np.ndarray, log_hemoglobin: np.ndarray) -> np.ndarray:
        """Natural logs of the volume fractions (N,) -> (N, 3) float32 linear sRGB."""
        out = np.empty((len(log_melanin), 3), dtype=np.float32)
        self.lookup_log_planes(log_melanin, log_hemoglobin, out.T)
        return out

    def lookup_log_planes(self, log_melanin: np.ndarray, log_hemoglobin: np.ndarray,
                          out: np.ndarray | None = None) -> np.ndarray:
        """As :meth:`lookup_log`, one plane per channel: (3, N) float32 (into ``out`` if given).

        At each texel: cell (im, ih) and float64 fractions (am, ah) of its float32 position;
        ``top = f32(t[k] + f32(t[k + 1] - t[k]) * ah)``, ``bottom`` the same a row further, and
        ``f32(top + f32(bottom - top) * am)``, float64 inside each step (the products of two
        float32 values are exact there). Evaluated in blocks of _LUT_CHUNK texels, each texel on
        its own: the values do not depend on the blocking.
        """
        n = len(log_melanin)
        if out is None:
            out = np.empty((3, n), dtype=np.float32)
        scale = (self.size - 1) / (self.hi - self.lo)
        last = np.float32(self.size - 1 - 1e-4)
        lo_m, lo_h = np.float32(self.lo[0]), np.float32(self.lo[1])
        sc_m, sc_h = np.float32(scale[0]), np.float32(scale[1])
        corners = self._corner_views()
        f32, f64 = np.float32, np.float64
        m = min(n, _LUT_CHUNK)
        top_buf, bottom_buf, mixed_buf = (np.empty(m, dtype=f64) for _ in range(3))
        top32_buf, step_buf = np.empty(m, dtype=f32), np.empty(m, dtype=f32)
        for s in range(0, n, _LUT_CHUNK):
            e = min(n, s + _LUT_CHUNK)
            fm = log_melanin[s:e] - lo_m
            fm *= sc_m
            np.clip(fm, 0, last, out=fm)
            fh = log_hemoglobin[s:e] - lo_h
            fh *= sc_h
            np.clip(fh, 0, last, out=fh)
            # Cells and fractions, in the positions' float type: floor is the integer part of these
            # non-negative values, and a cell index (below size x size) is exact in float32.
            im = np.floor(fm)
            ih = np.floor(fh)
            fm -= im  # exact: a float minus its integer part
            fh -= ih
            am = fm.astype(f64)
            ah = fh.astype(f64)
            im *= self.size
            im += ih
            k = im.astype(np.intp)
            top, bottom, mixed = top_buf[:e - s], bottom_buf[:e - s], mixed_buf[:e - s]
            top32, step = top32_buf[:e - s], step_buf[:e - s]
            for c, (p0, d0, p1, d1) in enumerate(corners):
                # (into buffers reused from block to block; mode="wrap": the indices are in range)
                d0.take(k, out=top, mode="wrap")
                top *= ah
                top += p0.take(k, out=mixed, mode="wrap")
                d1.take(k, out=bottom, mode="wrap")
                bottom *= ah
                bottom += p1.take(k, out=mixed, mode="wrap")
                np.copyto(top32, top, casting="same_kind")
                np.copyto(step, bottom, casting="same_kind")
                step -= top32
                np.copyto(mixed, step)
                mixed *= am
                mixed += top32
                out[c, s:e] = mixed
        return out

    def _corner_views(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Per channel, in float64: the table at k, its float32 step to k + 1, the table at
        k + size and its step to k + size + 1 (the differences a lookup takes, made once)."""
        if self._corners is None:
            sz = self.size
            corners = []
            for p in self.planes:
                step = np.append(p[1:] - p[:-1], np.float32(0)).astype(np.float64)
                p64 = p.astype(np.float64)
                corners.append((p64, step, p64[sz:], step[sz:]))
            self._corners = corners
        return self._corners


_LUT_CHUNK = 16384


HAIR_FLOOR = 0.01


def hair_rgb(eumelanin, pheomelanin, path: float = 2.0, desaturation: float = 0.3) -> np.ndarray:
    """Linear sRGB colour (..., 3) of hair with melanin concentrations (...) (d'Eon et al. units).

    A texture-level approximation, not a fibre model: the transmittance over ``path`` fibre
    widths, ``exp(-path * σa)``, moved ``desaturation`` of the way to its own luminance (the
    multiple scattering in a hair volume looks less saturated than one fibre), over a floor of
    0.01. About 0.5 eumelanin reads as blond, 1-3 brown, 8 and above black; pheomelanin above
    about 1 with little eumelanin as red.
    """
    e = np.asarray(eumelanin, dtype=np.float64)[..., None]
    p = np.asarray(pheomelanin, dtype=np.float64)[..., None]
    rgb = np.exp(-path * (e * HAIR_EUMELANIN_RGB + p * HAIR_PHEOMELANIN_RGB))
    luminance = rgb @ np.array([0.2126, 0.7152, 0.0722])
    rgb = (1 - desaturation) * rgb + desaturation * luminance[..., None]
    return HAIR_FLOOR + (1 - HAIR_FLOOR) * rgb


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """sRGB transfer function (IEC 61966-2-1): linear [0, 1] -> encoded [0, 1], same shape."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`linear_to_srgb`: encoded [0, 1] -> linear [0, 1], same shape."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def linear_rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """Linear sRGB (..., 3) -> CIELAB (..., 3) with the D65 white (L* in [0, 100])."""
    m = np.linalg.inv(XYZ_TO_LINEAR_SRGB)
    xyz = np.asarray(rgb, dtype=np.float64) @ m.T / D65_WHITE_XYZ
    d = 6.0 / 29.0
    f = np.where(xyz > d ** 3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def ita_degrees(lab: np.ndarray) -> np.ndarray:
    """Individual typology angle atan2(L* - 50, b*) in degrees, (..., 3) -> (...).

    Common bands: > 55 very light, 41-55 light, 28-41 intermediate, 10-28 tan, -30-10 brown,
    < -30 dark (Chardon et al. 1991; Del Bino et al. 2013).
    """
    lab = np.asarray(lab)
    return np.degrees(np.arctan2(lab[..., 0] - 50.0, lab[..., 2]))
