"""Surface rugosity: 3D surface area over planar area (the reef-ecology chain-and-tape index).

The surface is the DEM draped as a triangulated height field (two triangles per 2×2 block of
pixel centres), so the index is that of the surface a chain laid from above would follow
(Risk 1972; DEM form: Friedman et al. 2012). It is computed at ``resolution`` (the chain's
link, a few GSD): noise at the finest GSD would otherwise count as roughness. Only quads whose
four corners are mapped count, in the numerator (their 3D area) and the denominator (their
planar area) alike, so a partly mapped cell is measured on its mapped part.
"""
from __future__ import annotations

import numpy as np


def block_mean(height: np.ndarray, factor: int) -> np.ndarray:
    """Average over factor×factor blocks, NaN-aware (a block with any NaN is NaN)."""
    f = int(factor)
    if f <= 1:
        return height.astype(float)
    H, W = (height.shape[0] // f) * f, (height.shape[1] // f) * f
    b = height[:H, :W].astype(float).reshape(H // f, f, W // f, f)
    return b.mean(axis=(1, 3))


def quad_areas(height: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """3D area [H−1,W−1] of each quad of the height field (NaN where a corner is missing), planar area."""
    z = height.astype(float)
    a, b, c, d = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]   # TL TR BL BR
    s = float(spacing)

    def tri(z0, z1, z2, e1, e2):
        # triangle with corners at (0,0,z0), e1 + (z1), e2 + (z2) in the plane coordinates
        u = np.stack([np.full_like(z0, e1[0]), np.full_like(z0, e1[1]), z1 - z0], axis=-1)
        v = np.stack([np.full_like(z0, e2[0]), np.full_like(z0, e2[1]), z2 - z0], axis=-1)
        return 0.5 * np.linalg.norm(np.cross(u, v), axis=-1)

    # TL-TR-BL and TR-BR-BL (x right, y down the image; areas are orientation-free)
    area = tri(a, b, c, (s, 0.0), (0.0, s)) + tri(d, c, b, (-s, 0.0), (0.0, -s))
    return area, np.where(np.isfinite(area), s * s, np.nan)


def rugosity(height: np.ndarray, gsd: float, resolution: float, cell: float | None = None,
             min_cell_coverage: float = 0.5) -> tuple[float, np.ndarray | None, float]:
    """Whole-map rugosity, the per-cell map (cells of side ``cell``, NaN = too little mapped), the spacing used.

    ``height`` is the DEM [H,W] (m, NaN = unmapped) at ``gsd``; it is block-averaged to
    about ``resolution`` first.
    """
    f = max(1, int(round(float(resolution) / float(gsd))))
    z = block_mean(height, f)
    s = gsd * f
    area, planar = quad_areas(z, s)
    ok = np.isfinite(area)
    whole = float(area[ok].sum() / planar[ok].sum()) if ok.any() else float("nan")
    if cell is None:
        return whole, None, s
    n = max(1, int(round(float(cell) / s)))
    Hq, Wq = area.shape
    Hc, Wc = -(-Hq // n), -(-Wq // n)
    A = np.zeros((Hc * n, Wc * n))
    P = np.zeros((Hc * n, Wc * n))
    A[:Hq, :Wq] = np.where(ok, area, 0.0)
    P[:Hq, :Wq] = np.where(ok, planar, 0.0)
    A = A.reshape(Hc, n, Wc, n).sum(axis=(1, 3))
    P = P.reshape(Hc, n, Wc, n).sum(axis=(1, 3))
    cell_area = (n * s) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.where(P >= min_cell_coverage * cell_area, A / P, np.nan)
    return whole, per, s
