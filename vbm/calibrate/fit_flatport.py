"""Flat-port (refractive) calibration: a central lens behind a flat window, under water.

Minimises the pixel reprojection error through the exact refractive projection
(``FlatPortCamera.project``) with ``scipy.optimize.least_squares`` (trust-region reflective,
finite differences on a block-sparse Jacobian: every residual depends on the shared camera
and housing parameters and on its own view's 6 pose parameters only).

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
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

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
                 lens_fixed: dict[str, Any] | None, housing: HousingSpec, fix_aspect_ratio: bool):
        self.size = size
        self.lens_model = lens_model
        self.lens_fixed = lens_fixed
        self.housing = housing
        self.fix_aspect = fix_aspect_ratio
        objs, imgs = view_points(views, board)
        self.objs = [o.astype(np.float64) for o in objs]
        self.obs = np.concatenate([i.reshape(-1, 2).astype(np.float64) for i in imgs])
        self.counts = np.array([len(o) for o in self.objs])
        self.view_of_pt = np.repeat(np.arange(len(views)), self.counts)
        self.obj_all = np.concatenate(self.objs)
        if lens_fixed is None:
            self.lens_names = ["fx"] + ([] if fix_aspect_ratio else ["fy"]) + ["cx", "cy"] + COEFFS[lens_model]
        else:
            self.lens_names = []
        self.housing_names = ["distance", "alpha", "beta"] + list(housing.free)
        self.global_names = self.lens_names + self.housing_names
        self.n_global = len(self.global_names)
        self.n_views = len(views)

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
        px, valid = self.camera(x).project(self.points_cam(x))
        r = self.obs - px
        r[~valid] = _INVALID_PX
        return r.ravel()

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Dense Jacobian by forward differences that uses the block structure: one evaluation per
        shared parameter, and six for all the poses (pose k of every view perturbed at once, since
        a view's residuals do not depend on the other views' poses)."""
        r0 = self.residuals(x)
        J = np.zeros((len(r0), len(x)))
        eps = np.sqrt(np.finfo(float).eps)
        for j in range(self.n_global):
            h = eps * max(abs(x[j]), 1e-2 if self.global_names[j] in ("distance", "alpha", "beta") else 1.0)
            xp = x.copy()
            xp[j] += h
            J[:, j] = (self.residuals(xp) - r0) / h
        rows = np.arange(len(r0))
        vrow = np.repeat(self.view_of_pt, 2)
        for k in range(6):
            cols = self.n_global + 6 * np.arange(self.n_views) + k
            h = eps * np.maximum(np.abs(x[cols]), 1e-1)
            xp = x.copy()
            xp[cols] += h
            J[rows, self.n_global + 6 * vrow + k] = (self.residuals(xp) - r0) / h[vrow]
        return J

    def sparsity(self) -> lil_matrix:
        m = 2 * len(self.obs)
        S = lil_matrix((m, self.n_global + 6 * self.n_views), dtype=np.int8)
        S[:, :self.n_global] = 1
        rows = np.arange(m)
        vrow = np.repeat(self.view_of_pt, 2)
        for k in range(6):
            S[rows, self.n_global + 6 * vrow + k] = 1
        return S


def fit_flatport(views: list[View], board: Board, image_size: tuple[int, int], housing: HousingSpec,
                 lens: dict[str, Any] | None = None, lens_model: str = "opencv",
                 fix_aspect_ratio: bool = False, initial_distances: tuple[float, ...] = (0.005, 0.02, 0.05),
                 max_distance: float = 0.5, max_nfev: int = 200, ftol: float = 1e-10, xtol: float = 1e-10,
                 loss: str = "linear", init: Fit | None = None) -> Fit:
    """Fit lens (unless ``lens`` — a central camera dict from in-air images — is given) and housing.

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
    prob = _Problem(views, board, image_size, lens_model, lens, housing, fix_aspect_ratio)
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
                         np.full(6 * len(views), -np.inf)])
    hi = np.concatenate([hi_l, [max_distance, lim, lim], [free_hi[f] for f in housing.free],
                         np.full(6 * len(views), np.inf)])
    best = None
    for d0 in initial_distances:
        x0 = np.concatenate([g_lens, [min(d0, max_distance * 0.99), 0.0, 0.0], [free_x0[f] for f in housing.free],
                             np.concatenate([rv0, tv0], axis=1).ravel()])
        x0 = np.clip(x0, np.where(np.isfinite(lo), lo + 1e-9, lo), np.where(np.isfinite(hi), hi - 1e-9, hi))
        sol = least_squares(prob.residuals, x0, jac=prob.jacobian, bounds=(lo, hi), method="trf",
                            tr_solver="exact", x_scale="jac", loss=loss, ftol=ftol, xtol=xtol, gtol=1e-12,
                            max_nfev=max_nfev)
        if best is None or sol.cost < best.cost:
            best = sol
    x = best.x
    cam = prob.camera(x)
    r = best.fun.reshape(-1, 2)
    splits = np.cumsum(prob.counts)[:-1]
    res = np.split(r, splits)
    rms, per = rms_of(res)
    J = best.jac.toarray() if hasattr(best.jac, "toarray") else np.asarray(best.jac)
    # least_squares' Jacobian is of the residual as returned (obs − px); the sign does not matter here.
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
    notes = []
    if not best.success:
        notes.append(f"flat-port least squares stopped early: {best.message}")
    extra = {"tilt_rad": tilt, "alpha": float(a), "beta": float(b), "nfev": int(best.nfev),
             "lens_from_air": lens is not None, "cost": float(best.cost)}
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
