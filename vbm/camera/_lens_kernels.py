"""Numba kernels for the central lens models (pinhole, OpenCV/rational, Kannala–Brandt).

All models share one parameter vector so that the flat-port kernels can call the same
per-point functions for any lens:

    p = [fx, fy, cx, cy, c0, c1, c2, c3, c4, c5, c6, c7, limit]

- RADTAN (``opencv`` and ``rational``): c = k1 k2 p1 p2 k3 k4 k5 k6 (OpenCV's order);
  limit = largest normalised radius² where r·radial(r) is still increasing (inf if never folds).
- FISHEYE (Kannala–Brandt as cv2.fisheye): c = k1 k2 k3 k4 0 0 0 0; limit = largest incidence
  angle θ (rad) where θd(θ) is still increasing.
- PINHOLE: c unused (zero), limit = inf.

Per-point functions work on directions (X, Y, Z) so a ray in air can be projected without
dividing by z first.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

PINHOLE = 0
RADTAN = 1
FISHEYE = 2
N_PARAMS = 13

_NEWTON_ITERS = 40


@njit(cache=True, fastmath=False)
def _radtan_distort(p, x, y):
    """OpenCV's distortion (cv::projectPoints) of normalised (x, y) -> distorted (xd, yd)."""
    r2 = x * x + y * y
    num = 1.0 + r2 * (p[4] + r2 * (p[5] + r2 * p[8]))
    den = 1.0 + r2 * (p[9] + r2 * (p[10] + r2 * p[11]))
    radial = num / den
    xy2 = 2.0 * x * y
    xd = x * radial + p[6] * xy2 + p[7] * (r2 + 2.0 * x * x)
    yd = y * radial + p[6] * (r2 + 2.0 * y * y) + p[7] * xy2
    return xd, yd


