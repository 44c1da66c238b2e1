"""Central (single-viewpoint) camera fits with OpenCV: pinhole, opencv, rational, fisheye.

``calibrateCameraExtended`` gives the per-parameter standard deviations of the OpenCV
models; for the fisheye model they come from the Gauss–Newton covariance of a numerical
Jacobian (``covariance_from_jacobian``). Residuals are observed − projected, in pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import cv2
import numpy as np
from scipy.optimize import least_squares

from vbm.calibrate.board import Board
from vbm.calibrate.detection import View
from vbm.errors import DataError

CENTRAL_MODELS = ("pinhole", "opencv", "rational", "fisheye")
# camera.yaml coefficient names of each model, in OpenCV's vector order
COEFFS = {
    "pinhole": [],
    "opencv": ["k1", "k2", "p1", "p2", "k3"],
    "rational": ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"],
    "fisheye": ["k1", "k2", "k3", "k4"],
}


@dataclass
class Fit:
    """A fitted camera and how well it explains the views.

    ``camera`` is the camera.yaml field dict (build the model with ``camera_from_dict``);
    ``rvecs``/``tvecs`` map board to camera per view; ``residuals`` [n_i,2] observed − projected px;
    ``std`` per-parameter 1-sigma standard deviations (same keys as ``camera``'s numbers).
    """

    model: str
    camera: dict[str, Any]
    rms: float
    per_view_rms: np.ndarray
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    residuals: list[np.ndarray]
    std: dict[str, float] = field(default_factory=dict)
    view_names: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(sum(len(r) for r in self.residuals))


def view_points(views: list[View], board: Board) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per-view object points [n,3] float32 and image points [n,1,2] float32 for OpenCV."""
    obj = board.object_points()
    objs = [obj[v.ids].astype(np.float32) for v in views]
    imgs = [v.corners.reshape(-1, 1, 2).astype(np.float32) for v in views]
    return objs, imgs


def camera_dict(model: str, size: tuple[int, int], K: np.ndarray, dist: np.ndarray) -> dict[str, Any]:
    """camera.yaml fields of a central model from OpenCV's K and distortion vector."""
    d: dict[str, Any] = {"model": model, "width": int(size[0]), "height": int(size[1]),
                         "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
    dist = np.asarray(dist, dtype=float).ravel()
    for i, name in enumerate(COEFFS[model]):
        d[name] = float(dist[i]) if i < len(dist) else 0.0
    return d


def K_dist(cam: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV K and distortion vector of a central camera dict."""
    K = np.array([[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]])
    dist = np.array([cam.get(n, 0.0) for n in COEFFS[cam["model"]]], dtype=float)
    if cam["model"] == "pinhole":
        dist = np.zeros(5)
    return K, dist


def project_central(cam: dict[str, Any], obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """Pixels [n,2] of board points ``obj`` [n,3] seen with pose (rvec, tvec) by a central camera."""
    K, dist = K_dist(cam)
    o = np.asarray(obj, dtype=np.float64).reshape(-1, 1, 3)
    if cam["model"] == "fisheye":
        px, _ = cv2.fisheye.projectPoints(o, np.asarray(rvec, float).reshape(3, 1),
                                          np.asarray(tvec, float).reshape(3, 1), K, dist)
    else:
        px, _ = cv2.projectPoints(o, np.asarray(rvec, float).reshape(3, 1),
                                  np.asarray(tvec, float).reshape(3, 1), K, dist)
    return px.reshape(-1, 2)


def _residuals(cam: dict[str, Any], objs, imgs, rvecs, tvecs) -> list[np.ndarray]:
    return [im.reshape(-1, 2).astype(np.float64) - project_central(cam, o, r, t)
            for o, im, r, t in zip(objs, imgs, rvecs, tvecs)]


def rms_of(residuals: list[np.ndarray]) -> tuple[float, np.ndarray]:
    """Overall and per-view RMS of the residual norms (OpenCV's definition: sqrt(Σ|e|²/N))."""
    per = np.array([np.sqrt(np.mean(np.sum(r ** 2, axis=1))) if len(r) else np.nan for r in residuals])
    allsq = np.concatenate([np.sum(r ** 2, axis=1) for r in residuals]) if residuals else np.zeros(1)
    return float(np.sqrt(np.mean(allsq))), per


def covariance_from_jacobian(J: np.ndarray, residual: np.ndarray, n_global: int,
                             n_fixed_dof: int = 0) -> np.ndarray:
    """Covariance [g,g] of the first ``n_global`` parameters: σ² (JᵀJ)⁻¹ restricted to them,
    with σ² = |r|²/(m − n) (Gauss–Newton, Hartley & Zisserman §5.2.4)."""
    m, n = J.shape
    JtJ = J.T @ J
    dof = max(m - n + n_fixed_dof, 1)
    sigma2 = float(residual @ residual) / dof
    try:
        cov = np.linalg.pinv(JtJ, rcond=1e-12)
    except np.linalg.LinAlgError:  # pragma: no cover
        return np.full((n_global, n_global), np.nan)
    return sigma2 * cov[:n_global, :n_global]


def _flags_for(model: str, fix_aspect_ratio: bool, fix_principal_point: bool,
               zero_tangent_dist: bool) -> int:
    if model == "fisheye":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        if fix_principal_point:
            flags |= cv2.fisheye.CALIB_FIX_PRINCIPAL_POINT
        return flags
    flags = 0
    if model == "pinhole":
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    if model == "rational":
        flags |= cv2.CALIB_RATIONAL_MODEL
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if zero_tangent_dist:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    return flags


def fit_central(views: list[View], board: Board, model: str, image_size: tuple[int, int],
                fix_aspect_ratio: bool = False, fix_principal_point: bool = False,
                zero_tangent_dist: bool = False, iterations: int = 100, epsilon: float = 1e-12,
                with_std: bool = True) -> Fit:
    """Calibrate one central model on the views (each needs ≥ 4 corners, and ≥ 3 views overall).
    ``with_std=False`` skips the fisheye model's numerical standard deviations (half the time of a
    fisheye fit; cross-validation folds need none)."""
    if model not in CENTRAL_MODELS:
        raise ValueError(f"not a central model: {model}")
    views = [v for v in views if len(v.ids) >= 6]
    if len(views) < 3:
        raise DataError(f"only {len(views)} view(s) with the board; a calibration needs at least 3 "
                        "(10-30 is good)", field="images")
    objs, imgs = view_points(views, board)
    flags = _flags_for(model, fix_aspect_ratio, fix_principal_point, zero_tangent_dist)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, int(iterations), float(epsilon))
    notes: list[str] = []
    std: dict[str, float] = {}
    if model == "fisheye":
        if fix_aspect_ratio:
            notes.append("--fix-aspect-ratio is not supported by the fisheye model (cv2.fisheye); ignored")
        K0 = np.zeros((3, 3))
        D0 = np.zeros((4, 1))
        o64 = [o.reshape(-1, 1, 3).astype(np.float64) for o in objs]
        i64 = [i.astype(np.float64) for i in imgs]
        try:
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(o64, i64, image_size, K0, D0, flags=flags,
                                                          criteria=criteria)
        except cv2.error as err:
            raise DataError(f"the fisheye fit failed ({str(err).strip().splitlines()[-1]}); "
                            "the views may be too few or too similar", field="model") from None
        cam = camera_dict(model, image_size, K, D)
        rvecs = [np.asarray(r, float).ravel() for r in rvecs]
        tvecs = [np.asarray(t, float).ravel() for t in tvecs]
        if with_std:
            std = _numeric_std(cam, objs, imgs, rvecs, tvecs, ["fx", "fy", "cx", "cy"] + COEFFS[model])
    else:
        K0 = np.eye(3)  # with FIX_ASPECT_RATIO only the ratio fx/fy = 1 is used, as in OpenCV's sample
        nd = 8 if model == "rational" else 5
        out = cv2.calibrateCameraExtended(objs, imgs, image_size, K0, np.zeros(nd), flags=flags,
                                          criteria=criteria)
        _, K, D, rvecs, tvecs, std_int = out[:6]
        cam = camera_dict(model, image_size, K, D)
        rvecs = [np.asarray(r, float).ravel() for r in rvecs]
        tvecs = [np.asarray(t, float).ravel() for t in tvecs]
        s = np.asarray(std_int, float).ravel()
        # OpenCV's order: fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 s1..s4 taux tauy
        order = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"]
        for i, name in enumerate(order):
            if name in cam and i < len(s):
                std[name] = float(s[i])
        if fix_aspect_ratio:  # fx = a·fy is not a free parameter; its deviation follows fy's
            std["fx"] = std.get("fy", 0.0) * cam["fx"] / cam["fy"]
        if model == "pinhole":
            std = {k: v for k, v in std.items() if k in ("fx", "fy", "cx", "cy")}
    res = _residuals(cam, objs, imgs, rvecs, tvecs)
    rms, per = rms_of(res)
    return Fit(model, cam, rms, per, rvecs, tvecs, res, std, [v.name for v in views], notes,
               {"flags": int(flags), "fix_aspect_ratio": bool(fix_aspect_ratio and model != "fisheye")})


def _numeric_std(cam: dict[str, Any], objs, imgs, rvecs, tvecs, names: list[str]) -> dict[str, float]:
    """Standard deviations of the named camera parameters from a central-difference Jacobian
    over camera and pose parameters (used where OpenCV gives none)."""
    g0 = np.array([cam[n] for n in names], dtype=float)
    poses = np.concatenate([np.concatenate([r, t]) for r, t in zip(rvecs, tvecs)])
    x0 = np.concatenate([g0, poses])

    def fun(x: np.ndarray) -> np.ndarray:
        c = dict(cam)
        c.update({n: float(v) for n, v in zip(names, x[:len(names)])})
        out = []
        for i, (o, im) in enumerate(zip(objs, imgs)):
            p = x[len(names) + 6 * i: len(names) + 6 * i + 6]
            out.append((im.reshape(-1, 2) - project_central(c, o, p[:3], p[3:])).ravel())
        return np.concatenate(out)

    r0 = fun(x0)
    J = np.empty((len(r0), len(x0)))
    for j in range(len(x0)):
        h = 1e-6 * max(1.0, abs(x0[j]))
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h
        xm[j] -= h
        J[:, j] = -(fun(xp) - fun(xm)) / (2 * h)   # residual = observed − projected
    cov = covariance_from_jacobian(J, r0, len(names))
    return {n: float(np.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(names)}


def refine_pose(project: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray], obj: np.ndarray,
                img: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board pose minimising the pixel error through any ``project(obj, rvec, tvec)``; returns
    (rvec, tvec, residuals [n,2])."""
    img = img.reshape(-1, 2).astype(np.float64)

    def fun(x: np.ndarray) -> np.ndarray:
        r = (img - project(obj, x[:3], x[3:])).ravel()
        return np.where(np.isfinite(r), r, 1e3)

    sol = least_squares(fun, np.concatenate([np.ravel(rvec), np.ravel(tvec)]), method="lm", xtol=1e-12,
                        ftol=1e-12, max_nfev=200)
    return sol.x[:3], sol.x[3:], sol.fun.reshape(-1, 2)


def pose_central(cam: dict[str, Any], obj: np.ndarray, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board pose of one view with a known central camera (PnP, then LM on pixels)."""
    K, dist = K_dist(cam)
    pts = img.reshape(-1, 1, 2).astype(np.float64)
    if cam["model"] == "fisheye":
        norm = cv2.fisheye.undistortPoints(pts, K, dist)
        ok, rvec, tvec = cv2.solvePnP(obj.astype(np.float64), norm, np.eye(3), np.zeros(5))
    else:
        ok, rvec, tvec = cv2.solvePnP(obj.astype(np.float64), pts, K, dist)
    return refine_pose(lambda o, r, t: project_central(cam, o, r, t), obj, img, rvec.ravel(), tvec.ravel())


def screen_views(views: list[View], board: Board, image_size: tuple[int, int], factor: float = 4.0,
                 min_px: float = 0.75, rounds: int = 2, first_rms: dict[str, float] | None = None,
                 lattice_factor: float | None = None,
                 kept_notes: list[tuple[str, float, float]] | None = None) -> tuple[list[View], list[tuple[str, float]]]:
    """Drop views that a screening fit (opencv model) cannot explain: per-view RMS above
    max(factor × median, min_px). Such views are misdetections (a corner grid numbered as a mirror
    image, a corner latched onto the background), which would bias every parameter.

    With ``lattice_factor``, an outlier view whose own grid is self-consistent — its verification
    lattice fit (homography + radial terms, ``View.lattice_rms``) is within ``lattice_factor`` ×
    the views' median — is kept: its corners are where a board's corners would be, and what the
    camera fit misses is the view, not the detection (a video frame taken in motion: rolling
    shutter, or a lens beyond the screening model). Such views are listed in ``kept_notes`` as
    (name, RMS px, lattice RMS px). A misdetected corner is off its grid's lattice too.

    Returns the kept views and (name, RMS px) of the rejected ones; ``first_rms`` (if given) is
    filled with every view's RMS in the first fit."""
    kept = list(views)
    rejected: list[tuple[str, float]] = []
    lat = np.array([v.lattice_rms for v in views], float)
    lat_med = float(np.nanmedian(lat)) if np.isfinite(lat).any() else float("nan")
    by_name = {v.name: v for v in views}
    spared: dict[str, tuple[float, float]] = {}
    for _ in range(rounds):
        if len(kept) < 5:
            break
        try:
            f = fit_central(kept, board, "opencv", image_size)
        except (DataError, cv2.error):
            break
        if first_rms is not None and not first_rms:
            first_rms.update({n: float(r) for n, r in zip(f.view_names, f.per_view_rms)})
        lim = max(factor * float(np.median(f.per_view_rms)), min_px)
        bad = set()
        for n, r in zip(f.view_names, f.per_view_rms):
            if r <= lim:
                continue
            lr = by_name[n].lattice_rms
            if lattice_factor is not None and np.isfinite(lr) and np.isfinite(lat_med) and lr <= lattice_factor * lat_med:
                spared[n] = (float(r), float(lr))
                continue
            bad.add(n)
        if not bad or len(kept) - len(bad) < 3:
            break
        rejected += [(n, float(r)) for n, r in zip(f.view_names, f.per_view_rms) if n in bad]
        kept = [v for v in kept if v.name not in bad]
    if kept_notes is not None:
        kept_notes.extend((n, r, lr) for n, (r, lr) in spared.items() if n not in {m for m, _ in rejected})
    return kept, rejected
