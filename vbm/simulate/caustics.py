"""Moving caustics: sunlight focused on a pool floor by the waves of the water surface.

The classic focused-wave construction (as in photon-mapped water caustics, e.g. Watt,
"Light-water interaction using backward beam tracing", SIGGRAPH 1990; Stam, "Random caustics",
1996): the surface is a time-varying height field h(x, y, t) — a random sum of capillary-gravity
waves, each moving by its own dispersion ω² = g k + (γ/ρ) k³ (Tessendorf, "Simulating ocean
water", 2001) — and every sun ray through the surface is refracted by Snell's law at the local
normal and carried down to a floor ``depth`` below. Where neighbouring rays converge the floor
receives more light: the irradiance is the density of the rays' landing points, found by
splatting a fine grid of rays into a histogram (it stays finite at folds, where the Jacobian of
the mapping vanishes and the bright network lines are). The sun's disc (0.53°) blurs the
result by ``depth × tan(0.27°)``.

This is why a cheaper Voronoi or warped-noise pattern is not used: the physical construction
gets the features tracking cares about for free — cell size from the wavelengths, line sharpness
from depth and wave slope, and how fast the net changes (waves of 5–30 cm have periods of
0.2–0.5 s, so stills 1 s apart see unrelated nets) — from three physical settings.
The pattern is periodic over ``tile_m`` (FFT synthesis) and looked up by a point's horizontal
position, so it also falls on walls (as streaks) and on objects.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from vbm.errors import ConfigError

G = 9.81                  # m/s²
GAMMA_RHO = 7.3e-5        # m³/s², surface tension / density of water (capillary term of the dispersion)
SUN_HALF_ANGLE = math.radians(0.267)


class Caustics:
    """A periodic field of caustic irradiance (mean 1) on a horizontal plane, as a function of time.

    ``n`` histogram cells per side of the ``tile_m`` tile, fed by 2n × 2n rays; ``strength`` 1 is
    the physical pattern, less blends it towards uniform light; ``sun`` is the unit direction of the
    sunlight in air (pointing down); the waves are the wave vectors (kx, ky) on the ray grid's
    FFT lattice (``keep``), their angular frequencies and complex amplitudes h0 (m).
    """

    def __init__(self, tile_m: float, n: int, depth_m: float, n_water: float, strength: float, sun: np.ndarray,
                 keep: np.ndarray, kx: np.ndarray, ky: np.ndarray, omega: np.ndarray, h0: np.ndarray):
        self.tile_m, self.n, self.depth_m, self.n_water = float(tile_m), int(n), float(depth_m), float(n_water)
        self.strength, self.sun = float(strength), np.asarray(sun, float)
        self._m = keep.shape[0]
        self._keep, self.kx, self.ky, self.omega, self.h0 = keep, kx, ky, omega, h0
        self._cache: tuple[float, np.ndarray] | None = None

    @classmethod
    def from_config(cls, c: dict[str, Any], depth_m: float, n_water: float, seed: int) -> "Caustics":
        """From a ``render.caustics`` block; ``depth_m`` is the water over the floor."""
        def num(key: str, default: float, lo: float = 0.0) -> float:
            v = c.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= lo:
                raise ConfigError(f"expected a number ≥ {lo:g}, got {v!r}", field=f"render.caustics.{key}")
            return float(v)
        tile = num("tile_m", 2.0, 0.1)
        n = int(num("grid", 384, 16))
        lo_m, hi_m = (float(v) for v in c.get("wavelength_m", [0.04, 0.4]))
        if not 0 < lo_m < hi_m:
            raise ConfigError(f"expected [shortest, longest] > 0, got {c.get('wavelength_m')!r}",
                              field="render.caustics.wavelength_m")
        slope = num("rms_slope", 0.05)
        spread = math.radians(num("direction_spread_deg", 60.0))
        wind = math.radians(float(c.get("wind_deg", 0.0)))
        zen, az = math.radians(num("sun_zenith_deg", 20.0)), math.radians(float(c.get("sun_azimuth_deg", 0.0)))
        sun = np.array([math.sin(zen) * math.cos(az), math.sin(zen) * math.sin(az), -math.cos(zen)])
        # Waves on the tile's own periodic grid: wave numbers are multiples of 2π / tile.
        m = 2 * n                      # rays per side: 4 per histogram cell
        f = np.fft.fftfreq(m, d=tile / m)
        KX, KY = np.meshgrid(2 * np.pi * f, 2 * np.pi * f)
        k = np.hypot(KX, KY)
        band = (k >= 2 * np.pi / hi_m) & (k <= 2 * np.pi / lo_m)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA057]))
        # Height spectrum ∝ k⁻⁴ (Phillips' saturation range), so each octave holds the same slope
        # variance; waves spread ± ``direction_spread_deg`` about the wind (cos² lobe, both ways).
        ang = np.arctan2(KY, KX) - wind
        lobe = np.exp(-0.5 * (np.angle(np.exp(1j * ang * 2)) / 2 / max(spread, 1e-3)) ** 2)
        amp = np.where(band, np.power(np.maximum(k, 1e-9), -2.0) * np.sqrt(lobe), 0.0)
        h0 = amp * (rng.standard_normal(k.shape) + 1j * rng.standard_normal(k.shape)) / math.sqrt(2)
        omega = np.sqrt(G * k + GAMMA_RHO * k ** 3)
        keep = band & (amp > 0)
        if not np.any(keep):
            raise ConfigError(f"no wave of the tile's lattice (2π/{tile:g} m steps) lies in the band",
                              field="render.caustics.wavelength_m")
        out = cls(tile, n, depth_m, n_water, num("strength", 1.0), sun, keep, KX[keep], KY[keep], omega[keep],
                  h0[keep])
        hx, hy = out._slopes(0.0)      # scale the waves to the asked rms slope (per axis)
        out.h0 *= slope / max(math.sqrt(0.5 * float(np.mean(hx * hx + hy * hy))), 1e-12)
        return out

    def _slopes(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """∂h/∂x, ∂h/∂y on the m × m ray grid at time t (inverse FFT of i k ĥ(t))."""
        m = self._m
        spec = np.zeros((m, m), complex)
        ht = self.h0 * np.exp(-1j * self.omega * t) * (m * m)
        spec[self._keep] = 1j * self.kx * ht
        hx = np.fft.ifft2(spec).real
        spec[self._keep] = 1j * self.ky * ht
        hy = np.fft.ifft2(spec).real
        return hx, hy

    def irradiance(self, t: float) -> np.ndarray:
        """The caustic irradiance [n, n] float32 (mean 1) on the floor at time t; cell (j, i) is at (i, j) · tile / n."""
        if self._cache is not None and self._cache[0] == t:
            return self._cache[1]
        m, n, L = self._m, self.n, self.tile_m
        hx, hy = self._slopes(float(t))
        # Snell at the local normal N = (−h_x, −h_y, 1)/|…| (vector form: t = η d + (η c − √(1 − η²(1 − c²))) N).
        nrm = np.sqrt(hx * hx + hy * hy + 1.0)
        Nx, Ny, Nz = -hx / nrm, -hy / nrm, 1.0 / nrm
        d = self.sun
        eta = 1.0 / self.n_water
        c = -(Nx * d[0] + Ny * d[1] + Nz * d[2])
        k = eta * c - np.sqrt(np.maximum(0.0, 1.0 - eta * eta * (1.0 - c * c)))
        tx, ty, tz = eta * d[0] + k * Nx, eta * d[1] + k * Ny, eta * d[2] + k * Nz
        # Landing point on the floor, in histogram cells (the mean sideways shift of the sun's ray is dropped:
        # it only slides the periodic pattern).
        g = (np.arange(m) + 0.5) * (n / m)
        sx = self.depth_m * tx / -tz
        sy = self.depth_m * ty / -tz
        X = g[None, :] + (sx - sx.mean()) * (n / L)
        Y = g[:, None] + (sy - sy.mean()) * (n / L)
        hist = _splat(X.ravel(), Y.ravel(), n)
        blur = max(0.5, self.depth_m * math.tan(SUN_HALF_ANGLE) / (L / n))
        hist = _periodic_blur(hist, blur)
        E = hist / max(float(hist.mean()), 1e-12)
        if self.strength != 1.0:
            E = 1.0 + self.strength * (E - 1.0)
        E = np.ascontiguousarray(np.maximum(E, 0.0), np.float32)
        self._cache = (t, E)
        return E


def _periodic_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of σ cells on a periodic image (a product in the Fourier domain)."""
    n = img.shape[0]
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    g = np.exp(-2.0 * (math.pi * sigma) ** 2 * (fx * fx + fy * fy))
    return np.fft.irfft2(np.fft.rfft2(img) * g, s=img.shape).astype(np.float32)


def _splat(x: np.ndarray, y: np.ndarray, n: int) -> np.ndarray:
    """Bilinear splat of unit points at cell coordinates (x, y) into a periodic n × n histogram."""
    x = x - 0.5
    y = y - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx, fy = x - x0, y - y0
    i0 = np.mod(x0.astype(np.int64), n)
    j0 = np.mod(y0.astype(np.int64), n)
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    h = np.zeros(n * n)
    for jj, ii, w in ((j0, i0, (1 - fx) * (1 - fy)), (j0, i1, fx * (1 - fy)), (j1, i0, (1 - fx) * fy),
                      (j1, i1, fx * fy)):
        h += np.bincount(jj * n + ii, weights=w, minlength=n * n)
    return h.reshape(n, n).astype(np.float32)