@njit(cache=True, fastmath=False)
def _radtan_undistort(p, xd, yd):
    """Invert the OpenCV distortion by Newton's method with the analytic 2×2 Jacobian.

    Step-halving keeps the residual decreasing; returns (x, y, ok), ok False if the point is
    not reached inside the monotonic radius p[12] (beyond the lens model's fold).
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11]
    # Start from one fixed-point step x = xd / radial(xd) (OpenCV's iteration), then Newton.
    r2 = xd * xd + yd * yd
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    if radial > 0.0:
        x = xd / radial
        y = yd / radial
    else:
        x = xd
        y = yd
    ex, ey = _radtan_distort(p, x, y)
    ex -= xd
    ey -= yd
    res = ex * ex + ey * ey
    for it in range(_NEWTON_ITERS):
        if res < 1e-32:
            break
        r2 = x * x + y * y
        a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        radial = a / b
        # d(radial)/d(r2) = (a' b - a b') / b²
        da = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        db = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
        g = (da * b - a * db) / (b * b)
        j11 = radial + 2.0 * x * x * g + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * g + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * g + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j12
        if det == 0.0:
            return np.nan, np.nan, False
        dx = (j22 * ex - j12 * ey) / det
        dy = (j11 * ey - j12 * ex) / det
        # Step halving: accept the first step that does not increase the residual.
        step = 1.0
        for _ in range(30):
            xn = x - step * dx
            yn = y - step * dy
            exn, eyn = _radtan_distort(p, xn, yn)
            exn -= xd
            eyn -= yd
            resn = exn * exn + eyn * eyn
            if resn <= res or step < 1e-6:
                break
            step *= 0.5
        x, y, ex, ey, res = xn, yn, exn, eyn, resn
        if abs(dx) + abs(dy) < 1e-16 * (1.0 + abs(x) + abs(y)):
            break
    r2 = x * x + y * y
    scale = 1.0 + xd * xd + yd * yd
    if not (r2 <= p[12]) or not (res <= 1e-24 * scale):
        return np.nan, np.nan, False
    return x, y, True


@njit(cache=True, fastmath=False)
def _kb_theta_d(p, theta):
    t2 = theta * theta
    return theta * (1.0 + t2 * (p[4] + t2 * (p[5] + t2 * (p[6] + t2 * p[7]))))


@njit(cache=True, fastmath=False)
def project_dir(code, p, X, Y, Z):
    """Pixel (u, v, ok) of direction/point (X, Y, Z) in the camera frame."""
    if code == FISHEYE:
        rho = math.sqrt(X * X + Y * Y)
        theta = math.atan2(rho, Z)
        if not (theta <= p[12]):
            return np.nan, np.nan, False
        if rho > 0.0:
            s = _kb_theta_d(p, theta) / rho
            xd = X * s
            yd = Y * s
        else:
            xd = 0.0
            yd = 0.0
        return p[0] * xd + p[2], p[1] * yd + p[3], True
    if not (Z > 0.0):
        return np.nan, np.nan, False
    x = X / Z
    y = Y / Z
    if code == PINHOLE:
        return p[0] * x + p[2], p[1] * y + p[3], True
    if not (x * x + y * y <= p[12]):
        return np.nan, np.nan, False
    xd, yd = _radtan_distort(p, x, y)
    return p[0] * xd + p[2], p[1] * yd + p[3], True


@njit(cache=True, fastmath=False)
def unproject_pix(code, p, u, v):
    """Unit direction (dx, dy, dz, ok) of the ray through pixel (u, v)."""
    xd = (u - p[2]) / p[0]
    yd = (v - p[3]) / p[1]
    if code == FISHEYE:
        thd = math.sqrt(xd * xd + yd * yd)
        if thd == 0.0:
            return 0.0, 0.0, 1.0, True
        # Newton on θ(1 + k1θ² + ...) = θd; derivative 1 + 3k1θ² + 5k2θ⁴ + 7k3θ⁶ + 9k4θ⁸.
        theta = thd
        for _ in range(_NEWTON_ITERS):
            t2 = theta * theta
            f = _kb_theta_d(p, theta) - thd
            df = 1.0 + t2 * (3.0 * p[4] + t2 * (5.0 * p[5] + t2 * (7.0 * p[6] + t2 * 9.0 * p[7])))
            if df <= 0.0:
                return np.nan, np.nan, np.nan, False
            step = f / df
            theta -= step
            if theta < 0.0:
                theta = 0.5 * (theta + step)
            if abs(step) < 1e-16 * (1.0 + theta):
                break
        if not (theta <= p[12]) or not (abs(_kb_theta_d(p, theta) - thd) <= 1e-13 * (1.0 + thd)):
            return np.nan, np.nan, np.nan, False
        s = math.sin(theta) / thd
        return xd * s, yd * s, math.cos(theta), True
    if code == PINHOLE:
        x, y = xd, yd
    else:
        x, y, ok = _radtan_undistort(p, xd, yd)
        if not ok:
            return np.nan, np.nan, np.nan, False
    inv = 1.0 / math.sqrt(x * x + y * y + 1.0)
    return x * inv, y * inv, inv, True


@njit(cache=True)
def project_points(code, p, P):
    """Pixels [N,2] (NaN where invalid) and validity [N] of points P [N,3]."""
    n = P.shape[0]
    px = np.empty((n, 2))
    valid = np.empty(n, dtype=np.bool_)
    for i in range(n):
        u, v, ok = project_dir(code, p, P[i, 0], P[i, 1], P[i, 2])
        px[i, 0] = u
        px[i, 1] = v
        valid[i] = ok
    return px, valid


@njit(cache=True)
def unproject_pixels(code, p, px):
    """Unit directions [N,3] (NaN where invalid) and validity [N] of pixels [N,2]."""
    n = px.shape[0]
    d = np.empty((n, 3))
    valid = np.empty(n, dtype=np.bool_)
    for i in range(n):
        dx, dy, dz, ok = unproject_pix(code, p, px[i, 0], px[i, 1])
        d[i, 0] = dx
        d[i, 1] = dy
        d[i, 2] = dz
        valid[i] = ok
    return d, valid


@njit(cache=True)
def distort_normalized(code, p, xy):
    """Pixels [N,2] of undistorted normalised coordinates (x/z, y/z) [N,2]; NaN beyond the fold."""
    n = xy.shape[0]
    px = np.empty((n, 2))
    for i in range(n):
        u, v, ok = project_dir(code, p, xy[i, 0], xy[i, 1], 1.0)
        px[i, 0] = u
        px[i, 1] = v
    return px


@njit(cache=True)
def undistort_pixels(code, p, px):
    """Undistorted normalised coordinates [N,2] of pixels [N,2]; NaN where not invertible."""
    n = px.shape[0]
    xy = np.empty((n, 2))
    for i in range(n):
        dx, dy, dz, ok = unproject_pix(code, p, px[i, 0], px[i, 1])
        if ok and dz > 0.0:
            xy[i, 0] = dx / dz
            xy[i, 1] = dy / dz
        else:
            xy[i, 0] = np.nan
            xy[i, 1] = np.nan
    return xy
