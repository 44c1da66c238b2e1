"""Flat-port (refractive) calibration: a central lens behind a flat window, under water.

Minimises the pixel reprojection error through the exact refractive projection
(``FlatPortCamera.project``) by Levenberg–Marquardt on the block-sparse structure of bundle
adjustment: every residual depends on the shared camera and housing parameters and on its own
view's 6 pose parameters only, so the Jacobian costs (shared + 6) projection passes by finite
differences and the normal equations are solved by the Schur complement on the shared block
(Triggs et al., "Bundle adjustment — a modern synthesis", §6.1). A dense SVD of the whole
Jacobian (what scipy's exact trust region does) is 100× slower here.

Free parameters: the lens intrinsics (unless fixed from an in-air calibration), the housing's
interface distance and the two tilt angles of its normal, and each view's board pose; glass
thickness and refractive indices stay at their presets unless listed in ``free``.
Initialised from a central calibration of the same views (whose focal length, to first
order, is the lens's × n_water / n_air, and whose poses are close to the true ones).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.calibrate.board import Board
from vbm.calibrate.detection import View
from vbm.calibrate.fit_central import (COEFFS, Fit, covariance_from_jacobian, fit_central, refine_pose,
                                       rms_of, view_points)
from vbm.camera import CAMERA_MODELS, FlatPortCamera, FlatPortHousing
from vbm.errors import DataError
from vbm.geometry.lie import so3_exp

_INVALID_PX = 50.0   # residual given to a point the refraction cannot reach (keeps the cost finite)


@dataclass
class HousingSpec:
    """Fixed housing quantities and which of them are free."""

    thickness: float
    n_air: float
    n_glass: float
    n_water: float
    free: tuple[str, ...] = ()          # subset of ("thickness", "n_water", "n_glass")


def normal_from_angles(alpha: float, beta: float) -> np.ndarray:
    """Unit window normal from two tilt angles: α about the camera y axis, β about x (rad)."""
    return np.array([np.sin(alpha) * np.cos(beta), np.sin(beta), np.cos(alpha) * np.cos(beta)])


def angles_from_normal(n: np.ndarray) -> tuple[float, float]:
    """Inverse of ``normal_from_angles``."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    beta = float(np.arcsin(np.clip(n[1], -1, 1)))
    alpha = float(np.arctan2(n[0], n[2]))
    return alpha, beta


