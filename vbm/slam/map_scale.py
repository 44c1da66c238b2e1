"""Relative scale of two monocular maps seen from one shared camera.

Two maps that share a frame (a map begun at a loss from the last frame the old one posed, or two
frames registered to each other) differ by an unknown scale. It is read from the depths both maps
give to the same image places (``depth_log_ratios`` with ``log_ratio_stats``: median log ratio,
spread, standard error), or, where they share too few places, from the seabed plane each map's
points lie on (``plane_scale``). Used by the atlas's bridges and by registration.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from vbm.geometry.plane import plane_from_origin
from vbm.slam.tracking import project


def log_ratio_stats(lr: np.ndarray) -> tuple[float, float, float]:
    """Median, robust spread (MAD as a std) and the median's standard error of log depth ratios
    (1.2533 sigma / sqrt(n) for a normal spread: the scale's uncertainty)."""
    if not len(lr):
        return float("nan"), float("nan"), float("nan")
    med = float(np.median(lr))
    spread = float(1.4826 * np.median(np.abs(lr - med)))
    return med, spread, 1.2533 * spread / np.sqrt(len(lr))


def seabed_plane(P: np.ndarray, n_min: int) -> tuple[float, np.ndarray, float, int] | None:
    """Robust plane through points P [N,3] in a camera's frame: (distance of the camera centre from it,
    unit normal, robust residual spread over that distance, points kept); None with fewer than
    ``n_min`` points. Least squares (SVD), refitted three times on the points within 2.5 robust
    standard deviations of it (relief, mismatched points)."""
    P = P[np.all(np.isfinite(P), 1) & (P[:, 2] > 0)]
    if len(P) < n_min:
        return None
    for _ in range(3):
        c = P.mean(0)
        n = np.linalg.svd(P - c, full_matrices=False)[2][2]
        r = (P - c) @ n
        sd = 1.4826 * float(np.median(np.abs(r - np.median(r)))) + 1e-12
        keep = np.abs(r - np.median(r)) < 2.5 * sd
        if keep.sum() < n_min:
            return None
        P = P[keep]
    return plane_from_origin(P)


def plane_scale(P_old: np.ndarray, P_new: np.ndarray, cfg: dict[str, Any]) -> tuple[float, float] | None:
    """Log scale (old / new) of two maps seen from one shared camera, from the seabed plane each
    map's points lie on, when they share too few image places for depth ratios (a low frame rate:
    the two maps' points sit in different parts of the shared frame). Both planes, in that camera's
    frame, must fit their points (residuals within ``max_residual`` of the distance) and agree in
    direction (``max_angle_deg``); the scale is the ratio of the camera's distances to them.
    Returns (log scale, its standard error) or None. Assumes a seabed smooth at the scale of one
    view (a slope, not a cliff), which the two checks test."""
    n_min = int(cfg["min_points"])
    po, pn = seabed_plane(P_old, n_min), seabed_plane(P_new, n_min)
    if po is None or pn is None:
        return None
    (do, no, ro, ko), (dn, nn, rn, kn) = po, pn
    if max(ro, rn) > float(cfg["max_residual"]) or \
            abs(float(no @ nn)) < np.cos(np.deg2rad(float(cfg["max_angle_deg"]))):
        return None
    return float(np.log(do / dn)), float(np.hypot(ro / np.sqrt(ko), rn / np.sqrt(kn)))


def depth_log_ratios(T_old: np.ndarray, X_old: np.ndarray, T_new: np.ndarray, X_new: np.ndarray,
                      r: float) -> np.ndarray:
    """Log depth ratios (old / new) of two maps' points seen from one camera (T_old, T_new: that
    camera in each map), each old point paired with the nearest new one within ``r`` (normalised
    image units)."""
    xo, zo = project(T_old, X_old)
    xn, zn = project(T_new, X_new)
    ok_o, ok_n = zo > 0, zn > 0
    if not ok_o.any() or not ok_n.any():
        return np.zeros(0)
    xo, zo, xn, zn = xo[ok_o], zo[ok_o], xn[ok_n], zn[ok_n]
    d, j = cKDTree(xn).query(xo, k=1, distance_upper_bound=r)
    hit = np.isfinite(d)
    return np.log(zo[hit] / zn[j[hit]])
