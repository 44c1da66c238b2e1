"""One camera pose per frame from all visible marker corners jointly.

Initial estimate: the points' viewing rays (``undistort`` for a central camera, ``unproject``
directions for the non-central flat port) as normalised image coordinates into OpenCV's PnP —
IPPE for a planar target (both of its solutions are kept: a lone marker's pose is ambiguous,
Schweighofer & Pinz, PAMI 2006), SQPnP otherwise. Then Levenberg–Marquardt on the pixel
reprojection error through the camera model's own ``project``, so the pose is exact for any
model, refraction included. The planar flip is rejected by the reprojection-error ratio of the
two refined solutions and, when that is inconclusive, by the rotation closest to the last pose.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vbm.camera.base import CameraModel
from vbm.geometry.lie import pose_inverse, rotation_angle, se3_exp


@dataclass
class PoseEstimate:
    """T_wc (camera-to-world), reprojection RMS (px) and how the pose was chosen."""

    T_wc: np.ndarray
    rms_px: float
    n_points: int
    ambiguous: bool = False       # planar flip could not be told apart by reprojection error
    alternative_rms_px: float = float("nan")   # RMS of the rejected IPPE solution, if any


def _apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return P @ T[:3, :3].T + T[:3, 3]


def reprojection(camera: CameraModel, T_cw: np.ndarray, world: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Residuals [N,2] (px) of world points projected with T_cw through ``camera`` (NaN where invalid)."""
    px, valid = camera.project(_apply(T_cw, world))
    r = px - pixels
    r[~valid] = np.nan
    return r


def rms(r: np.ndarray) -> float:
    """RMS of per-point pixel distances; inf when any point does not project."""
    if not np.all(np.isfinite(r)):
        return float("inf")
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def refine_pose(camera: CameraModel, T_cw: np.ndarray, world: np.ndarray, pixels: np.ndarray,
                iterations: int = 30, tolerance: float = 1e-10, step: float = 1e-7) -> tuple[np.ndarray, float]:
    """Levenberg–Marquardt on pixel reprojection error, T_cw ← exp(δ) T_cw, central-difference Jacobian.

    One ``project`` call per iteration evaluates all 12 perturbed poses at once (vectorised,
    and the only way to differentiate a model without closed-form derivatives, e.g. refraction).
    """
    n = len(world)
    E = np.concatenate([np.eye(6) * step, -np.eye(6) * step])          # 12 perturbations
    D = se3_exp(E)                                                     # [12,4,4]
    T = np.asarray(T_cw, dtype=float).copy()
    r = reprojection(camera, T, world, pixels)
    cost = np.sum(r * r) if np.all(np.isfinite(r)) else np.inf
    if not np.isfinite(cost):
        return T, float("inf")
    lam = 1e-3
    for _ in range(int(iterations)):
        Tk = D @ T                                                     # [12,4,4]
        P = np.einsum("kij,nj->kni", Tk[:, :3, :3], world) + Tk[:, None, :3, 3]
        px, valid = camera.project(P.reshape(-1, 3))
        px = px.reshape(12, n, 2)
        if not np.all(valid):
            break  # a perturbation leaves the model's domain: the pose is as good as it gets here
        J = ((px[:6] - px[6:]) / (2 * step)).reshape(6, 2 * n).T       # [2N,6]
        g = J.T @ r.ravel()
        H = J.T @ J
        improved = False
        for _ in range(10):
            A = H + lam * np.diag(np.maximum(np.diag(H), 1e-12))
            try:
                delta = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            T_new = se3_exp(delta) @ T
            r_new = reprojection(camera, T_new, world, pixels)
            c_new = np.sum(r_new * r_new) if np.all(np.isfinite(r_new)) else np.inf
            if c_new <= cost:
                T, r, cost = T_new, r_new, c_new
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved or np.linalg.norm(delta) < tolerance:
            break
    return T, rms(r)


