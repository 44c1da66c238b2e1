"""Two-view triangulation and its checks (cheirality, parallax, reprojection), vectorised.

Poses are world-to-camera 4×4 matrices ``T_cw``; image points are undistorted normalised
coordinates (x/z, y/z). Linear DLT of Hartley & Zisserman, *Multiple View Geometry* §12.2.
"""
from __future__ import annotations

import numpy as np


def triangulate_dlt(T1_cw: np.ndarray, T2_cw: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """World points [N,3] from normalised observations x1, x2 [N,2] in two views (H&Z eq. 12.2).

    Points at infinity (homogeneous w ≈ 0) come back as NaN.
    """
    P1 = np.asarray(T1_cw, float)[:3, :]
    P2 = np.asarray(T2_cw, float)[:3, :]
    x1 = np.asarray(x1, float).reshape(-1, 2)
    x2 = np.asarray(x2, float).reshape(-1, 2)
    A = np.empty((len(x1), 4, 4))
    A[:, 0] = x1[:, 0:1] * P1[2] - P1[0]
    A[:, 1] = x1[:, 1:2] * P1[2] - P1[1]
    A[:, 2] = x2[:, 0:1] * P2[2] - P2[0]
    A[:, 3] = x2[:, 1:2] * P2[2] - P2[1]
    # Normalise rows so that the SVD weighs both views alike.
    A /= np.linalg.norm(A, axis=2, keepdims=True) + 1e-300
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1, :]
    w = Xh[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / w[:, None]
    X[np.abs(w) < 1e-12] = np.nan
    return X


def triangulate_midpoint(o1: np.ndarray, d1: np.ndarray, o2: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Midpoints [N,3] of the closest approach of rays o + s d (for non-central cameras' rays in water)."""
    w0 = o1 - o2
    a = np.sum(d1 * d1, 1)
    b = np.sum(d1 * d2, 1)
    c = np.sum(d2 * d2, 1)
    d = np.sum(d1 * w0, 1)
    e = np.sum(d2 * w0, 1)
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - c * d) / den
        t = (a * e - b * d) / den
    X = 0.5 * ((o1 + s[:, None] * d1) + (o2 + t[:, None] * d2))
    X[np.abs(den) < 1e-12] = np.nan
    return X


def intersect_rays(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The point [3] nearest (least squares) to the lines origins[i] + λ dirs[i], any number ≥ 2
    (multi-view midpoint; works for a flat port's refracted rays, which share no centre)."""
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]        # projectors orthogonal to each ray
    return np.linalg.solve(P.sum(axis=0), np.einsum("nij,nj->i", P, origins))


def camera_centre(T_cw: np.ndarray) -> np.ndarray:
    """Camera centre(s) in world coordinates, −Rᵀt, for poses [...,4,4]."""
    R = T_cw[..., :3, :3]
    t = T_cw[..., :3, 3]
    return -np.einsum("...ji,...j->...i", R, t)


def parallax_angles(X: np.ndarray, C1: np.ndarray, C2: np.ndarray) -> np.ndarray:
    """Angle (rad) at each point X [N,3] between the rays to camera centres C1 and C2 ([3] or [N,3])."""
    r1 = C1 - X
    r2 = C2 - X
    cos = np.sum(r1 * r2, 1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1) + 1e-300)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def project_normalized(T_cw: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates [N,2] and depths [N] of world points X [N,3] in camera T_cw."""
    Pc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = Pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Pc[:, :2] / z[:, None]
    return xn, z


def reprojection_errors(T_cw: np.ndarray, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Reprojection distance [N] in normalised units (multiply by f for pixels); inf behind the camera."""
    xn, z = project_normalized(T_cw, X)
    err = np.linalg.norm(xn - x, axis=1)
    err[~(z > 0)] = np.inf
    return err


def checked_triangulation(T1_cw: np.ndarray, T2_cw: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                          max_err: float, min_parallax: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate and keep only good points: (X[N,3], good[N], parallax[N] rad).

    A point is good when it is finite, in front of both cameras, reprojects within ``max_err``
    (normalised units) in both views and its parallax is at least ``min_parallax`` rad
    (ORB-SLAM's checks, Mur-Artal et al. 2015 §IV-B/§VI-B).
    """
    X = triangulate_dlt(T1_cw, T2_cw, x1, x2)
    finite = np.all(np.isfinite(X), axis=1)
    Xs = np.where(finite[:, None], X, 0.0)
    e1 = reprojection_errors(T1_cw, Xs, x1)
    e2 = reprojection_errors(T2_cw, Xs, x2)
    par = parallax_angles(Xs, camera_centre(T1_cw), camera_centre(T2_cw))
    good = finite & (e1 < max_err) & (e2 < max_err) & (par >= min_parallax)
    return X, good, par
