"""Stereo rigs: pair the left/right views, then the rig (R, t) with X_right = R X_left + t.

Central models: ``cv2.stereoCalibrateExtended`` with each camera's own intrinsics fixed, then a
joint refinement of both cameras and the rig from that start (``CALIB_USE_INTRINSIC_GUESS``);
fisheye: the same with ``cv2.fisheye.stereoCalibrate``. Flat-port cameras: least squares over
(R, t) and the per-pair board poses through the exact refractive projections, cameras fixed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from vbm.calibrate.board import Board
from vbm.calibrate.detection import View
from vbm.calibrate.fit_central import K_dist, camera_dict
from vbm.camera import camera_from_dict
from vbm.errors import DataError
from vbm.geometry.lie import so3_exp


@dataclass
class StereoFit:
    """Both cameras (camera.yaml dicts), the rig, and the stereo reprojection RMS (px, both images)."""

    left: dict[str, Any]
    right: dict[str, Any]
    R: np.ndarray
    t: np.ndarray
    rms: float
    per_pair_rms: np.ndarray
    pair_names: list[tuple[str, str]]
    rms_fixed_intrinsics: float = float("nan")
    notes: list[str] = field(default_factory=list)

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.t))


def pair_views(left: list[View], right: list[View], left_keys: dict[str, Any],
               right_keys: dict[str, Any], board: Board | None = None) -> list[tuple[View, View]]:
    """Pairs of left/right views with the same key (position in the input list, or video frame).

    A chessboard's corner numbering is ambiguous under a 180° turn of the board; with ``board``
    given, the right view's numbering is reversed where it runs against the left one's (rows and
    columns pointing the opposite way in the two images), so both number the same physical corner alike.
    """
    rk = {right_keys[v.name]: v for v in right}
    pairs = [(v, rk[left_keys[v.name]]) for v in left if left_keys[v.name] in rk]
    if board is None or board.kind != "chessboard":
        return pairs
    out = []
    for a, b in pairs:
        if len(a.ids) == board.n_corners and len(b.ids) == board.n_corners:
            ca = a.corners.reshape(board.rows, board.cols, 2)
            cb = b.corners.reshape(board.rows, board.cols, 2)
            agree = (np.dot(ca[0, -1] - ca[0, 0], cb[0, -1] - cb[0, 0])
                     + np.dot(ca[-1, 0] - ca[0, 0], cb[-1, 0] - cb[0, 0]))
            if agree < 0:
                b = View(b.name, b.corners[::-1].copy(), b.ids, b.image_size, b.sharpness, b.frame,
                         b.detector, b.key)
        out.append((a, b))
    return out


def _common(board: Board, pairs: list[tuple[View, View]]):
    obj = board.object_points()
    objs, il, ir = [], [], []
    for a, b in pairs:
        ids = np.intersect1d(a.ids, b.ids)
        ia = np.searchsorted(a.ids, ids) if np.all(np.diff(a.ids) > 0) else np.array([list(a.ids).index(i) for i in ids])
        ib = np.searchsorted(b.ids, ids) if np.all(np.diff(b.ids) > 0) else np.array([list(b.ids).index(i) for i in ids])
        objs.append(obj[ids].astype(np.float32))
        il.append(a.corners[ia].reshape(-1, 1, 2).astype(np.float32))
        ir.append(b.corners[ib].reshape(-1, 1, 2).astype(np.float32))
    return objs, il, ir


def _central_flags(model: str, fix_aspect_ratio: bool) -> int:
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    if model == "pinhole":
        flags |= cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    if model == "rational":
        flags |= cv2.CALIB_RATIONAL_MODEL
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    return flags


def _rig_init(left_poses: list[tuple[np.ndarray, np.ndarray]], right_poses: list[tuple[np.ndarray, np.ndarray]]):
    """(R, t) from per-view poses: chordal mean of R_r R_lᵀ, mean of t_r − R t_l."""
    Rs = [so3_exp(rr) @ so3_exp(rl).T for (rl, _), (rr, _) in zip(left_poses, right_poses)]
    U, _, Vt = np.linalg.svd(np.mean(Rs, axis=0))
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    t = np.mean([tr - R @ tl for (_, tl), (_, tr) in zip(left_poses, right_poses)], axis=0)
    return R, t


def calibrate_stereo(pairs: list[tuple[View, View]], board: Board, left_cam: dict[str, Any],
                     right_cam: dict[str, Any], left_poses: list[tuple[np.ndarray, np.ndarray]],
                     right_poses: list[tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int],
                     fix_aspect_ratio: bool = False, joint: bool = True) -> StereoFit:
    """The rig from paired views; ``*_poses`` are each camera's board poses of the paired views."""
    if len(pairs) < 3:
        raise DataError(f"only {len(pairs)} image pair(s) show the board in both cameras; a stereo "
                        "calibration needs at least 3 (10-30 is good)", field="right")
    names = [(a.name, b.name) for a, b in pairs]
    model = left_cam["model"]
    objs, il, ir = _common(board, pairs)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    notes: list[str] = []
    if model == "flatport":
        return _stereo_generic(pairs, board, left_cam, right_cam, left_poses, right_poses, names)
    K1, D1 = K_dist(left_cam)
    K2, D2 = K_dist(right_cam)
    if model == "fisheye":
        o64 = [o.reshape(-1, 1, 3).astype(np.float64) for o in objs]
        l64 = [x.astype(np.float64) for x in il]
        r64 = [x.astype(np.float64) for x in ir]
        D1, D2 = D1.reshape(4, 1), D2.reshape(4, 1)
        out = cv2.fisheye.stereoCalibrate(o64, l64, r64, K1, D1, K2, D2, image_size,
                                          flags=cv2.fisheye.CALIB_FIX_INTRINSIC, criteria=crit)
        rms0, R, T = out[0], out[5], out[6]
        rms = rms0
        if joint:
            try:
                out = cv2.fisheye.stereoCalibrate(o64, l64, r64, K1, D1, K2, D2, image_size, R, T,
                                                  flags=cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
                                                  | cv2.fisheye.CALIB_FIX_SKEW, criteria=crit)
                rms, K1, D1, K2, D2, R, T = out[:7]
            except cv2.error as err:
                notes.append(f"fisheye joint refinement failed ({str(err).strip().splitlines()[-1]}); "
                             "kept the fixed-intrinsics rig")
        left = camera_dict("fisheye", image_size, K1, D1)
        right = camera_dict("fisheye", image_size, K2, D2)
        per = _per_pair_rms(left, right, np.asarray(R), np.asarray(T).ravel(), objs, il, ir)
        return StereoFit(left, right, np.asarray(R), np.asarray(T).ravel(), float(rms), per, names,
                         float(rms0), notes)
    nd = 8 if model == "rational" else 5
    D1 = np.resize(D1, nd) if len(D1) < nd else D1
    D2 = np.resize(D2, nd) if len(D2) < nd else D2
    out = cv2.stereoCalibrateExtended(objs, il, ir, K1, D1, K2, D2, image_size, None, None,
                                      flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
    rms0, R, T = out[0], out[5], out[6]
    rms, per = rms0, np.asarray(out[11]).reshape(len(pairs), -1)
    if joint:
        out = cv2.stereoCalibrateExtended(objs, il, ir, K1, D1, K2, D2, image_size, R, T,
                                          flags=_central_flags(model, fix_aspect_ratio), criteria=crit)
        rms, K1, D1, K2, D2, R, T = out[:7]
        per = np.asarray(out[11]).reshape(len(pairs), -1)
    left = camera_dict(model, image_size, K1, D1)
    right = camera_dict(model, image_size, K2, D2)
    # perViewErrors is per camera; the pair's RMS over both images
    per_pair = np.sqrt(np.mean(per ** 2, axis=1))
    return StereoFit(left, right, np.asarray(R), np.asarray(T).ravel(), float(rms), per_pair, names,
                     float(rms0), notes)


def _per_pair_rms(left: dict, right: dict, R: np.ndarray, t: np.ndarray, objs, il, ir) -> np.ndarray:
    cl, cr = camera_from_dict(left), camera_from_dict(right)
    out = []
    for o, a, b in zip(objs, il, ir):
        o = o.astype(np.float64)
        ok, rv, tv = cv2.solvePnP(o, a.astype(np.float64), *K_dist(left)) if left["model"] != "fisheye" else \
            cv2.solvePnP(o, cv2.fisheye.undistortPoints(a.astype(np.float64), *K_dist(left)), np.eye(3), None)
        P = o @ so3_exp(rv.ravel()).T + tv.ravel()
        ql, _ = cl.project(P)
        qr, _ = cr.project(P @ R.T + t)
        e = np.concatenate([np.sum((a.reshape(-1, 2) - ql) ** 2, 1), np.sum((b.reshape(-1, 2) - qr) ** 2, 1)])
        out.append(np.sqrt(np.nanmean(e)))
    return np.array(out)


def _stereo_generic(pairs, board, left_cam, right_cam, left_poses, right_poses, names) -> StereoFit:
    """Rig and per-pair left poses by least squares through any camera model (cameras fixed)."""
    cl, cr = camera_from_dict(left_cam), camera_from_dict(right_cam)
    R0, t0 = _rig_init(left_poses, right_poses)
    obj = board.object_points()
    data = []
    for a, b in pairs:
        ids = np.intersect1d(a.ids, b.ids)
        la = {int(i): k for k, i in enumerate(a.ids)}
        lb = {int(i): k for k, i in enumerate(b.ids)}
        data.append((obj[ids], a.corners[[la[int(i)] for i in ids]], b.corners[[lb[int(i)] for i in ids]]))
    n = len(pairs)

    def fun(x: np.ndarray) -> np.ndarray:
        R, t = so3_exp(x[:3]), x[3:6]
        out = []
        for i, (o, qa, qb) in enumerate(data):
            p = x[6 + 6 * i: 12 + 6 * i]
            P = o @ so3_exp(p[:3]).T + p[3:]
            pl, vl = cl.project(P)
            pr, vr = cr.project(P @ R.T + t)
            ra, rb = qa - pl, qb - pr
            ra[~vl] = 50.0
            rb[~vr] = 50.0
            out.append(np.concatenate([ra.ravel(), rb.ravel()]))
        return np.concatenate(out)

    rv0 = cv2.Rodrigues(R0)[0].ravel()
    x0 = np.concatenate([rv0, t0] + [np.concatenate([r, t]) for r, t in left_poses])
    sol = least_squares(fun, x0, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, max_nfev=4000)
    res = sol.fun
    R, t = so3_exp(sol.x[:3]), sol.x[3:6]
    sizes = [2 * (len(o) + len(o)) for o, _, _ in data]
    chunks = np.split(res, np.cumsum(sizes)[:-1])
    per = np.array([np.sqrt(np.mean(np.sum(c.reshape(-1, 2) ** 2, 1))) for c in chunks])
    rms = float(np.sqrt(np.mean(np.sum(res.reshape(-1, 2) ** 2, 1))))
    return StereoFit(dict(left_cam), dict(right_cam), R, t, rms, per, names, rms,
                     ["flat-port rig: cameras kept from their own calibrations; R, t fitted through the "
                      "refractive projections"])


__all__ = ["StereoFit", "pair_views", "calibrate_stereo"]
