"""Relocalisation when tracking is lost: place recognition, descriptor matching, PnP-RANSAC.

ORB-SLAM §V-C: the frame's ORB features are turned into a bag-of-words vector; the most
similar keyframes are candidates; each candidate's map-point descriptors are matched to the
frame (Lowe's ratio test) and PnP-RANSAC gives a pose that must be supported by enough
inliers, after which a projection search over the candidate's covisible points adds more.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.slam.bow import Vocabulary
from vbm.slam.frontend import Frontend
from vbm.slam.local_mapping import match_projected, one_to_one
from vbm.slam.map import Map
from vbm.slam.tracking import estimate_pose, project


@dataclass
class Relocalization:
    """A recovered pose with the 2D–3D matches that support it."""

    T_cw: np.ndarray
    kp_idx: np.ndarray      # keypoint indices in the frame
    pids: np.ndarray        # matched map point ids
    kf_id: int              # the candidate keyframe that matched
    n_inliers: int


def match_descriptors(d1: np.ndarray, d2: np.ndarray, ratio: float, max_hamming: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force Hamming matches d1→d2 passing Lowe's ratio test, one-to-one."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = bf.knnMatch(d1, d2, k=2)
    q, t, dist = [], [], []
    for pair in knn:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance and pair[0].distance <= max_hamming:
            q.append(pair[0].queryIdx)
            t.append(pair[0].trainIdx)
            dist.append(pair[0].distance)
    return one_to_one(np.array(q, np.int64), np.array(t, np.int64), np.array(dist))


def relocalize(m: Map, voc: Vocabulary, fe: Frontend, kp_px: np.ndarray, kp_desc: np.ndarray,
               cfg: dict[str, Any], track_cfg: dict[str, Any], segments: set[int] | None = None,
               exclude: set[int] | None = None) -> Relocalization | None:
    """Try to locate a frame (its ORB keypoints/descriptors) in the map; None if no candidate holds."""
    if len(kp_px) < int(cfg["min_inliers"]) or not m.keyframes:
        return None
    v = voc.transform(kp_desc)
    cands = [k for k, _ in voc.query(v, int(cfg["candidates"]), exclude)]
    # the most recent keyframes are always worth a try (a short loss usually ends near them)
    recent = sorted(m.keyframes)[-int(cfg["recent_keyframes"]):]
    for k in reversed(recent):
        if k not in cands and (exclude is None or k not in exclude):
            cands.append(k)
    if segments is not None:
        cands = [k for k in cands if m.keyframes[k].segment in segments]
    xn_all = fe.normalize(kp_px)
    best: Relocalization | None = None
    for k in cands:
        kf = m.keyframes[k]
        has = (kf.kp_pid >= 0)
        if has.sum() < int(cfg["min_inliers"]):
            continue
        has &= m.alive[np.maximum(kf.kp_pid, 0)]
        fi = np.flatnonzero(has)
        qi, ti = match_descriptors(kp_desc, kf.desc[fi], float(cfg["match_ratio"]), int(cfg["max_hamming"]))
        if len(qi) < int(cfg["min_inliers"]):
            continue
        pids = kf.kp_pid[fi[ti]]
        est = estimate_pose(m.xyz[pids], xn_all[qi], None, fe.f, {**track_cfg, "min_inliers": int(cfg["min_inliers"]),
                                                                   "ransac_iterations": int(cfg["ransac_iterations"])})
        if not est.ok:
            continue
        kp_idx, pids = qi[est.inliers], pids[est.inliers]
        # projection search over the candidate's local map for more support
        window = [k] + m.covisible(k)[: int(cfg["window"])]
        lp = np.setdiff1d(m.local_points(window), pids)
        if len(lp):
            xn, z = project(est.T_cw, m.xyz[lp])
            px = fe.to_pixels(np.where((z > 0)[:, None], xn, 1e6))
            inside = (z > 0) & fe.in_image(px, 2.0)
            lp, px = lp[inside], px[inside]
            free = np.ones(len(kp_px), bool)
            free[kp_idx] = False
            fidx = np.flatnonzero(free)
            pi, kj = match_projected(px, m.desc[lp], kp_px[fidx], kp_desc[fidx], float(cfg["search_radius_px"]),
                                     int(cfg["max_hamming"]), float(cfg["projection_ratio"]))
            if len(pi):
                kp_all = np.r_[kp_idx, fidx[kj]]
                pid_all = np.r_[pids, lp[pi]]
                est2 = estimate_pose(m.xyz[pid_all], xn_all[kp_all], est.T_cw, fe.f, track_cfg)
                if est2.ok and est2.n_inliers >= est.n_inliers:
                    est = est2
                    kp_idx, pids = kp_all[est.inliers], pid_all[est.inliers]
        if est.n_inliers >= int(cfg["min_inliers"]) and (best is None or est.n_inliers > best.n_inliers):
            best = Relocalization(est.T_cw, kp_idx, pids, k, est.n_inliers)
            if est.n_inliers >= int(cfg["accept_inliers"]):
                break
    return best
