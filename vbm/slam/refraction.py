"""Flat-port refraction in tracking: the central model the tracker runs on, and exact corrections.

A flat port is not a single-viewpoint camera, but the tracker (KLT, PnP, two-view geometry,
pycolmap BA) works in the normalised coordinates of one central camera. vbm keeps that
machinery and makes it exact in two steps:

1. **The central model over the depth range** (always): ``FlatPortCamera.central_approximation_range``
   fits an OpenCV camera over every depth the dive spans, its projection centre allowed to
   move along the optical axis by ``c`` (paraxially, the water rays meet on the axis behind the
   lens). The tracker's camera frame is that centre: ``X_central = X_lens − c·e_z``. Outputs
   are converted back to the lens frame (``to_lens_frame``), so trajectories mean what they
   mean for a central camera. When the map has no metric scale, ``c`` in map units is
   estimated with the geometric mean of the depth range, by default the working distance (the
   initial map has median depth 1 unit, and the user says the scene is at about that
   distance): exact up to that estimate's error, i.e. to a fraction of ``c`` (mm).
2. **Exact refraction once the scale is metric** (``ExactRefraction``): every observation
   ``xn`` of a point ``X`` (camera frame) is replaced by ``xn + (π_c(X) − π_c⁻¹(π_exact(X)))``,
   the central model's prediction minus the exact pixel expressed in central coordinates. The
   central residual of the corrected observation is then the exact residual at that ``X``, so
   PnP refinement and pycolmap's BA minimise exact reprojection errors; the correction is
   re-linearised at the current estimate each time a pose is refined or a BA is built (the
   Jacobian stays the central model's, which is within ~1 px of exact over the range, so the
   fixed point is the exact optimum). This needs depths in metres: the correction depends on
   the distance (that is the whole flat-port effect), and a monocular map has no metric scale.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.camera.flatport import CentralApproximation, FlatPortCamera
from vbm.geometry.lie import pose_inverse


@dataclass
class ExactRefraction:
    """Per-observation corrections that make central-model residuals exact flat-port residuals.

    ``metres_per_unit``: size of one map unit in metres (1 for a metric map).
    """

    camera: FlatPortCamera
    approx: CentralApproximation
    metres_per_unit: float = 1.0

    def correct(self, xn: np.ndarray, X_cam: np.ndarray) -> np.ndarray:
        """Corrected normalised observations [N,2] of points X_cam [N,3] (central frame, map units).

        Observations whose point cannot be projected exactly (behind the port, outside the
        lens domain) are returned unchanged.
        """
        xn = np.asarray(xn, float).reshape(-1, 2)
        if not len(xn):
            return xn.copy()
        Xm = np.asarray(X_cam, float).reshape(-1, 3) * self.metres_per_unit
        Xl = Xm + np.array([0.0, 0.0, self.approx.axial_offset_m])
        u, ok = self.camera.project(Xl)
        ok &= Xm[:, 2] > 0
        out = xn.copy()
        if not ok.any():
            return out
        xe = self.approx.camera.undistort(u[ok])
        model = Xm[ok, :2] / Xm[ok, 2:3]
        d = model - xe
        good = np.all(np.isfinite(d), axis=1)
        idx = np.flatnonzero(ok)[good]
        out[idx] += d[good]
        return out

    def correct_keyframe(self, T_cw: np.ndarray, X_world: np.ndarray, xn: np.ndarray) -> np.ndarray:
        """``correct`` for observations of world points in a keyframe of pose ``T_cw``."""
        Xc = np.asarray(X_world, float).reshape(-1, 3) @ T_cw[:3, :3].T + T_cw[:3, 3]
        return self.correct(xn, Xc)

    def refine_pose(self, T_cw: np.ndarray, X_world: np.ndarray, xn: np.ndarray, inliers: np.ndarray,
                    iterations: int, passes: int) -> np.ndarray:
        """Pose-only LM refinement on exact residuals: ``passes`` re-linearisations of the
        corrections, each followed by ``iterations`` LM steps (OpenCV, K = I) on the inliers."""
        sel = np.flatnonzero(inliers)
        if len(sel) < 6:
            return T_cw
        X = np.ascontiguousarray(X_world[sel], np.float64)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iterations), 1e-12)
        T = T_cw
        for _ in range(int(passes)):
            xc = np.ascontiguousarray(self.correct_keyframe(T, X, xn[sel]), np.float64)
            rv, _ = cv2.Rodrigues(T[:3, :3])
            rv, tv = cv2.solvePnPRefineLM(X, xc, np.eye(3), None, rv, T[:3, 3].reshape(3, 1).copy(), crit)
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rv)[0]
            T[:3, 3] = tv.ravel()
        return T


def exact_initial_ba(m: Any, kf0: Any, kf1: Any, pids: np.ndarray, camera: Any, refraction: ExactRefraction,
                     passes: int, huber_px: float, iterations: int, outlier_px: float) -> None:
    """The two-view BA of a new map again on exact residuals, once the map is metric (in place).

    The initial pair is found and bundle-adjusted through the central model (there are no
    metres yet), whose small error biases a short baseline's relative rotation: noise-free,
    frames 0-1 of the housings survey at 0.6 m behind the deep glass port keep 0.14-0.34° after
    the central two-view BA, 0.001-0.005° after this one. Local BA then holds that pair fixed
    (``min_fixed=2``), so the bias would stay in the map. ``passes`` re-linearisations of the
    corrections with ``kf0`` fixed; the median depth of the points in ``kf0`` (the metric scale
    just set) is kept, as the two-view BA leaves the scale nearly free.
    """
    from vbm.slam.optimizer import bundle_adjust
    from vbm.slam.tracking import project

    def median_depth() -> float:
        alive = pids[m.alive[pids]]
        return float(np.median(project(kf0.T_cw, m.xyz[alive])[1])) if len(alive) else float("nan")

    z0 = median_depth()
    for _ in range(int(passes)):
        bundle_adjust(m, [kf0.id, kf1.id], camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
                      huber_px=huber_px, max_iterations=iterations, outlier_px=outlier_px, fixed_kfs=[kf0.id],
                      min_fixed=1, refraction=refraction)
    s = z0 / median_depth()
    if np.isfinite(s) and s > 0:    # kf0 is the world frame: scaling about it keeps it in place
        alive = pids[m.alive[pids]]
        m.xyz[alive] *= s
        kf1.T_cw[:3, 3] *= s


def to_lens_frame(T_wc: np.ndarray, approx: CentralApproximation | None, metres_per_unit: float) -> np.ndarray:
    """Camera-to-world poses [N,4,4] of the central model's centre → poses of the lens centre.

    X_world = T_wc · X_central and X_lens = X_central + c·e_z, so T_w,lens = T_wc · T_central,lens
    with T_central,lens = (T_lens,central)⁻¹ a shift by −c along the axis (in map units).
    NaN poses stay NaN.
    """
    T_wc = np.asarray(T_wc, float)
    if approx is None or approx.axial_offset_m == 0.0 or not len(T_wc):
        return T_wc
    T_cl = pose_inverse(approx.lens_from_central(metres_per_unit))
    return T_wc @ T_cl


def depth_range(cfg_camera: dict[str, Any]) -> tuple[float, float]:
    """The depth range (m) the central model is fitted over, from the track config's camera block:
    ``flatport_depth_range_m`` [min, max] when given, else the working distance times
    ``flatport_depth_range_factors`` [lo, hi]."""
    from vbm.errors import ConfigError

    rng = cfg_camera.get("flatport_depth_range_m")
    if rng is not None:
        try:
            lo, hi = (float(v) for v in rng)
        except (TypeError, ValueError):
            raise ConfigError(f"expected [min, max] in metres, got {rng!r}", field="camera.flatport_depth_range_m") \
                from None
    else:
        wd = float(cfg_camera["flatport_working_distance_m"])
        try:
            a, b = (float(v) for v in cfg_camera["flatport_depth_range_factors"])
        except (TypeError, ValueError, KeyError):
            raise ConfigError("expected [low, high] factors of the working distance",
                              field="camera.flatport_depth_range_factors") from None
        lo, hi = wd * a, wd * b
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ConfigError(f"expected 0 < min <= max, got {lo:g}:{hi:g} m", field="camera.flatport_depth_range_m")
    return lo, hi


def working_distance_scale(slam: Any, working_distance_m: float, axial_offset_m: float) -> list[dict[str, Any]]:
    """Scale each map so that its median scene depth over the dive is the working distance (in place).

    ``camera.flatport_fit: approx_exact``: a monocular map has no metric scale, and the exact
    flat-port corrections need one; the user's ``--working-distance`` is the dive's typical
    distance to the scene, so each map's median over its posed frames of the frame's median
    scene depth (its reference keyframe's points seen from the frame's pose, from the central
    model's centre, hence ``working_distance − c``) is set to it. Over frames, not keyframes,
    which are denser where the view changes fast (low altitude: on the housings survey, 0.5-3 m,
    the keyframes' median altitude is 0.74-0.80x the frames'); nor the first keyframe's depth,
    0.33-1.15x the dive's median there. The result is approximate metres (as good as the working
    distance), for the corrections, whose error at a wrong scale grows with that scale error
    (not with the depth range, as the central model's does); the outputs are not claimed metric.
    Returns one record per map scaled.
    """
    from vbm.slam.refinement import frame_poses
    from vbm.slam.tracking import project

    m, atlas = slam.map, slam.atlas
    poses, seg_of = frame_poses(slam)
    depths: dict[int, list[float]] = {}
    for rec, T, seg in zip(slam.records, poses, seg_of):
        if T is None or rec.ref_kf < 0:
            continue
        k, seen = int(rec.ref_kf), 0
        while k not in m.keyframes and k in atlas.removed_kf and seen < 10_000:   # a removed one: its parent
            k, seen = int(atlas.removed_kf[k][0]), seen + 1
        if k not in m.keyframes:
            continue
        pids = np.asarray(m.keyframes[k].pids)
        pids = pids[(pids >= 0) & m.alive[pids]] if len(pids) else pids
        if len(pids) < 10:
            continue
        z = project(T, m.xyz[pids])[1]
        z = z[np.isfinite(z) & (z > 0)]
        if len(z) >= 10:
            depths.setdefault(int(seg), []).append(float(np.median(z)))
    target = float(working_distance_m) - float(axial_offset_m)
    out = []
    for seg, zs in sorted(depths.items()):
        s = target / float(np.median(zs))
        if not (np.isfinite(s) and s > 0):
            continue
        atlas.rescale(seg, s)
        out.append({"map": seg, "frames": len(zs), "factor": s, "median_depth_m": target + float(axial_offset_m)})
    return out
