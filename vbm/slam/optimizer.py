"""Bundle adjustment through pycolmap (Ceres): local BA on a covisibility window and global BA.

The map is copied into a throw-away ``pycolmap.Reconstruction`` with one PINHOLE camera in
*undistorted* pixel units (observations are normalised coordinates times f plus c, so the
robust loss scale is in pixels), optimised with a Huber loss, and copied back. Ceres runs
single-threaded so that the result is bit-for-bit reproducible.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vbm._pycolmap import pycolmap
from vbm.slam.map import Map


@dataclass
class BAResult:
    """What one BA did: sizes, cost change and the observations it rejected."""

    n_keyframes: int
    n_fixed: int
    n_points: int
    n_observations: int
    initial_cost: float
    final_cost: float
    n_outliers: int
    n_points_culled: int


def bundle_adjust(m: Map, variable_kfs: list[int], fx: float, fy: float, cx: float, cy: float,
                  width: int, height: int, huber_px: float = 2.0, max_iterations: int = 20,
                  outlier_px: float = 2.45, fixed_kfs: list[int] | None = None,
                  min_fixed: int = 1) -> BAResult | None:
    """Refine the poses of ``variable_kfs`` and all alive points they see.

    Keyframes outside the set that see those points enter as constant poses (ORB-SLAM's local
    BA, Mur-Artal et al. 2015 §VI-D). If fewer than ``min_fixed`` are constant, the oldest
    variable ones are held fixed to pin the gauge (7 DoF for monocular). After the solve,
    observations with reprojection error above ``outlier_px`` are removed and points left with
    fewer than two observations are culled.
    """
    var = sorted(k for k in set(variable_kfs) if k in m.keyframes)
    if not var:
        return None
    pts = m.local_points(var)
    if len(pts) < 10:
        return None
    observers = sorted({k for p in pts.tolist() for k in m.point_kfs[p]} & set(m.keyframes))
    fixed = sorted(set(observers) - set(var)) + sorted(set(fixed_kfs or []) & set(m.keyframes))
    fixed = sorted(set(fixed))
    var = [k for k in var if k not in fixed]
    if len(fixed) < min_fixed:
        need = min_fixed - len(fixed)
        fixed = sorted(fixed + var[:need])
        var = var[need:]
    if not var:
        return None
    kfs = sorted(set(var) | set(fixed))

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[fx, fy, cx, cy], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    f = np.array([fx, fy])
    c = np.array([cx, cy])
    in_set = np.zeros(m.n_points, bool)
    in_set[pts] = True
    # per keyframe: its observations of points in the set, in pycolmap's point2D order
    per_kf: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for k in kfs:
        kf = m.keyframes[k]
        sel = in_set[kf.pids] if len(kf.pids) else np.zeros(0, bool)
        pids_k, xn_k = kf.pids[sel], kf.xn[sel]
        per_kf[k] = (pids_k, xn_k)
        R = kf.T_cw[:3, :3]
        t = kf.T_cw[:3, 3]
        img = pycolmap.Image(name=str(k), keypoints=xn_k * f + c, camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    # tracks: group (image_id, point2D_idx) by point id
    img_ids = np.concatenate([np.full(len(per_kf[k][0]), k + 1) for k in kfs])
    p2d = np.concatenate([np.arange(len(per_kf[k][0])) for k in kfs])
    pid_all = np.concatenate([per_kf[k][0] for k in kfs])
    order = np.lexsort((img_ids, pid_all))
    pid_s, img_s, p2d_s = pid_all[order], img_ids[order], p2d[order]
    starts = np.flatnonzero(np.r_[True, pid_s[1:] != pid_s[:-1]])
    ends = np.r_[starts[1:], len(pid_s)]
    colmap_id: dict[int, int] = {}
    n_obs = 0
    for s, e in zip(starts.tolist(), ends.tolist()):
        if e - s < 2:
            continue
        tr = pycolmap.Track()
        for i, j in zip(img_s[s:e].tolist(), p2d_s[s:e].tolist()):
            tr.add_element(i, j)
        p = int(pid_s[s])
        colmap_id[p] = rec.add_point3D(m.xyz[p], tr)
        n_obs += e - s
    if len(colmap_id) < 10:
        return None

    cfg = pycolmap.BundleAdjustmentConfig()
    for k in kfs:
        cfg.add_image(k + 1)
    for k in fixed:
        cfg.set_constant_rig_from_world_pose(k + 1)
    cfg.set_constant_cam_intrinsics(1)
    opt = pycolmap.BundleAdjustmentOptions()
    opt.print_summary = False
    opt.refine_focal_length = False
    opt.refine_principal_point = False
    opt.refine_extra_params = False
    opt.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    opt.ceres.loss_function_scale = float(huber_px)
    so = opt.ceres.solver_options
    so.num_threads = 1
    so.max_num_iterations = int(max_iterations)
    ba = pycolmap.create_default_bundle_adjuster(opt, cfg, rec)
    summary = ba.solve()
    cs = summary.ceres_summary if hasattr(summary, "ceres_summary") else None
    init_cost = float(getattr(cs, "initial_cost", np.nan)) if cs is not None else np.nan
    final_cost = float(getattr(cs, "final_cost", np.nan)) if cs is not None else np.nan

    for k in var:
        cw = rec.image(k + 1).cam_from_world()
        T = np.eye(4)
        T[:3, :3] = cw.rotation.matrix()
        T[:3, 3] = cw.translation
        m.keyframes[k].T_cw = T
    ids = np.fromiter(colmap_id.keys(), np.int64, len(colmap_id))
    m.xyz[ids] = np.array([rec.point3D(colmap_id[p]).xyz for p in ids.tolist()])

    # reject observations that still do not fit (chi² 95 % for 2 DoF: 5.991 px² at σ = 1)
    n_out = 0
    thr = outlier_px
    for k in kfs:
        kf = m.keyframes[k]
        pk, xk = per_kf[k]
        if not len(pk):
            continue
        P = m.xyz[pk] @ kf.T_cw[:3, :3].T + kf.T_cw[:3, 3]
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm((P[:, :2] / z[:, None] - xk) * f, axis=1)
        bad = ~(err < thr) | ~(z > 0)
        if bad.any():
            m.remove_observation(kf, pk[bad])
            n_out += int(bad.sum())
    nob = np.fromiter((len(m.point_kfs[p]) for p in ids.tolist()), np.int64, len(ids))
    dead = ids[nob < 2]
    m.kill_points(dead)
    return BAResult(len(var), len(fixed), len(colmap_id), n_obs, init_cost, final_cost, n_out, len(dead))
