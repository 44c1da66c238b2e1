"""Wide-baseline tracking by ORB descriptors, for when KLT cannot follow the image motion.

KLT guided by projection is the fast path at video rate; it fails when consecutive frames are
far apart (photo-mode stills, 1 Hz image sequences, ``--stride``, a jolt). Then the frame's ORB
keypoints are matched against the local map — the last keyframe and its covisible ones:

1. guided search around the projection by the predicted pose, in a wide window, with a
   best / second-best Hamming ratio test (ORB-SLAM's SearchByProjection, §V-B);
2. if that finds too little, unguided matching of the frame's descriptors against the local
   map's (Lowe's ratio test) and PnP-RANSAC without a prior pose (ORB-SLAM's
   TrackReferenceKeyFrame / relocalisation with the local map as the candidate);
3. TrackLocalMap (§V-D): with that pose, every local point is projected again and searched
   for in a narrow window, so points are re-found after any gap and tracks grow long;
   the final pose is refined on all of them.

Candidate tracks (features that wait for parallax before they are triangulated) follow by
descriptor along their epipolar line from their birth keyframe (``match_epipolar``), so new
map points are still made when no feature can be followed frame to frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.geometry.lie import hat, pose_inverse
from vbm.slam.frontend import Frontend
from vbm.slam.local_mapping import match_projected, one_to_one
from vbm.slam.map import Map
from vbm.slam.relocalizer import match_descriptors
from vbm.slam.tracking import PoseEstimate, Tracks, estimate_pose, project


@dataclass
class WideResult:
    """A pose from descriptor matching and the keypoint ↔ map-point matches behind it."""

    est: PoseEstimate
    kp_idx: np.ndarray       # keypoint indices in the frame (inliers only)
    pids: np.ndarray         # their map point ids
    method: str              # "guided" or "unguided": how the first pose was found
    n_visible: int           # local points that projected inside the image (for found/visible culling)
    visible_pids: np.ndarray


def local_window(m: Map, kf_id: int, size: int) -> list[int]:
    """The keyframe and its ``size`` most covisible keyframes."""
    if kf_id not in m.keyframes:
        return []
    return [kf_id] + m.covisible(kf_id)[:size]


def project_points(m: Map, fe: Frontend, T_cw: np.ndarray, pids: np.ndarray,
                   margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(ids, pixels) of the points ``pids`` that project in front of camera T_cw and inside the image."""
    if not len(pids):
        return pids, np.zeros((0, 2))
    xn, z = project(T_cw, m.xyz[pids])
    front = z > 0
    pids, xn = pids[front], xn[front]
    px = fe.to_pixels(xn)
    inside = fe.in_image(px, margin)
    return pids[inside], px[inside]