def _rays_normalized(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (x/z, y/z) of the pixels' rays (for a flat port: of the water rays)."""
    if camera.is_central and hasattr(camera, "undistort"):
        return np.asarray(camera.undistort(pixels), dtype=float)
    _, d = camera.unproject(pixels)
    with np.errstate(invalid="ignore", divide="ignore"):
        return d[:, :2] / d[:, 2:3]


def is_planar(world: np.ndarray, rel_tol: float = 1e-6) -> bool:
    """True when the world points lie on one plane (IPPE applies, and so does its ambiguity)."""
    c = world - world.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[-1] <= rel_tol * max(s[0], 1e-300))


def initial_poses(camera: CameraModel, world: np.ndarray, pixels: np.ndarray) -> list[np.ndarray]:
    """Candidate T_cw from OpenCV PnP on normalised coordinates: 2 IPPE solutions if planar, else SQPnP."""
    import cv2

    xy = _rays_normalized(camera, pixels)
    ok = np.all(np.isfinite(xy), axis=1)
    if np.count_nonzero(ok) < 4:
        return []
    obj = np.ascontiguousarray(world[ok], dtype=np.float64)
    img = np.ascontiguousarray(xy[ok], dtype=np.float64)
    K, dist = np.eye(3), np.zeros(5)
    flag = cv2.SOLVEPNP_IPPE if is_planar(obj) else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=flag)
    except cv2.error:
        return []
    out = []
    for rv, tv in zip(rvecs[:n], tvecs[:n]):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.asarray(rv, dtype=float))[0]
        T[:3, 3] = np.asarray(tv, dtype=float).ravel()
        out.append(T)
    return out


def estimate_pose(camera: CameraModel, world: np.ndarray, pixels: np.ndarray, cfg: dict[str, Any] | None = None,
                  previous_T_wc: np.ndarray | None = None) -> PoseEstimate | None:
    """The camera pose that best explains the observed points, or None (too few points / no solution)."""
    cfg = cfg or {}
    world = np.asarray(world, dtype=float)
    pixels = np.asarray(pixels, dtype=float)
    if len(world) < int(cfg.get("min_points", 4)):
        return None
    cands = initial_poses(camera, world, pixels)
    if not cands:
        return None
    kw = dict(iterations=int(cfg.get("refine_iterations", 30)), tolerance=float(cfg.get("refine_tolerance", 1e-10)),
              step=float(cfg.get("jacobian_step", 1e-7)))
    refined = []
    for T in cands:
        Tr, e = refine_pose(camera, T, world, pixels, **kw)
        if np.isfinite(e) and np.all(_apply(Tr, world)[:, 2] > 0):  # the target must be in front
            refined.append((e, Tr))
    if not refined:
        return None
    refined.sort(key=lambda x: x[0])
    # both IPPE starts often converge to the same minimum: then there is no ambiguity
    unique = [refined[0]]
    for e, T in refined[1:]:
        if all(rotation_angle(T[:3, :3] @ U[:3, :3].T) > 1e-4 or
               np.linalg.norm(T[:3, 3] - U[:3, 3]) > 1e-5 * max(np.linalg.norm(U[:3, 3]), 1e-9)
               for _, U in unique):
            unique.append((e, T))
    refined = unique
    best_e, best_T = refined[0]
    ambiguous = False
    alt = float("nan")
    if len(refined) > 1:
        alt_e, alt_T = refined[1]
        alt = alt_e
        floor = float(cfg.get("ambiguity_floor_px", 0.1))
        if alt_e < float(cfg.get("ambiguity_ratio", 3.0)) * max(best_e, floor):
            # the reprojection errors cannot tell the two planar solutions apart
            if previous_T_wc is not None:
                R_prev = previous_T_wc[:3, :3]
                angles = [rotation_angle(pose_inverse(T)[:3, :3].T @ R_prev) for _, T in refined[:2]]
                k = int(np.argmin(angles))
                best_e, best_T = refined[k]
                alt = refined[1 - k][0]
            else:
                ambiguous = True
                if not cfg.get("keep_ambiguous", True):
                    return None
    return PoseEstimate(pose_inverse(best_T), best_e, len(world), ambiguous, alt)
