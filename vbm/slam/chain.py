"""Frame-to-frame chaining: a frame the map cannot locate, posed by its relative motion to the last
keyframe, its scale from the map's depths where both views see the seabed.

At a low frame rate on a low pass (a 1 fps survey ~1 m above the seabed) a frame overlaps the
one before it by ~55-65 % but the one before that by only ~10-30 %. The map's points near the
last keyframe were triangulated from that keyframe and the frame before it, so only those in
the three views' common band can be seen again: often fewer than PnP's ``min_inliers`` (30),
and the tracker then began a new two-view map at every frame (seed 2 of the 1 fps survey: ten
restarts in a row), each joined to the last by its shared frame and, with no shared point, by
the camera's speed. The relative motion to the last keyframe needs no map point: the two views'
ORB matches give it up to scale (as for a new map's first pair: homography or essential
matrix). The map points the keyframe observes at the matched keypoints, or a few pixels from
them, fix the scale (the median ratio of their map depths to the two-view depths there, as
``registration.two_view`` does for leftover frames with its matched map points only), and those
at the keypoints check the pose by reprojection. Fifteen depth pairs fix one number well where
PnP needs thirty points for six.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vbm.slam.frontend import Frontend
from vbm.slam.initializer import initialize
from vbm.slam.map import KeyFrame, Map
from vbm.slam.map_scale import log_ratio_stats
from vbm.slam.relocalizer import match_descriptors
from vbm.slam.tracking import PoseEstimate, estimate_pose, project
from vbm.slam.wide_baseline import search_by_projection


@dataclass
class ChainResult:
    """A frame's pose chained from a keyframe and the keypoint <-> map-point matches that back it."""

    est: PoseEstimate
    kp_idx: np.ndarray       # keypoints of the frame that see map points
    pids: np.ndarray         # their map point ids
    scale: float             # map units per two-view unit (the pair's median depth 1)
    n_shared: int            # map points of the keyframe matched in the frame (their depth ratios gave the scale)
    scale_error: float       # standard error of the log scale
    visible_pids: np.ndarray  # local points projected inside the frame (found/visible counters)
    new_kp: np.ndarray       # keypoints of the frame matched to keyframe keypoints that are no map point yet ...
    new_kf_kp: np.ndarray    # ... and those keyframe keypoints: candidate tracks, triangulated at the frame's keyframe


