"""Numba kernels of the flat-port camera: exact refraction through one thick flat window.

Geometry (camera frame, metres): the lens centre is the origin, the window's unit normal n
points into the water; the inner glass surface is the plane n·X = d, the outer one
n·X = d + t. Indices: mu_g = n_air/n_glass, mu_w = n_air/n_water.

Forward projection works in the plane of refraction (Agrawal et al., CVPR 2012, "A theory
of multi-layer flat refractive geometry", §3): it contains the axis (origin, n) and the
point, and every segment of the light path lies in it. With s = sin θ_air, the radial
distance of the point from the axis is reached when

    f(s) = d s/√(1-s²) + t μg s/√(1-μg² s²) + h μw s/√(1-μw² s²) - ρ = 0,   h = n·X - d - t,

since sin θ_glass = μg s and sin θ_water = μw s (Snell). Each term is increasing and convex
in s, with f'(s) = d/(1-s²)^{3/2} + t μg/(1-μg²s²)^{3/2} + h μw/(1-μw²s²)^{3/2}, so a
Halley iteration kept inside a shrinking bisection bracket [lo, hi] always converges.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from vbm.camera._lens_kernels import project_dir, unproject_pix

_MAX_ITERS = 100


@njit(cache=True, fastmath=False)
def solve_sin_air(rho, h, d, t, mu_g, mu_w, s0):
    """Root s in [0, s_max) of f(s) above; returns (s, ok). ``s0`` is a starting guess."""
    s_max = 1.0
    if mu_g > 1.0:
        s_max = min(s_max, 1.0 / mu_g)
    if mu_w > 1.0:
        s_max = min(s_max, 1.0 / mu_w)
    lo = 0.0
    hi = s_max
    s = s0
    if not (s > lo and s < hi):
        s = 0.5 * (lo + hi)
    for _ in range(_MAX_ITERS):
        q0 = 1.0 - s * s
        qg = 1.0 - mu_g * mu_g * s * s
        qw = 1.0 - mu_w * mu_w * s * s
        r0 = 1.0 / math.sqrt(q0)
        rg = 1.0 / math.sqrt(qg)
        rw = 1.0 / math.sqrt(qw)
        f = s * (d * r0 + t * mu_g * rg + h * mu_w * rw) - rho
        if f < 0.0:
            lo = s
        elif f == 0.0:
            return s, True
        else:  # f > 0, or NaN/inf at the grazing end of the bracket
            hi = s
        # Halley's step (cubic convergence) from f' and f'' = 3 s Σ a_i b_i² (1 - b_i² s²)^{-5/2}.
        rg3 = rg * rg * rg
        rw3 = rw * rw * rw
        r03 = r0 * r0 * r0
        df = d * r03 + t * mu_g * rg3 + h * mu_w * rw3
        d2f = 3.0 * s * (d * r03 * r0 * r0 + t * mu_g * mu_g * mu_g * rg3 * rg * rg
                         + h * mu_w * mu_w * mu_w * rw3 * rw * rw)
        den = 2.0 * df * df - f * d2f
        s_new = s - 2.0 * f * df / den if den > 0.0 else -1.0
        if not (s_new > lo and s_new < hi):
            s_new = 0.5 * (lo + hi)
        if abs(s_new - s) <= 2e-16 * s_new or hi - lo <= 2e-16 * hi:
            s = s_new
            break
        s = s_new
    if hi >= s_max and s_max - s < 1e-15:
        return np.nan, False  # no root below s_max: the point is out of reach
    return s, True


@njit(cache=True, fastmath=False)
def project_flatport_point(X, Y, Z, code, lp, nx, ny, nz, d, t, mu_g, mu_w):
    """Pixel (u, v, ok) of one water point (X, Y, Z) in the lens frame (NaN and False where invalid)."""
    z_v = d * (1.0 - 1.0 / mu_w) + t * (1.0 - mu_g / mu_w)
    zn = X * nx + Y * ny + Z * nz
    h = zn - d - t
    if not (h >= 0.0):  # the point must be in the water, beyond the outer glass surface
        return np.nan, np.nan, False
    ex, ey, ez = X - zn * nx, Y - zn * ny, Z - zn * nz
    rho = math.sqrt(ex * ex + ey * ey + ez * ez)
    ok = True
    if rho > 1e-300:
        # Start from the paraxial solution: the water ray seems to come from the axis point
        # z_v = d (1 - 1/μw) + t (1 - μg/μw); Snell takes its angle back to air.
        dz = zn - z_v
        s0 = rho / math.sqrt(rho * rho + dz * dz) / mu_w
        s, ok = solve_sin_air(rho, h, d, t, mu_g, mu_w, s0)
        c = math.sqrt(1.0 - s * s)
        k = s / rho
        vx, vy, vz = c * nx + k * ex, c * ny + k * ey, c * nz + k * ez
    else:
        vx, vy, vz = nx, ny, nz
    if not ok:
        return np.nan, np.nan, False
    u, v, ok = project_dir(code, lp, vx, vy, vz)
    if not ok:
        return np.nan, np.nan, False
    return u, v, True


@njit(cache=True, fastmath=False)
def project_flatport(P, code, lp, n, d, t, mu_g, mu_w):
    """Pixels [N,2] (NaN where invalid) and validity [N] of water points P [N,3]."""
    m = P.shape[0]
    px = np.empty((m, 2))
    valid = np.empty(m, dtype=np.bool_)
    for i in range(m):
        u, v, ok = project_flatport_point(P[i, 0], P[i, 1], P[i, 2], code, lp, n[0], n[1], n[2], d, t, mu_g, mu_w)
        px[i, 0] = u
        px[i, 1] = v
        valid[i] = ok
    return px, valid


@njit(cache=True, fastmath=False)
def refract(vx, vy, vz, nx, ny, nz, mu):
    """Vector Snell's law: unit v through an interface with unit normal n (n·v > 0), mu = n1/n2.

    v' = mu v + (√(1 - mu²(1 - (n·v)²)) - mu n·v) n; returns (v', ok) with ok False on total
    internal reflection.
    """
    c = vx * nx + vy * ny + vz * nz
    k = 1.0 - mu * mu * (1.0 - c * c)
    if k < 0.0:
        return 0.0, 0.0, 0.0, False
    g = math.sqrt(k) - mu * c
    return mu * vx + g * nx, mu * vy + g * ny, mu * vz + g * nz, True


@njit(cache=True, fastmath=False)
def unproject_flatport_pix(u, v, code, lp, nx, ny, nz, d, t, mu_g, mu_gw):
    """(ox, oy, oz, wx, wy, wz, ok): the ray of pixel (u, v) in water, from its point on the outer
    glass surface, unit direction; ``mu_gw`` = n_glass/n_water. NaN and False where invalid."""
    vx, vy, vz, ok = unproject_pix(code, lp, u, v)
    c0 = vx * nx + vy * ny + vz * nz
    if not (ok and c0 > 0.0):
        return np.nan, np.nan, np.nan, np.nan, np.nan, np.nan, False
    a = d / c0
    ox, oy, oz = a * vx, a * vy, a * vz           # on the inner surface
    wx, wy, wz, ok = refract(vx, vy, vz, nx, ny, nz, mu_g)
    if ok:
        c1 = wx * nx + wy * ny + wz * nz
        b = t / c1
        ox, oy, oz = ox + b * wx, oy + b * wy, oz + b * wz   # on the outer surface
        wx, wy, wz, ok = refract(wx, wy, wz, nx, ny, nz, mu_gw)
    if not ok:
        return np.nan, np.nan, np.nan, np.nan, np.nan, np.nan, False
    inv = 1.0 / math.sqrt(wx * wx + wy * wy + wz * wz)
    return ox, oy, oz, wx * inv, wy * inv, wz * inv, True


@njit(cache=True, fastmath=False)
def unproject_flatport(px, code, lp, n, d, t, mu_g, mu_gw):
    """Ray origins on the outer glass surface [N,3] and unit water directions [N,3] of pixels [N,2].

    ``mu_gw`` = n_glass/n_water. NaN rows and valid False where the lens cannot unproject
    the pixel, the air ray misses the window, or it is totally reflected.
    """
    m = px.shape[0]
    org = np.empty((m, 3))
    dirs = np.empty((m, 3))
    valid = np.empty(m, dtype=np.bool_)
    for i in range(m):
        ox, oy, oz, wx, wy, wz, ok = unproject_flatport_pix(px[i, 0], px[i, 1], code, lp, n[0], n[1], n[2],
                                                            d, t, mu_g, mu_gw)
        org[i, 0], org[i, 1], org[i, 2] = ox, oy, oz
        dirs[i, 0], dirs[i, 1], dirs[i, 2] = wx, wy, wz
        valid[i] = ok
    return org, dirs, valid


@njit(cache=True, fastmath=False, inline="always")
def project_any(code, lp, hp, X, Y, Z):
    """Pixel (u, v, ok) of a point through a central lens (``hp`` empty) or behind a flat port,
    ``hp`` = [nx, ny, nz, d, t, mu_g, mu_w, mu_gw] (``housing_kernel_params``): one kernel for both."""
    if hp.shape[0] == 0:
        return project_dir(code, lp, X, Y, Z)
    return project_flatport_point(X, Y, Z, code, lp, hp[0], hp[1], hp[2], hp[3], hp[4], hp[5], hp[6])


@njit(cache=True, fastmath=False, inline="always")
def unproject_any(code, lp, hp, u, v):
    """(ox, oy, oz, dx, dy, dz, ok): the ray of pixel (u, v), from the origin for a central lens
    (``hp`` empty), from the outer glass surface behind a flat port (see ``project_any``)."""
    if hp.shape[0] == 0:
        dx, dy, dz, ok = unproject_pix(code, lp, u, v)
        return 0.0, 0.0, 0.0, dx, dy, dz, ok
    return unproject_flatport_pix(u, v, code, lp, hp[0], hp[1], hp[2], hp[3], hp[4], hp[5], hp[7])
