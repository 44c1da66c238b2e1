"""Monocular two-view initialisation with homography-vs-essential model selection.

Follows ORB-SLAM (Mur-Artal et al. 2015, §IV): fit a homography and an essential matrix in
parallel, score both with the symmetric-transfer chi² score, pick the homography when
R_H = S_H / (S_H + S_E) > 0.45, recover the motion, triangulate and accept only if enough
points triangulate with enough parallax. A pure rotation is explained by a homography with
zero parallax and is refused — the tracker keeps trying until translation starts.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.geometry.triangulation import checked_triangulation

# chi² thresholds at 95 % (σ = 1 px): 1 DoF for the epipolar distance, 2 DoF for transfer.
_CHI2_1 = 3.841
_CHI2_2 = 5.991


@dataclass
class InitResult:
    """Outcome of one initialisation attempt (``ok`` False gives the reason)."""

    ok: bool
    reason: str
    model: str = ""
    ratio_h: float = float("nan")
    T_cw: np.ndarray | None = None      # second view, world = first view, median depth 1
    X: np.ndarray | None = None         # [N,3] points (NaN where not good)
    good: np.ndarray | None = None      # [N] which correspondences gave a good point
    median_parallax_deg: float = 0.0
    n_good: int = 0


def _score_h(H: np.ndarray, x1: np.ndarray, x2: np.ndarray, f: float) -> float:
    def transfer(Hm, a):
        p = np.c_[a, np.ones(len(a))] @ Hm.T
        return p[:, :2] / p[:, 2:3]
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return 0.0
    d21 = np.sum(((transfer(H, x1) - x2) * f) ** 2, 1)
    d12 = np.sum(((transfer(Hi, x2) - x1) * f) ** 2, 1)
    s = np.where(d21 < _CHI2_2, _CHI2_2 - d21, 0.0) + np.where(d12 < _CHI2_2, _CHI2_2 - d12, 0.0)
    return float(np.nansum(s))


def _score_e(E: np.ndarray, x1: np.ndarray, x2: np.ndarray, f: float) -> float:
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    l2 = h1 @ E.T            # epipolar lines in image 2
    l1 = h2 @ E              # in image 1
    num = np.sum(h2 * l2, 1) ** 2
    d2 = num / (l2[:, 0] ** 2 + l2[:, 1] ** 2 + 1e-300) * f * f
    d1 = num / (l1[:, 0] ** 2 + l1[:, 1] ** 2 + 1e-300) * f * f
    # ORB-SLAM scores the fundamental matrix with Γ = chi²(2 DoF) on inliers of chi²(1 DoF)
    s = np.where(d2 < _CHI2_1, _CHI2_2 - d2, 0.0) + np.where(d1 < _CHI2_1, _CHI2_2 - d1, 0.0)
    return float(np.nansum(s))


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def initialize(x1: np.ndarray, x2: np.ndarray, f: float, cfg: dict[str, Any]) -> InitResult:
    """Try to initialise from correspondences x1 ↔ x2 [N,2] (normalised coordinates).

    ``f`` converts normalised units to pixels for the thresholds; ``cfg`` is the
    ``initializer`` section of configs/track.yaml.
    """
    n = len(x1)
    if n < int(cfg["min_matches"]):
        return InitResult(False, f"only {n} correspondences")
    x1 = np.ascontiguousarray(x1, np.float64)
    x2 = np.ascontiguousarray(x2, np.float64)
    flow_px = np.median(np.linalg.norm(x2 - x1, axis=1)) * f
    if flow_px < float(cfg["min_flow_px"]):
        return InitResult(False, f"median image motion {flow_px:.1f} px is too small")
    thr = float(cfg["ransac_px"]) / f
    I3 = np.eye(3)
    H, mh = cv2.findHomography(x1, x2, cv2.RANSAC, thr, maxIters=int(cfg["ransac_iterations"]),
                               confidence=0.999)
    try:
        E, me = cv2.findEssentialMat(x1, x2, I3, cv2.RANSAC, 0.999, thr, int(cfg["ransac_iterations"]))
    except cv2.error:  # degenerate input (e.g. exact pure rotation) can break the 5-point solver
        E, me = None, None
    if E is not None and E.shape[0] > 3:  # several solutions: keep the first
        E = E[:3]
    sh = _score_h(H, x1, x2, f) if H is not None else 0.0
    se = _score_e(E, x1, x2, f) if E is not None else 0.0
    if sh + se <= 0:
        return InitResult(False, "neither a homography nor an essential matrix fits")
    rh = sh / (sh + se)
    max_err = float(cfg["max_reproj_px"]) / f
    min_par = np.deg2rad(float(cfg["min_point_parallax_deg"]))
    candidates: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
    if rh > float(cfg["ratio_h_threshold"]):
        model = "homography"
        inl = mh.ravel().astype(bool)
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, I3)
        for R, t in zip(Rs, ts):
            T = _pose(R, t)
            X, good, par = checked_triangulation(np.eye(4), T, x1, x2, max_err, min_par)
            good &= inl
            candidates.append((int(good.sum()), T, X, good))
    else:
        model = "essential"
        inl = me.ravel().astype(bool)
        R1, R2, t = cv2.decomposeEssentialMat(E)
        for R in (R1, R2):
            for s in (1.0, -1.0):
                T = _pose(R, s * t)
                X, good, par = checked_triangulation(np.eye(4), T, x1, x2, max_err, min_par)
                good &= inl
                candidates.append((int(good.sum()), T, X, good))
    candidates.sort(key=lambda c: -c[0])
    best_n, T, X, good = candidates[0]
    second = candidates[1][0] if len(candidates) > 1 else 0
    res = InitResult(False, "", model, rh)
    if best_n < int(cfg["min_triangulated"]):
        res.reason = f"{model}: only {best_n} points triangulate with parallax"
        return res
    if second > float(cfg["ambiguity_ratio"]) * best_n:
        res.reason = f"{model}: ambiguous motion ({best_n} vs {second} points)"
        return res
    if best_n < float(cfg["min_good_fraction"]) * max(1, int(inl.sum())):
        res.reason = f"{model}: only {best_n} of {int(inl.sum())} inliers triangulate well"
        return res
    from vbm.geometry.triangulation import camera_centre, parallax_angles
    par = parallax_angles(X[good], np.zeros(3), camera_centre(T))
    med = float(np.rad2deg(np.median(par)))
    if med < float(cfg["min_median_parallax_deg"]):
        res.reason = f"{model}: median parallax {med:.2f}° is too small"
        return res
    # Scale: median scene depth in the first view = 1 (ORB-SLAM §IV, step 5).
    depth = np.median(X[good, 2])
    X = X / depth
    T = T.copy()
    T[:3, 3] /= depth
    Xo = np.full_like(X, np.nan)
    Xo[good] = X[good]
    return InitResult(True, "ok", model, rh, T, Xo, good, med, best_n)