def chain_from_keyframe(m: Map, fe: Frontend, kf: KeyFrame, kp_px: np.ndarray, kp_desc: np.ndarray,
                        local_pids: np.ndarray, cfg: dict[str, Any], track_cfg: dict[str, Any],
                        init_cfg: dict[str, Any], seed: int = 0) -> ChainResult | str:
    """Pose a frame (ORB keypoints ``kp_px`` / ``kp_desc``) by its relative motion to keyframe ``kf``.

    ``cfg`` is ``wide_baseline`` of configs/track.yaml (its ``chain`` subsection for the
    thresholds), ``track_cfg`` ``tracking``, ``init_cfg`` ``initializer``. Steps: ratio matches
    frame <-> keyframe; the pair's motion by ``initialize`` (homography or essential matrix, at
    least ``chain.min_inliers`` matches and as many points triangulated); the scale from
    the depth ratios of the matched keyframe keypoints to the map points the keyframe observes
    within ``pair_px`` of them (at least
    ``min_depth_pairs`` pairs, standard error of the log ratio at most ``max_scale_error``); the map
    points must reproject within ``max_known_px`` (median) by the scaled pose. Then the local
    map (``local_pids``) is searched around its projection by that pose (TrackLocalMap's narrow
    window); with ``wide_baseline.min_inliers`` of them found the pose is refined on them,
    otherwise the two-view pose stands. A check that fails gives its name instead.
    """
    cc = cfg["chain"]
    f = float(fe.f)
    if kf.kp_xn is None or kf.desc is None or kf.kp_pid is None or len(kf.desc) < 8 or len(kp_desc) < 8:
        return "no features"
    qi, ti = match_descriptors(kp_desc, kf.desc, float(cc["match_ratio"]), int(cfg["max_hamming"]))
    if len(qi) < int(cc["min_inliers"]):
        return "matches"
    xn_all = fe.normalize(kp_px)
    x1, x2 = kf.kp_xn[ti].astype(float), xn_all[qi]
    # the two views' motion as a new map's first pair gets it: a homography or an essential matrix,
    # whichever explains the matches better, with its checks (on a flat seabed the 5-point
    # solution alone may be the wrong one of its two: a forward motion for a sideways one)
    icfg = {**init_cfg, "min_matches": int(cc["min_inliers"]), "min_triangulated": int(cc["min_inliers"])}
    cv2.setRNGSeed(seed)
    res = initialize(x1, x2, f, icfg)
    if not res.ok:
        return "two views"
    T_rel, good = res.T_cw, res.good          # keyframe camera -> frame camera, median depth 1
    qi, ti, X1 = qi[good], ti[good], res.X[good]
    x1 = kf.kp_xn[ti].astype(float)
    # the scale: the map's depth in the keyframe against the two-view depth, at the same place of
    # the keyframe's image. Few of the map points are among the two-view matches (the map's points
    # near the keyframe were triangulated with the view before it, the frame sees its other side),
    # so a two-view point is paired with the keyframe's nearest observed map point within
    # ``pair_px`` (the seabed's depth changes little over a few pixels; the median absorbs relief)
    pk = kf.pids
    sel = m.alive[pk] & (m.segment[pk] == kf.segment)
    pk, xk = pk[sel], kf.xn[sel]
    if len(pk):
        dist, near = cKDTree(xk).query(x1, k=1, distance_upper_bound=float(cc["pair_px"]) / f)
    else:
        dist, near = np.full(len(x1), np.inf), np.zeros(len(x1), np.int64)
    has = np.isfinite(dist)
    if int(has.sum()) < int(cc["min_depth_pairs"]):
        return "shared points"
    z_map = (kf.T_cw[:3, :3] @ m.xyz[pk[near[has]]].T).T[:, 2] + kf.T_cw[2, 3]
    lr = np.log(np.maximum(z_map, 1e-9) / np.maximum(X1[has, 2], 1e-9))
    med, spread, _ = log_ratio_stats(lr)
    # the spread over sqrt(n), not log_ratio_stats' 1.2533 x that (chain.max_scale_error was set on this)
    err = spread / np.sqrt(len(lr))
    if not err <= float(cc["max_scale_error"]):
        return "scale error"
    s = float(np.exp(med))
    T = T_rel.copy()
    T[:3, 3] *= s
    T_cw = T @ kf.T_cw
    # the map points observed where a matched keypoint is (within attach_px) are seen in the
    # frame: they check the scaled pose (a wrong scale or motion moves them off)
    same = np.zeros(len(qi), bool)
    same[has] = dist[has] * f <= float(cc["attach_px"])
    kj, pj = qi[same], pk[near[same]]
    if len(kj):
        xp, z = project(T_cw, m.xyz[pj])
        res = np.linalg.norm(xp - xn_all[kj], axis=1) * f
        if len(kj) >= int(cc["min_known"]) and not float(np.median(res)) <= float(cc["max_known_px"]):
            return "reprojection"
        inl = (res <= float(track_cfg["outlier_px"]) * 2) & (z > 0)
        kj, pj = kj[inl], pj[inl]
        kj, keep = np.unique(kj, return_index=True)
        pj = pj[keep]
        pj, keep = np.unique(pj, return_index=True)
        kj = kj[keep]
    n_shared = int(has.sum())
    # the two-view matches that are no map point yet: candidate tracks born in the keyframe
    fresh = ~same
    new_kp, new_kf_kp = qi[fresh], ti[fresh]
    # TrackLocalMap by the chained pose: points of the local map seen here besides the keyframe's
    kj2, pj2, vis = search_by_projection(m, fe, T_cw, local_pids, kp_px, kp_desc, float(cfg["refine_radius_px"]),
                                         int(cfg["max_hamming"]), float(cfg["refine_ratio"]))
    est = PoseEstimate(True, T_cw, np.ones(len(kj), bool), int(len(kj)))
    if len(kj2) >= int(cfg["min_inliers"]):
        ref = estimate_pose(m.xyz[pj2], xn_all[kj2], T_cw, f, track_cfg)
        if ref.ok and ref.n_inliers >= int(cfg["min_inliers"]):
            est, kj, pj = ref, kj2[ref.inliers], pj2[ref.inliers]
    else:
        # the narrow search's points that agree with the chained pose join the keyframe's ones
        if len(kj2):
            xq, zq = project(T_cw, m.xyz[pj2])
            agree = (np.linalg.norm(xq - xn_all[kj2], axis=1) * f <= float(track_cfg["outlier_px"]) * 2) & (zq > 0)
            new = agree & ~np.isin(kj2, kj) & ~np.isin(pj2, pj)
            kj, pj = np.r_[kj, kj2[new]], np.r_[pj, pj2[new]]
            est = PoseEstimate(True, T_cw, np.ones(len(kj), bool), int(len(kj)))
    return ChainResult(est, kj.astype(np.int64), pj.astype(np.int64), s, n_shared, err, vis, new_kp, new_kf_kp)
