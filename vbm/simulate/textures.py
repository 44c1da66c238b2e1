"""Procedural textures (linear albedo in [0, 1]) with natural multi-scale statistics.

Natural seabed images have roughly 1/f^β amplitude spectra (β ≈ 1–2; Torralba & Oliva,
"Statistics of natural image categories", Network 2003), so every texture is built from
spectrally shaped noise over several octaves plus discrete elements (grains, pebbles,
blades, cracks). Everything is deterministic given the numpy Generator passed in.
Textures are stored sRGB-encoded uint8 with a mip pyramid (see ``Texture``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import cv2
import numpy as np

from vbm.errors import ConfigError


# --- colour encoding -----------------------------------------------------------------------

def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function, x in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Inverse of ``linear_to_srgb``."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


SRGB_LUT = srgb_to_linear(np.arange(256) / 255.0).astype(np.float32)


@dataclass
class Texture:
    """An albedo map: ``levels[0]`` is the full-resolution sRGB uint8 RGB image, then its mips.

    ``texel_m`` is the side of one level-0 texel on the surface (m), used for mip selection;
    ``wrap`` repeats the texture outside uv ∈ [0, 1] (else the border texel is clamped).
    """

    levels: list[np.ndarray]
    texel_m: float
    wrap: bool = False
    name: str = ""

    @classmethod
    def from_linear(cls, albedo: np.ndarray, texel_m: float, wrap: bool = False,
                    name: str = "", min_size: int = 1) -> "Texture":
        """Encode a linear RGB float image and build its mip pyramid by 2×2 box filtering in linear light."""
        lin = np.clip(np.asarray(albedo, dtype=np.float32), 0.0, 1.0)
        levels = [encode(lin)]
        cur = lin
        while min(cur.shape[:2]) >= 2 * max(min_size, 1):
            h2, w2 = cur.shape[0] // 2, cur.shape[1] // 2
            cur = cur[:2 * h2, :2 * w2].reshape(h2, 2, w2, 2, 3).mean(axis=(1, 3))
            levels.append(encode(cur))
        return cls(levels, float(texel_m), bool(wrap), name)

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape[:2]


def encode(lin: np.ndarray) -> np.ndarray:
    """Linear float RGB → sRGB uint8 (rounded)."""
    return np.round(linear_to_srgb(lin) * 255.0).astype(np.uint8)


# --- noise primitives ------------------------------------------------------------------------

def spectral_noise(shape: tuple[int, int], rng: np.random.Generator, beta: float = 1.5,
                   min_wavelength: float = 2.0, max_wavelength: float | None = None) -> np.ndarray:
    """Gaussian noise with amplitude spectrum ∝ 1/f^β between two wavelengths (texels); zero mean, unit std.

    Periodic (FFT synthesis), so it tiles seamlessly.
    """
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    amp = f ** (-beta)
    amp[f > 1.0 / min_wavelength] = 0.0
    if max_wavelength is not None:
        amp[f < 1.0 / max_wavelength] = 0.0
    amp[0, 0] = 0.0
    spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    n = np.fft.irfft2(spec, s=(h, w))
    s = n.std()
    return ((n - n.mean()) / (s if s > 0 else 1.0)).astype(np.float32)


def worley(shape: tuple[int, int], rng: np.random.Generator,
           cell: float) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Worley (cellular) noise: ((distance to the nearest feature point, gap to the second), cell ids).

    Points are Poisson-distributed with one per cell² on average, periodic in both axes.
    """
    from scipy.spatial import cKDTree

    h, w = shape
    n = max(4, int(round(h * w / (cell * cell))))
    pts = rng.random((n, 2)) * [w, h]
    # Tile the points 3×3 so distances wrap around the borders.
    off = np.array([[dx * w, dy * h] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    allp = (pts[None, :, :] + off[:, None, :]).reshape(-1, 2)
    tree = cKDTree(allp)
    yy, xx = np.mgrid[0:h, 0:w]
    q = np.stack([xx.ravel() + 0.5, yy.ravel() + 0.5], axis=1)
    d, idx = tree.query(q, k=2, workers=1)
    cell_id = (idx[:, 0] % n).reshape(h, w)
    return (d[:, 0].reshape(h, w).astype(np.float32),
            (d[:, 1] - d[:, 0]).reshape(h, w).astype(np.float32)), cell_id


def _colour(c: Any, name: str) -> np.ndarray:
    a = np.asarray(c, dtype=np.float32).reshape(-1)
    if a.shape != (3,) or np.any(a < 0) or np.any(a > 1):
        raise ConfigError(f"expected an RGB albedo [r, g, b] in 0..1, got {c!r}", field=name)
    return a


def _shape_for(size_m: tuple[float, float], texel_m: float, max_texels: int) -> tuple[int, int, float]:
    """Texture (h, w) for a surface of size (w_m, h_m); the texel grows if it would exceed max_texels."""
    w_m, h_m = size_m
    texel = float(texel_m)
    while (w_m / texel) * (h_m / texel) > max_texels:
        texel *= 1.25
    return max(8, int(round(h_m / texel))), max(8, int(round(w_m / texel))), texel


def _splat_blobs(img: np.ndarray, rng: np.random.Generator, count: int, radius_px: tuple[float, float],
                 colours: np.ndarray, jitter: float, aspect: tuple[float, float] = (0.5, 1.0),
                 shade: float = 0.25) -> None:
    """Draw ``count`` anti-aliased elliptic blobs (pebbles, shell bits) with a darker rim, in place."""
    h, w = img.shape[:2]
    for _ in range(int(count)):
        cx, cy = rng.random() * w, rng.random() * h
        r = float(np.exp(rng.uniform(np.log(radius_px[0]), np.log(radius_px[1]))))
        ax = (r, r * rng.uniform(*aspect))
        ang = rng.uniform(0, 180)
        # Brightness jitter shared by the channels plus a small hue jitter: natural stone colours.
        col = colours[rng.integers(len(colours))] * (1.0 + jitter * rng.standard_normal()
                                                     + 0.2 * jitter * rng.standard_normal(3))
        col = np.clip(col, 0.0, 1.0)
        rim = tuple(float(v) for v in col * (1.0 - shade))
        centre = (int(cx * 16), int(cy * 16))
        axes = (max(1, int(ax[0] * 16)), max(1, int(ax[1] * 16)))
        cv2.ellipse(img, centre, axes, ang, 0, 360, rim, -1, cv2.LINE_AA, shift=4)
        axes2 = (max(1, int(ax[0] * 16 * 0.75)), max(1, int(ax[1] * 16 * 0.75)))
        cv2.ellipse(img, centre, axes2, ang, 0, 360, tuple(float(v) for v in col), -1, cv2.LINE_AA, shift=4)


# --- texture kinds ---------------------------------------------------------------------------

def sand(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Sand: colour patches, wave ripples (wavelength ``ripple_m``), grain noise, shell bits and pebbles."""
    h, w = shape
    base = _colour(p.get("colour", [0.42, 0.36, 0.25]), "colour")
    patches = spectral_noise(shape, rng, beta=1.8, min_wavelength=8, max_wavelength=0.5 / texel_m)
    mid = spectral_noise(shape, rng, beta=1.0, min_wavelength=3, max_wavelength=0.01 / texel_m)
    grain = rng.standard_normal(shape).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    lam = float(p.get("ripple_m", 0.08)) / texel_m
    ang = rng.uniform(0, np.pi)
    warp = spectral_noise(shape, rng, beta=2.0, min_wavelength=lam, max_wavelength=8 * lam) * lam * 0.25
    phase = 2 * np.pi * ((xx * np.cos(ang) + yy * np.sin(ang)) + warp) / lam
    ripple = np.sin(phase) + 0.35 * np.sin(2 * phase + 0.7)      # asymmetric ripple profile
    lum = (1.0 + float(p.get("patch_contrast", 0.18)) * patches + float(p.get("ripple_contrast", 0.10)) * ripple
           + float(p.get("detail_contrast", 0.10)) * mid + float(p.get("grain_contrast", 0.12)) * grain)
    tint = spectral_noise(shape, rng, beta=2.0, min_wavelength=16) * float(p.get("tint", 0.05))
    img = base[None, None, :] * lum[..., None]
    img[..., 0] *= 1.0 + tint
    img[..., 2] *= 1.0 - tint
    img = np.clip(img, 0.0, 1.0).astype(np.float32)
    density = float(p.get("pebbles_per_m2", 300.0))
    count = int(density * (h * texel_m) * (w * texel_m))
    if count:
        cols = np.asarray(p.get("pebble_colours", [[0.55, 0.52, 0.48], [0.20, 0.18, 0.16], [0.65, 0.60, 0.50],
                                                   [0.35, 0.25, 0.18]]), dtype=np.float32)
        rr = p.get("pebble_radius_m", [0.002, 0.012])
        _splat_blobs(img, rng, count, (rr[0] / texel_m, rr[1] / texel_m), cols, 0.15)
    return img


def rock(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Rock: slabs with dark cracks, fractal shading and encrusting patches (coralline, sponge).

    ``cracks``: ``worley`` (polygonal slabs, Worley 1996) or ``ridged`` (the zero set of
    band-limited noise: a meandering crack network, FFT-fast for very large textures).
    """
    base = _colour(p.get("colour", [0.30, 0.27, 0.24]), "colour")
    cell = float(p.get("cell_m", 0.15)) / texel_m
    fbm = spectral_noise(shape, rng, beta=1.4, min_wavelength=2)
    if p.get("cracks", "worley") == "ridged":
        n = spectral_noise(shape, rng, beta=1.0, min_wavelength=cell / 4, max_wavelength=cell * 2)
        crack = 1.0 - np.exp(-np.abs(n) / 0.08)
        slab = spectral_noise(shape, rng, beta=2.0, min_wavelength=cell / 2, max_wavelength=cell * 4)
        lum = (1.0 + 0.15 * slab) * (0.55 + 0.45 * crack) * (1.0 + 0.22 * fbm)
    else:
        (d1, edge), cell_id = worley(shape, rng, cell)
        crack = 1.0 - np.exp(-edge / max(1.0, 0.04 * cell))          # 0 on the cell borders
        cell_tone = rng.normal(1.0, 0.18, size=cell_id.max() + 1).astype(np.float32)[cell_id]
        lum = cell_tone * (0.55 + 0.45 * crack) * (1.0 + 0.22 * fbm)
    img = base[None, None, :] * lum[..., None]
    for enc in p.get("encrusting", [{"colour": [0.55, 0.25, 0.30], "cover": 0.15},
                                    {"colour": [0.55, 0.45, 0.12], "cover": 0.08}]):
        col = _colour(enc["colour"], "encrusting.colour")
        m = spectral_noise(shape, rng, beta=1.6, min_wavelength=3, max_wavelength=cell * 2)
        thr = np.quantile(m, 1.0 - float(enc["cover"]))
        a = np.clip((m - thr) * 3.0, 0.0, 1.0)[..., None]
        speck = (1.0 + 0.25 * rng.standard_normal(shape).astype(np.float32))[..., None]
        img = img * (1 - a) + col[None, None, :] * speck * a * (0.7 + 0.3 * crack[..., None])
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def weed(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Weed: curved blades of green-brown algae over a dark substrate."""
    h, w = shape
    img = sand(shape, texel_m, {"colour": p.get("substrate", [0.16, 0.15, 0.10]), "pebbles_per_m2": 0,
                                "ripple_contrast": 0.0}, rng)
    cols = np.asarray(p.get("colours", [[0.10, 0.22, 0.05], [0.22, 0.28, 0.06], [0.28, 0.20, 0.06],
                                        [0.06, 0.14, 0.04]]), dtype=np.float32)
    count = int(float(p.get("blades_per_m2", 4000)) * h * w * texel_m * texel_m)
    length = np.array(p.get("blade_length_m", [0.03, 0.15])) / texel_m
    width = max(1.0, float(p.get("blade_width_m", 0.004)) / texel_m)
    for _ in range(count):
        x, y = rng.random() * w, rng.random() * h
        L = rng.uniform(*length)
        a = rng.uniform(0, 2 * np.pi)
        bend = rng.normal(0, 1.2) / L
        n = 8
        pts = []
        for k in range(n):
            s = L * k / (n - 1)
            pts.append((x + s * np.cos(a + bend * s), y + s * np.sin(a + bend * s)))
        col = np.clip(cols[rng.integers(len(cols))] * rng.uniform(0.7, 1.3), 0, 1)
        thick = max(1, int(round(width * rng.uniform(0.6, 1.4))))
        cv2.polylines(img, [np.round(np.array(pts) * 16).astype(np.int32)], False,
                      tuple(float(v) for v in col), thick, cv2.LINE_AA, shift=4)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def pool_tiles(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Pool tiles: a regular grid of glazed tiles with grout lines — repetitive on purpose."""
    h, w = shape
    tile = float(p.get("tile_m", 0.05)) / texel_m
    grout = float(p.get("grout_m", 0.003)) / texel_m
    tcol = _colour(p.get("colour", [0.35, 0.55, 0.65]), "colour")
    gcol = _colour(p.get("grout_colour", [0.55, 0.55, 0.52]), "grout_colour")
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    fx, fy = np.mod(xx, tile), np.mod(yy, tile)
    d = np.minimum(np.minimum(fx, tile - fx), np.minimum(fy, tile - fy))
    g = np.clip(1.0 - (d - grout / 2), 0.0, 1.0)[..., None]        # 1 on grout, AA edge
    ti = (xx // tile).astype(np.int64) * 7919 + (yy // tile).astype(np.int64)
    var = float(p.get("tile_variation", 0.03))
    tone = (1.0 + var * np.sin(ti * 12.9898) * 1.0).astype(np.float32)[..., None]
    fine = 1.0 + 0.02 * rng.standard_normal(shape).astype(np.float32)[..., None]
    img = tcol[None, None] * tone * fine * (1 - g) + gcol[None, None] * g
    mottle = float(p.get("mottle", 0.0))
    if mottle > 0:   # the glaze's own speckle and clouding within each tile, ~5 mm-5 cm
        m = spectral_noise(shape, rng, beta=1.0, min_wavelength=max(2.0, 0.005 / texel_m), max_wavelength=0.05 / texel_m)
        img *= 1.0 + mottle * m[..., None] * (1 - g)
    grime = float(p.get("grime", 0.0))
    if grime > 0:   # a real pool floor's slow blotches of dirt and wear, ~20 cm and larger
        img *= (1.0 + grime * spectral_noise(shape, rng, beta=2.0, min_wavelength=0.2 / texel_m))[..., None]
    for i, ln in enumerate(p.get("lanes", [])):
        img = _lane(img, texel_m, ln, f"lanes[{i}]")
    debris = float(p.get("debris_per_m2", 0.0))
    if debris > 0:
        img = _debris(img, texel_m, debris, p, rng)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _lane(img: np.ndarray, texel_m: float, ln: dict[str, Any], name: str) -> np.ndarray:
    """A dark lane line painted over whole tiles: a stripe along x at ``y_m`` from ``x_m[0]`` to ``x_m[1]``,
    ending in a cross-bar (the "T" 2 m before a pool wall) when ``t_bar_m`` is set."""
    try:
        y, wd = float(ln["y_m"]) / texel_m, float(ln.get("width_m", 0.25)) / texel_m
        x0, x1 = (float(v) / texel_m for v in ln["x_m"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError("expected {y_m, x_m: [start, end], width_m, colour, t_bar_m}", field=name) from None
    col = _colour(ln.get("colour", [0.03, 0.04, 0.08]), f"{name}.colour")
    out = img.copy()
    r = [(x0, x1, y - wd / 2, y + wd / 2)]
    bar = float(ln.get("t_bar_m", 0.0)) / texel_m
    if bar > 0:
        r += [(x, x + wd, y - bar / 2, y + bar / 2) for x in (x0, x1 - wd)]
    h, w = img.shape[:2]
    for a, b, c, d in r:
        i0, i1 = max(0, int(round(a))), min(w, int(round(b)))
        j0, j1 = max(0, int(round(c))), min(h, int(round(d)))
        # The lane tiles are glazed like the others: keep their relative texture (tone, grout).
        rel = img[j0:j1, i0:i1] / np.maximum(img[j0:j1, i0:i1].mean(axis=(0, 1)), 1e-6)
        out[j0:j1, i0:i1] = col * np.clip(rel, 0.5, 1.5)
    return out


def _debris(img: np.ndarray, texel_m: float, per_m2: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Sparse small dark or pale flecks (leaves, hair, plaster chips) on the floor, ``per_m2`` of them."""
    h, w = img.shape[:2]
    n = rng.poisson(per_m2 * h * w * texel_m * texel_m)
    r_lo, r_hi = (float(v) / texel_m for v in p.get("debris_radius_m", [0.004, 0.02]))
    cols = np.array(p.get("debris_colours", [[0.10, 0.09, 0.06], [0.25, 0.20, 0.10], [0.65, 0.65, 0.60]]), np.float32)
    out = np.ascontiguousarray(img)
    for _ in range(n):
        c = (float(rng.uniform(0, w)), float(rng.uniform(0, h)))
        ax = (max(1.0, rng.uniform(r_lo, r_hi)), max(1.0, rng.uniform(r_lo, r_hi) * rng.uniform(0.3, 1.0)))
        col = tuple(float(v) for v in cols[rng.integers(len(cols))] * rng.uniform(0.8, 1.2))
        cv2.ellipse(out, (int(c[0] * 16), int(c[1] * 16)), (int(ax[0] * 16), int(ax[1] * 16)),
                    float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA, shift=4)
    return out


def plastic(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """Plastic toy surface: a base colour with an optional printed pattern (stripes, dots) and slight mottling."""
    h, w = shape
    col = _colour(p.get("colour", [0.6, 0.1, 0.1]), "colour")
    col2 = _colour(p.get("pattern_colour", [0.85, 0.85, 0.8]), "pattern_colour")
    img = np.broadcast_to(col, (h, w, 3)).astype(np.float32).copy()
    pattern = p.get("pattern", "none")
    period = float(p.get("pattern_m", 0.01)) / texel_m
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if pattern == "stripes":
        a = np.clip((np.abs(np.mod(xx + yy, period) - period / 2) - period / 4) + 0.5, 0, 1)[..., None]
        img = img * (1 - a) + col2 * a
    elif pattern == "dots":
        fx, fy = np.mod(xx, period) - period / 2, np.mod(yy, period) - period / 2
        a = np.clip(period * 0.3 - np.sqrt(fx * fx + fy * fy) + 0.5, 0, 1)[..., None]
        img = img * (1 - a) + col2 * a
    elif pattern == "speckle":
        m = spectral_noise(shape, rng, beta=1.0, min_wavelength=2, max_wavelength=period * 4)
        a = np.clip((m - 0.8) * 2, 0, 1)[..., None]
        img = img * (1 - a) + col2 * a
    elif pattern != "none":
        raise ConfigError(f"expected none, stripes, dots or speckle, got {pattern!r}", field="pattern")
    img *= (1.0 + 0.04 * spectral_noise(shape, rng, beta=1.5, min_wavelength=2))[..., None]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def cloth(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """A printed seabed cloth: a seabed motif (``motif``: sand | rock | weed | mix) times a fabric weave."""
    motif = p.get("motif", "sand")
    sub = {k: v for k, v in p.items() if k not in ("motif", "weave_m", "weave_contrast")}
    img = KINDS[motif](shape, texel_m, sub, rng) if motif != "mix" else mix(shape, texel_m, sub, rng)
    h, w = shape
    period = max(2.0, float(p.get("weave_m", 0.0015)) / texel_m)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    weave = np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period)
    img *= (1.0 + float(p.get("weave_contrast", 0.05)) * weave)[..., None]
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def mix(shape: tuple[int, int], texel_m: float, p: dict[str, Any], rng: np.random.Generator,
        masks: np.ndarray | None = None) -> np.ndarray:
    """Sand, rock and weed blended by smooth random masks (or given masks [h, w, 3] summing to 1)."""
    s = sand(shape, texel_m, p.get("sand", {}), rng)
    r = rock(shape, texel_m, p.get("rock", {}), rng)
    wd = weed(shape, texel_m, p.get("weed", {}), rng)
    if masks is None:
        big = float(p.get("patch_m", 0.3)) / texel_m
        m1 = spectral_noise(shape, rng, beta=2.5, min_wavelength=big / 4)
        m2 = spectral_noise(shape, rng, beta=2.5, min_wavelength=big / 4)
        a_r = np.clip((m1 - float(p.get("rock_threshold", 0.2))) * 2.5, 0, 1)
        a_w = np.clip((m2 - float(p.get("weed_threshold", 0.6))) * 2.5, 0, 1) * (1 - a_r)
        masks = np.stack([1 - a_r - a_w, a_r, a_w], axis=-1)
    return (s * masks[..., 0:1] + r * masks[..., 1:2] + wd * masks[..., 2:3]).astype(np.float32)


KINDS: dict[str, Callable[..., np.ndarray]] = {
    "sand": sand, "rock": rock, "weed": weed, "pool_tiles": pool_tiles, "plastic": plastic,
    "cloth": cloth, "mix": mix,
}


def make_texture(spec: dict[str, Any], size_m: tuple[float, float], rng: np.random.Generator,
                 field_name: str = "texture", wrap: bool = False, max_texels: int = 16_000_000) -> Texture:
    """A texture of kind ``spec['kind']`` covering ``size_m`` = (width, height) metres at ``spec['texel_m']``."""
    if not isinstance(spec, dict) or "kind" not in spec:
        raise ConfigError("expected a mapping with 'kind' (one of " + ", ".join(KINDS) + ")", field=field_name)
    kind = spec["kind"]
    if kind not in KINDS:
        raise ConfigError(f"expected one of {', '.join(KINDS)}, got {kind!r}", field=f"{field_name}.kind")
    h, w, texel = _shape_for(size_m, float(spec.get("texel_m", 0.0005)), max_texels)
    params = {k: v for k, v in spec.items() if k not in ("kind", "texel_m")}
    try:
        img = KINDS[kind]((h, w), texel, params, rng)
    except ConfigError as e:
        raise ConfigError(str(e).split(": ", 1)[-1], field=f"{field_name}.{e.field}") from None
    # The actual texel may differ slightly from the requested one after rounding to whole texels.
    return Texture.from_linear(img, texel_m=0.5 * (size_m[0] / w + size_m[1] / h), wrap=wrap, name=kind)


# --- printed targets -------------------------------------------------------------------------

def aruco_dictionary(name: str):
    """``cv2.aruco`` predefined dictionary by name (``DICT_4X4_50``); ConfigError if unknown."""
    code = getattr(cv2.aruco, str(name), None)
    if not isinstance(code, int) or not str(name).startswith("DICT_"):
        raise ConfigError(f"expected a cv2.aruco dictionary name such as DICT_4X4_50, got {name!r}",
                          field="dictionary")
    return cv2.aruco.getPredefinedDictionary(code)


def print_albedo(binary: np.ndarray, black: float, white: float) -> np.ndarray:
    """A printed black/white pattern (uint8 0/255 image) as linear RGB albedo (matte ink and paper)."""
    a = np.where(binary[..., None] > 127, white, black).astype(np.float32)
    return np.repeat(a, 3, axis=2)


def aruco_texture(dictionary: str, marker_id: int, module_px: int, border_modules: int,
                  size_m: float, black: float, white: float) -> Texture:
    """An ArUco marker with a white quiet zone of ``border_modules`` modules; ``size_m`` is the black square side."""
    d = aruco_dictionary(dictionary)
    n = d.markerSize + 2                               # data bits + the black border, in modules
    side = n * module_px
    img = cv2.aruco.generateImageMarker(d, int(marker_id), side, borderBits=1)
    pad = border_modules * module_px
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return Texture.from_linear(print_albedo(img, black, white), texel_m=size_m / side, name=f"aruco{marker_id}",
                               min_size=module_px // 4 or 1)


def checkerboard_texture(squares: tuple[int, int], square_px: int, margin_squares: float,
                         square_m: float, black: float, white: float) -> Texture:
    """A chessboard of ``squares`` = (cols, rows) squares with a white margin; the top-left square is black."""
    cols, rows = squares
    yy, xx = np.mgrid[0:rows * square_px, 0:cols * square_px]
    img = np.where(((xx // square_px) + (yy // square_px)) % 2 == 0, 0, 255).astype(np.uint8)
    pad = int(round(margin_squares * square_px))
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return Texture.from_linear(print_albedo(img, black, white), texel_m=square_m / square_px, name="checkerboard",
                               min_size=2)


def charuco_texture(squares: tuple[int, int], square_m: float, marker_m: float, dictionary: str,
                    square_px: int, margin_squares: float, black: float, white: float) -> tuple[Texture, Any]:
    """A ChArUco board image (cv2.aruco.CharucoBoard.generateImage) with a white margin, and the board object."""
    d = aruco_dictionary(dictionary)
    board = cv2.aruco.CharucoBoard((int(squares[0]), int(squares[1])), float(square_m), float(marker_m), d)
    pad = int(round(margin_squares * square_px))
    size = (int(squares[0]) * square_px + 2 * pad, int(squares[1]) * square_px + 2 * pad)
    img = board.generateImage(size, marginSize=pad, borderBits=1)
    return Texture.from_linear(print_albedo(img, black, white), texel_m=square_m / square_px,
                               name="charuco", min_size=2), board