class _Problem:
    """Packs/unpacks the parameter vector and evaluates the stacked residuals."""

    def __init__(self, views: list[View], board: Board, size: tuple[int, int], lens_model: str,
                 lens_fixed: dict[str, Any] | None, housing: HousingSpec, fix_aspect_ratio: bool,
                 air_views: list[View] | None = None):
        self.size = size
        self.lens_model = lens_model
        self.lens_fixed = lens_fixed
        self.housing = housing
        self.fix_aspect = fix_aspect_ratio
        air_views = air_views or []
        allv = list(views) + list(air_views)
        objs, imgs = view_points(allv, board)
        self.objs = [o.astype(np.float64) for o in objs]
        self.obs = np.concatenate([i.reshape(-1, 2).astype(np.float64) for i in imgs])
        self.counts = np.array([len(o) for o in self.objs])
        self.view_of_pt = np.repeat(np.arange(len(allv)), self.counts)
        self.obj_all = np.concatenate(self.objs)
        # Views seen through the housing (water) and, when given, through the bare lens (air).
        self.n_water_views = len(views)
        self.in_air = self.view_of_pt >= len(views)
        if lens_fixed is None:
            self.lens_names = ["fx"] + ([] if fix_aspect_ratio else ["fy"]) + ["cx", "cy"] + COEFFS[lens_model]
        else:
            self.lens_names = []
        self.housing_names = ["distance", "alpha", "beta"] + list(housing.free)
        self.global_names = self.lens_names + self.housing_names
        self.n_global = len(self.global_names)
        self.n_views = len(allv)

    def lens_dict(self, x: np.ndarray) -> dict[str, Any]:
        if self.lens_fixed is not None:
            return dict(self.lens_fixed)
        vals = dict(zip(self.lens_names, x[:len(self.lens_names)]))
        if self.fix_aspect:
            vals["fy"] = vals["fx"]
        d: dict[str, Any] = {"model": self.lens_model, "width": self.size[0], "height": self.size[1]}
        d.update({k: float(v) for k, v in vals.items()})
        return d

    def camera(self, x: np.ndarray) -> FlatPortCamera:
        lens_d = self.lens_dict(x)
        lens = CAMERA_MODELS[lens_d["model"]].from_dict(lens_d)
        hv = dict(zip(self.housing_names, x[len(self.lens_names):self.n_global]))
        h = self.housing
        housing = FlatPortHousing(tuple(normal_from_angles(hv["alpha"], hv["beta"])), max(float(hv["distance"]), 0.0),
                                  float(hv.get("thickness", h.thickness)), h.n_air,
                                  float(hv.get("n_glass", h.n_glass)), float(hv.get("n_water", h.n_water)))
        return FlatPortCamera(lens, housing)

    def poses(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = x[self.n_global:].reshape(self.n_views, 6)
        return p[:, :3], p[:, 3:]

    def points_cam(self, x: np.ndarray) -> np.ndarray:
        rv, tv = self.poses(x)
        R = so3_exp(rv)[self.view_of_pt]
        return np.einsum("nij,nj->ni", R, self.obj_all) + tv[self.view_of_pt]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        cam = self.camera(x)
        P = self.points_cam(x)
        if self.in_air.any():
            px = np.empty((len(P), 2))
            valid = np.empty(len(P), bool)
            w = ~self.in_air
            px[w], valid[w] = cam.project(P[w])
            px[~w], valid[~w] = cam.lens.project(P[~w])
        else:
            px, valid = cam.project(P)
        r = self.obs - px
        r[~valid] = _INVALID_PX
        return r.ravel()

    def jacobian(self, x: np.ndarray, r0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(J_shared [m, g], J_pose [m, 6]) by forward differences: one evaluation per shared
        parameter and six for all the poses (pose k of every view perturbed at once, since a
        view's residuals do not depend on the other views' poses). Row r of J_pose holds the
        derivatives with respect to the pose of the view that residual r belongs to."""
        r0 = self.residuals(x) if r0 is None else r0
        m = len(r0)
        Jg = np.empty((m, self.n_global))
        eps = np.sqrt(np.finfo(float).eps)
        for j in range(self.n_global):
            h = eps * max(abs(x[j]), 1e-2 if self.global_names[j] in ("distance", "alpha", "beta") else 1.0)
            xp = x.copy()
            xp[j] += h
            Jg[:, j] = (self.residuals(xp) - r0) / h
        Jp = np.empty((m, 6))
        vrow = np.repeat(self.view_of_pt, 2)
        for k in range(6):
            cols = self.n_global + 6 * np.arange(self.n_views) + k
            h = eps * np.maximum(np.abs(x[cols]), 1e-1)
            xp = x.copy()
            xp[cols] += h
            Jp[:, k] = (self.residuals(xp) - r0) / h[vrow]
        return Jg, Jp

    def row_slices(self) -> list[slice]:
        """Residual rows of each view (contiguous: points are stored view by view, 2 rows each)."""
        ends = 2 * np.cumsum(self.counts)
        starts = np.concatenate([[0], ends[:-1]])
        return [slice(int(a), int(b)) for a, b in zip(starts, ends)]

    def dense_jacobian(self, Jg: np.ndarray, Jp: np.ndarray) -> np.ndarray:
        """The full [m, g + 6·views] Jacobian (for the covariance)."""
        J = np.zeros((Jg.shape[0], self.n_global + 6 * self.n_views))
        J[:, :self.n_global] = Jg
        for i, sl in enumerate(self.row_slices()):
            J[sl, self.n_global + 6 * i: self.n_global + 6 * i + 6] = Jp[sl]
        return J


@dataclass
class _LMResult:
    x: np.ndarray
    fun: np.ndarray
    cost: float
    Jg: np.ndarray
    Jp: np.ndarray
    nfev: int
    success: bool
    message: str


def _solve_schur(Jg: np.ndarray, Jp: np.ndarray, r: np.ndarray, slices: list[slice], lam: float) -> np.ndarray:
    """The damped Gauss–Newton step δ = −(JᵀJ + λD)⁻¹ Jᵀr, D = diag(JᵀJ) (Marquardt), by
    eliminating the 6×6 pose blocks (Schur complement on the shared parameters)."""
    g = Jg.shape[1]
    A = Jg.T @ Jg
    S = A + lam * np.diag(np.diag(A)) + 1e-12 * np.eye(g)
    rhs = -Jg.T @ r
    parts = []
    for sl in slices:
        Jpi = Jp[sl]
        C = Jpi.T @ Jpi
        Cinv = np.linalg.inv(C + lam * np.diag(np.diag(C)) + 1e-12 * np.eye(6))
        B = Jg[sl].T @ Jpi
        bp = -Jpi.T @ r[sl]
        S -= B @ Cinv @ B.T
        rhs -= B @ (Cinv @ bp)
        parts.append((Cinv, B, bp))
    dg = np.linalg.solve(S, rhs) if g else np.zeros(0)
    return np.concatenate([dg] + [Ci @ (bp - B.T @ dg) for Ci, B, bp in parts])


def _levenberg_marquardt(prob: "_Problem", x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iter: int,
                         ftol: float, xtol: float) -> _LMResult:
    """Projected Levenberg–Marquardt (steps clipped to the bounds) with Schur-complement steps."""
    slices = prob.row_slices()
    x = np.clip(x0, lo, hi)
    r = prob.residuals(x)
    cost = 0.5 * float(r @ r)
    Jg, Jp = prob.jacobian(x, r)
    nfev = 1 + prob.n_global + 6
    lam = 1e-3
    success, message = False, "iteration limit reached"
    for _ in range(max_iter):
        dx = _solve_schur(Jg, Jp, r, slices, lam)
        x_new = np.clip(x + dx, lo, hi)
        r_new = prob.residuals(x_new)
        nfev += 1
        cost_new = 0.5 * float(r_new @ r_new)
        if cost_new < cost:
            step = np.linalg.norm(x_new - x)
            rel = (cost - cost_new) / max(cost, 1e-300)
            x, r, cost = x_new, r_new, cost_new
            lam = max(lam / 3.0, 1e-9)
            Jg, Jp = prob.jacobian(x, r)
            nfev += prob.n_global + 6
            if rel < ftol or step < xtol * (np.linalg.norm(x) + xtol):
                success, message = True, "converged"
                break
        else:
            lam *= 4.0
            if lam > 1e12:
                success, message = True, "no further decrease (damping limit)"
                break
    return _LMResult(x, r, cost, Jg, Jp, nfev, success, message)


def fit_flatport(views: list[View], board: Board, image_size: tuple[int, int], housing: HousingSpec,
                 lens: dict[str, Any] | None = None, lens_model: str = "opencv",
                 fix_aspect_ratio: bool = False, initial_distances: tuple[float, ...] = (0.005, 0.02, 0.05),
                 max_distance: float = 0.5, max_nfev: int = 200, ftol: float = 1e-10, xtol: float = 1e-10,
                 loss: str = "linear", init: Fit | None = None, air_views: list[View] | None = None,
                 air_fit: Fit | None = None) -> Fit:
    """Fit lens (unless ``lens`` — a central camera dict from in-air images — is given) and housing.

    With ``air_views`` (and their central ``air_fit``), the lens is fitted jointly from the in-air
    views (bare lens) and the water views (lens + housing), starting from ``air_fit``'s lens: the
    air views pin the lens, the water views the housing, and neither absorbs the other's error.

    ``init`` is a central calibration of the same views (computed if absent). Returns a Fit whose
    ``camera`` is the flatport camera.yaml dict and ``std`` holds 1-sigma deviations of the free
    parameters (``distance`` m, ``tilt_alpha``/``tilt_beta``/``tilt`` rad, lens intrinsics px).
    """
    views = [v for v in views if len(v.ids) >= 6]
    if len(views) < 3:
        raise DataError(f"only {len(views)} view(s) with the board; a flat-port fit needs at least 3 "
                        "(15-30 at several distances is good)", field="images")
    if init is None:
        init = fit_central(views, board, "opencv", image_size, fix_aspect_ratio=fix_aspect_ratio)
    init_names = set(init.view_names)
    if [v.name for v in views] != init.view_names and not init_names >= {v.name for v in views}:
        raise ValueError("init must be fitted on the same views")
    idx = {n: i for i, n in enumerate(init.view_names)}
    rv0 = np.array([init.rvecs[idx[v.name]] for v in views])
    tv0 = np.array([init.tvecs[idx[v.name]] for v in views])
    if lens is not None:
        lens_model = lens["model"]
    air_views = [v for v in (air_views or []) if len(v.ids) >= 6] if lens is None else []
    if air_views:
        if air_fit is None:
            raise ValueError("air_views need their central air_fit for the start")
        lens_model = air_fit.model
        aidx = {n: i for i, n in enumerate(air_fit.view_names)}
        air_views = [v for v in air_views if v.name in aidx]
        rv0 = np.concatenate([rv0, np.array([air_fit.rvecs[aidx[v.name]] for v in air_views]).reshape(-1, 3)])
        tv0 = np.concatenate([tv0, np.array([air_fit.tvecs[aidx[v.name]] for v in air_views]).reshape(-1, 3)])
    prob = _Problem(views, board, image_size, lens_model, lens, housing, fix_aspect_ratio, air_views)
    if air_views:
        lens0 = {k: float(air_fit.camera[k]) for k in ["fx", "fy", "cx", "cy"] + COEFFS[lens_model]}
    else:
        # Paraxial start: the central fit's focal length is the lens's × n_water / n_air.
        m = housing.n_water / housing.n_air
        c = init.camera
        lens0 = {"fx": c["fx"] / m, "fy": c["fy"] / m, "cx": c["cx"], "cy": c["cy"]}
        lens0.update({k: 0.0 for k in COEFFS[lens_model]})
    g_lens = np.array([lens0[n] for n in prob.lens_names])
    lo_l = np.array([0.2 * lens0[n] if n in ("fx", "fy") else -np.inf for n in prob.lens_names])
    hi_l = np.array([5.0 * lens0[n] if n in ("fx", "fy") else np.inf for n in prob.lens_names])
    free_lo = {"thickness": 0.0, "n_water": 1.0, "n_glass": 1.0}
    free_hi = {"thickness": 0.1, "n_water": 1.8, "n_glass": 2.2}
    free_x0 = {"thickness": housing.thickness, "n_water": housing.n_water, "n_glass": housing.n_glass}
    lim = np.radians(60.0)
    lo = np.concatenate([lo_l, [0.0, -lim, -lim], [free_lo[f] for f in housing.free],
                         np.full(6 * prob.n_views, -np.inf)])
    hi = np.concatenate([hi_l, [max_distance, lim, lim], [free_hi[f] for f in housing.free],
                         np.full(6 * prob.n_views, np.inf)])
    best = None
    # Several starts for the interface distance (the cost is not convex in it); each start gets a
    # few iterations and only the best one is run to convergence.
    for d0 in initial_distances:
        x0 = np.concatenate([g_lens, [min(d0, max_distance * 0.99), 0.0, 0.0], [free_x0[f] for f in housing.free],
                             np.concatenate([rv0, tv0], axis=1).ravel()])
        sol = _levenberg_marquardt(prob, x0, lo, hi, 8 if len(initial_distances) > 1 else max_nfev, ftol, xtol)
        if best is None or sol.cost < best.cost:
            best = sol
    if len(initial_distances) > 1:
        best = _levenberg_marquardt(prob, best.x, lo, hi, max_nfev, ftol, xtol)
    x = best.x
    cam = prob.camera(x)
    r = best.fun.reshape(-1, 2)
    splits = np.cumsum(prob.counts)[:-1]
    res_all = np.split(r, splits)
    res = res_all[:prob.n_water_views]          # the water views are the calibration's result
    rms, per = rms_of(res)
    air_rms = rms_of(res_all[prob.n_water_views:])[0] if air_views else float("nan")
    J = prob.dense_jacobian(best.Jg, best.Jp)
    cov = covariance_from_jacobian(J, best.fun, prob.n_global)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    std = {n: float(s) for n, s in zip(prob.global_names, sd)}
    std["tilt_alpha"] = std.pop("alpha")
    std["tilt_beta"] = std.pop("beta")
    if fix_aspect_ratio and "fx" in std:
        std["fy"] = std["fx"]
    # Tilt = acos(cos α cos β): first-order propagation of the two angles' covariance.
    ia, ib = prob.global_names.index("alpha"), prob.global_names.index("beta")
    a, b = x[ia], x[ib]
    ca, cb = np.cos(a), np.cos(b)
    tilt = float(np.arccos(np.clip(ca * cb, -1, 1)))
    if tilt > 1e-9:
        g = np.array([np.sin(a) * cb, ca * np.sin(b)]) / np.sin(tilt)
        std["tilt"] = float(np.sqrt(max(g @ cov[np.ix_([ia, ib], [ia, ib])] @ g, 0.0)))
    else:
        std["tilt"] = float(np.sqrt(max(cov[ia, ia] + cov[ib, ib], 0.0)))
    rv, tv = prob.poses(x)
    rv, tv = rv[:prob.n_water_views], tv[:prob.n_water_views]
    notes = []
    if not best.success:
        notes.append(f"flat-port least squares stopped early: {best.message}")
    if loss != "linear":
        notes.append(f"loss '{loss}' is not supported by the flat-port solver; used linear")
    extra = {"tilt_rad": tilt, "alpha": float(a), "beta": float(b), "nfev": int(best.nfev),
             "lens_from_air": lens is not None, "joint_air_views": len(air_views), "air_rms": air_rms,
             "cost": float(best.cost)}
    return Fit("flatport", cam.to_dict(), rms, per, list(rv), list(tv), res, std, [v.name for v in views],
               notes, extra)


def flatport_project_fn(cam_dict: dict[str, Any]):
    """``project(obj, rvec, tvec) -> px[n,2]`` through a flat-port camera (NaN where unreachable)."""
    cam = FlatPortCamera.from_dict(cam_dict)

    def project(obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        R = so3_exp(np.asarray(rvec, float))
        P = np.asarray(obj, float) @ R.T + np.asarray(tvec, float)
        px, valid = cam.project(P)
        px[~valid] = np.nan
        return px
    return project


def pose_flatport(cam_dict: dict[str, Any], obj: np.ndarray, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board pose of one view through a known flat-port camera: PnP with the paraxial central
    camera (focal × n_water / n_air) as a start, then LM on the refractive pixel error."""
    h = cam_dict["housing"]
    m = float(h["n_water"]) / float(h["n_air"])
    K = np.array([[cam_dict["fx"] * m, 0, cam_dict["cx"]], [0, cam_dict["fy"] * m, cam_dict["cy"]], [0, 0, 1]])
    _, rvec, tvec = cv2.solvePnP(np.asarray(obj, np.float64), img.reshape(-1, 1, 2).astype(np.float64), K, None)
    return refine_pose(flatport_project_fn(cam_dict), obj, img, rvec.ravel(), tvec.ravel())
