"""Two-view relative pose from matched points by the essential matrix, with the checks that make it usable.

A small estimator (COLMAP's estimators/ style): the 5-point RANSAC and recoverPose of OpenCV, then
a triangulation check, so that a pose is returned only when enough matches lie in front of both
cameras with parallax. Used by the final registration of leftover frames and by gap closure.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from vbm.geometry.triangulation import checked_triangulation


def essential_two_view(x1: np.ndarray, x2: np.ndarray, tv: dict[str, Any], f: float, seed: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The relative pose of two views from matched normalised points ``x1`` -> ``x2`` (5-point
    RANSAC, Nistér; ``registration.two_view``'s thresholds ``tv``), checked: enough inliers in
    front of both cameras that triangulate with ``min_parallax_deg`` and a median parallax of
    ``min_median_parallax_deg``. Returns (T_rel view 1 -> view 2 with a unit baseline, the
    matches kept by recoverPose, their points in view 1's camera, which of those triangulated),
    or None. Shared by a leftover frame's two-view registration (``registration``) and gap closure's joints."""
    n_min = int(tv["min_inliers"])
    cv2.setRNGSeed(seed)
    E, inl = cv2.findEssentialMat(x1, x2, np.eye(3), cv2.RANSAC, 0.999, float(tv["ransac_px"]) / f)
    if E is None or E.shape != (3, 3) or inl is None or int(inl.sum()) < n_min:
        return None
    _, R, t, inl2 = cv2.recoverPose(E, x1, x2, np.eye(3), mask=inl.copy())
    good = inl2.ravel() > 0
    if int(good.sum()) < n_min:
        return None
    T_rel = np.eye(4)
    T_rel[:3, :3], T_rel[:3, 3] = R, t.ravel()
    X1, ok, par = checked_triangulation(np.eye(4), T_rel, x1[good], x2[good], float(tv["ransac_px"]) / f,
                                        np.deg2rad(float(tv["min_parallax_deg"])))
    if int(ok.sum()) < n_min or np.rad2deg(np.median(par[ok])) < float(tv["min_median_parallax_deg"]):
        return None
    return T_rel, good, X1, ok