def search_by_projection(m: Map, fe: Frontend, T_cw: np.ndarray, pids: np.ndarray, kp_px: np.ndarray,
                         kp_desc: np.ndarray, radius: float, max_hamming: int, ratio: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Guided matching of map points projected by T_cw: (keypoint indices, point ids, visible ids)."""
    vis, px = project_points(m, fe, T_cw, pids, 2.0)
    pi, kj = match_projected(px, m.desc[vis], kp_px, kp_desc, radius, max_hamming, ratio)
    return kj, vis[pi], vis


def track_wide(m: Map, fe: Frontend, kp_px: np.ndarray, kp_desc: np.ndarray, local_pids: np.ndarray,
               T_pred: np.ndarray, cfg: dict[str, Any], track_cfg: dict[str, Any],
               seed: int = 0) -> WideResult | None:
    """Locate a frame from its ORB features against the local map points ``local_pids``.

    ``cfg`` is the ``wide_baseline`` section of configs/track.yaml, ``track_cfg`` the
    ``tracking`` one (PnP thresholds). None when neither guided nor unguided matching gives a
    pose with ``min_inliers`` inliers.
    """
    if len(kp_px) < int(cfg["min_inliers"]) or len(local_pids) < int(cfg["min_inliers"]):
        return None
    xn_all = fe.normalize(kp_px)
    pnp_cfg = {**track_cfg, "min_inliers": int(cfg["min_inliers"]), "ransac_iterations": int(cfg["ransac_iterations"])}
    mh = int(cfg["max_hamming"])
    best: tuple[PoseEstimate, np.ndarray, np.ndarray] | None = None
    method = "guided"
    # 1. guided search in a wide window around the prediction
    kj, pj, _ = search_by_projection(m, fe, T_pred, local_pids, kp_px, kp_desc, float(cfg["search_radius_px"]),
                                     mh, float(cfg["match_ratio"]))
    if len(kj) >= int(cfg["min_inliers"]):
        est = estimate_pose(m.xyz[pj], xn_all[kj], T_pred, fe.f, pnp_cfg)
        if est.ok:
            best = (est, kj[est.inliers], pj[est.inliers])
    # 2. unguided: descriptors against the whole local map, PnP-RANSAC without a prior
    if best is None or best[0].n_inliers < int(cfg["guided_enough"]):
        cv2.setRNGSeed(seed)
        qi, ti = match_descriptors(kp_desc, m.desc[local_pids], float(cfg["unguided_ratio"]), mh)
        if len(qi) >= int(cfg["min_inliers"]):
            est = estimate_pose(m.xyz[local_pids[ti]], xn_all[qi], None, fe.f, pnp_cfg)
            if est.ok and (best is None or est.n_inliers > best[0].n_inliers):
                best = (est, qi[est.inliers], local_pids[ti][est.inliers])
                method = "unguided"
    if best is None:
        return None
    # 3. TrackLocalMap: re-project every local point by the found pose, narrow window
    est0 = best[0]
    kj, pj, vis = search_by_projection(m, fe, est0.T_cw, local_pids, kp_px, kp_desc, float(cfg["refine_radius_px"]),
                                       mh, float(cfg["refine_ratio"]))
    est = estimate_pose(m.xyz[pj], xn_all[kj], est0.T_cw, fe.f, track_cfg) if len(kj) else est0
    if est.ok and est.n_inliers >= est0.n_inliers:
        return WideResult(est, kj[est.inliers], pj[est.inliers], method, len(vis), vis)
    return WideResult(est0, best[1], best[2], method, len(vis), vis)


def match_epipolar(tracks: Tracks, cand: np.ndarray, m: Map, T_cw: np.ndarray, kp_xn: np.ndarray,
                   kp_desc: np.ndarray, free: np.ndarray, f: float, cfg: dict[str, Any]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate tracks ``cand`` re-found among free keypoints: (track indices, keypoint indices).

    A candidate's birth keyframe pose and normalised position define its epipolar line in the
    current frame (x₂ᵀ E x₁ = 0, E = [t]ₓ R of the relative pose); only keypoints within
    ``epipolar_px`` of it compete, the best Hamming distance must pass the ratio test, and a
    keypoint goes to one candidate only.
    """
    fk = np.flatnonzero(free)
    if not len(cand) or not len(fk):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    h2 = np.c_[kp_xn[fk], np.ones(len(fk))]
    thr = float(cfg["epipolar_px"]) / f
    mask = np.zeros((len(cand), len(fk)), np.uint8)
    for b in np.unique(tracks.birth_kf[cand]).tolist():
        rows = np.flatnonzero(tracks.birth_kf[cand] == b)
        if b not in m.keyframes:
            continue
        T = T_cw @ pose_inverse(m.keyframes[b].T_cw)
        if np.linalg.norm(T[:3, 3]) < 1e-9:      # no baseline: every point lies on every line
            continue
        E = hat(T[:3, 3]) @ T[:3, :3]
        lines = np.c_[tracks.birth_xn[cand[rows]], np.ones(len(rows))] @ E.T      # [R,3] in the current frame
        d = np.abs(lines @ h2.T) / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-12)[:, None]
        mask[rows] = d < thr
    ti, kj = masked_ratio_matches(tracks.birth_desc[cand], kp_desc[fk], mask, float(cfg["epipolar_ratio"]),
                                  int(cfg["max_hamming"]))
    return cand[ti], fk[kj]


def masked_ratio_matches(d1: np.ndarray, d2: np.ndarray, mask: np.ndarray, ratio: float,
                         max_hamming: int) -> tuple[np.ndarray, np.ndarray]:
    """Hamming matches (i1, i2), one-to-one, where view 1's descriptor i1 competes only among the
    d2 that ``mask`` [N1,N2] allows (an epipolar band): the best must be within ``max_hamming``
    and below ``ratio`` times the second best (a lone candidate passes)."""
    rows = np.flatnonzero(mask.any(1))
    if not len(rows):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(np.ascontiguousarray(d1[rows]), np.ascontiguousarray(d2), k=2,
                                                    mask=np.ascontiguousarray(mask[rows], dtype=np.uint8))
    ti, kj, hb = [], [], []
    for r, pair in zip(rows.tolist(), knn):
        if not pair or pair[0].distance > max_hamming:
            continue
        if len(pair) == 2 and not pair[0].distance < ratio * pair[1].distance:
            continue
        ti.append(r)
        kj.append(pair[0].trainIdx)
        hb.append(pair[0].distance)
    return one_to_one(ti, kj, hb)
