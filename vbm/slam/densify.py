"""New map points for the offline refinement: corners of a keyframe found in the keyframe before it.

Tracking keeps the few hundred points per keyframe that it needs to follow the camera; the
pose of a frame refined against the map is only as good as the number of independent points
it sees (on reef_lens, killing half the map's points before the refinement raised its ATE
from 1.74 to 2.51 mm, about √2). COLMAP maps ~9× more points on the same frames. Here,
when the refinement reaches a keyframe, corners (Shi–Tomasi, ``cv2.goodFeaturesToTrack``)
away from its existing observations are searched in the previous keyframe of its map by
Lucas–Kanade, seeded where the local depth of the map puts them (the median depth of the
nearest observed points) and with the image warped into the other view (the homography of
those predictions, as the re-matching does); a find that does not track back to its corner
(forward–backward check) is dropped. The pairs are triangulated with the two keyframe poses
(ORB-SLAM's checks: in front of both, reprojection, parallax) and become map points; the
re-matching pass then finds them in every frame and keyframe that sees them, like the
tracked points, and the global BA refines them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vbm.geometry.triangulation import checked_triangulation
from vbm.slam.map import KeyFrame, Map
from vbm.slam.tracking import project


def corners_to_add(gray: np.ndarray, taken_px: np.ndarray, n: int, min_distance: float, quality: float,
                   margin: float) -> np.ndarray:
    """Up to ``n`` Shi–Tomasi corners [M,2] at least ``min_distance`` px from ``taken_px`` and each other."""
    h, w = gray.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    b = int(np.ceil(margin))
    mask[b:h - b, b:w - b] = 255
    r = max(1, int(round(min_distance)))
    for u, v in np.round(taken_px).astype(int).tolist():
        cv2.circle(mask, (u, v), r, 0, -1)
    c = cv2.goodFeaturesToTrack(gray, maxCorners=int(n), qualityLevel=float(quality), minDistance=float(min_distance),
                                mask=mask, blockSize=5)
    return np.zeros((0, 2)) if c is None else c.reshape(-1, 2).astype(float)


def predicted_depths(query_px: np.ndarray, known_px: np.ndarray, known_z: np.ndarray, k: int) -> np.ndarray:
    """Depth at each query pixel: the median depth of its ``k`` nearest observed points."""
    k = min(k, len(known_px))
    _, j = cKDTree(known_px).query(query_px, k=k)
    return np.median(known_z[np.asarray(j).reshape(len(query_px), k)], axis=1)


def intensity_centroid_angles(gray: np.ndarray, px: np.ndarray, radius: int = 15) -> np.ndarray:
    """ORB's keypoint orientation (degrees): the angle of the intensity centroid over a disc (Rublee et al. 2011).

    ``ORB.compute`` keeps a given keypoint's angle; the tracked keypoints carry ORB's own, so new
    points get theirs the same way to be matchable against them. Points nearer the border than
    ``radius`` get 0 (ORB then drops them anyway)."""
    h, w = gray.shape[:2]
    d = np.arange(-radius, radius + 1)
    dx, dy = np.meshgrid(d, d)
    disc = dx ** 2 + dy ** 2 <= radius ** 2
    dx, dy = dx[disc], dy[disc]
    uv = np.round(px).astype(int)
    inside = (uv[:, 0] >= radius) & (uv[:, 0] < w - radius) & (uv[:, 1] >= radius) & (uv[:, 1] < h - radius)
    out = np.zeros(len(px))
    if inside.any():
        u, v = uv[inside, 0], uv[inside, 1]
        patch = gray[v[:, None] + dy[None], u[:, None] + dx[None]].astype(np.float64)
        out[inside] = np.degrees(np.arctan2(patch @ dy, patch @ dx)) % 360.0
    return out


@dataclass
class NewPoints:
    """Points ``find_new_points`` made, not yet in the map (``add_new_points`` adds them)."""

    X: np.ndarray            # [N,3] world points
    desc: np.ndarray         # [N,32] ORB descriptors
    color: np.ndarray        # [N,3] colours
    xn_kf: np.ndarray        # [N,2] their observations in the keyframe ...
    xn_other: np.ndarray     # ... and in the other keyframe (normalised)
    segment: int


def add_new_points(m: Map, kf: KeyFrame, other: KeyFrame, new: NewPoints | None) -> int:
    """Add ``find_new_points``' points to the map, observed in both keyframes; their number."""
    if new is None:
        return 0
    pid = m.add_points(new.X, new.desc, new.color, segment=new.segment)
    m.add_observations(kf, pid, new.xn_kf)
    m.add_observations(other, pid, new.xn_other)
    return len(pid)


def find_new_points(m: Map, fe: Any, kf: KeyFrame, gray: np.ndarray, other: KeyFrame, other_gray: np.ndarray,
                    bgr: np.ndarray | None, cfg: dict[str, Any],
                    warp: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
                    orb_gray: np.ndarray | None = None) -> NewPoints | None:
    """New map points from corners of ``kf`` found in ``other`` (an earlier keyframe of its map), not
    yet added (``add_new_points`` adds them): it only reads the map (and ``warp``'s counter), so it
    can run beside work that reads the map too (the refinement's re-matching of the frames before
    ``kf``); None when there are none.

    ``gray`` / ``other_gray``: the two keyframes' images as the refinement searches them;
    ``orb_gray``: ``kf``'s image as tracking prepared it (default ``gray``), where the new points'
    ORB descriptors are computed, so that they match the keypoints tracking extracted.
    ``warp(img, p0, pred)`` returns the template image and points warped into the other view
    (``refinement._Matcher._warped``)."""
    sel = m.alive[kf.pids]
    pids, xn = kf.pids[sel], kf.xn[sel]
    if len(pids) < 10:
        return None
    f = float(fe.f)
    px_known = fe.to_pixels(xn)
    corners = corners_to_add(gray, px_known, int(cfg["new_points_per_keyframe"]), float(cfg["new_points_spacing_px"]),
                             float(cfg["new_points_quality"]), float(cfg["margin_px"]))
    if len(corners) < 8:
        return None
    # each corner's point at the local depth of the map, projected into the other keyframe
    _, z_known = project(kf.T_cw, m.xyz[pids])
    ok = z_known > 0
    z = predicted_depths(corners, px_known[ok], z_known[ok], int(cfg["new_points_depth_neighbours"]))
    xn_c = fe.normalize(corners)
    Xc = np.column_stack([xn_c * z[:, None], z])
    R, t = kf.T_cw[:3, :3], kf.T_cw[:3, 3]
    Xw = (Xc - t) @ R                          # R^T (Xc - t)
    xo, zo = project(other.T_cw, Xw)
    pred = np.full((len(corners), 2), np.nan)
    front = zo > 0
    pred[front] = fe.to_pixels(xo[front])
    keep = front & fe.in_image(pred, float(cfg["margin_px"]))
    corners, xn_c, pred = corners[keep], xn_c[keep], pred[keep]
    if len(corners) < 8:
        return None
    win = (int(cfg["klt_window"]),) * 2
    levels = int(cfg["new_points_klt_levels"])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    tmpl, p0 = warp(gray, corners, pred)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(tmpl, other_gray, np.ascontiguousarray(p0, np.float32).reshape(-1, 1, 2),
                                         np.ascontiguousarray(pred, np.float32).reshape(-1, 1, 2).copy(),
                                         winSize=win, maxLevel=levels, criteria=crit,
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2).astype(float)
    # back from the other keyframe into this one's (unwarped) image: it must land on the corner
    pb, stb, _ = cv2.calcOpticalFlowPyrLK(other_gray, gray, np.ascontiguousarray(p1, np.float32).reshape(-1, 1, 2),
                                          np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2).copy(),
                                          winSize=win, maxLevel=1, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    good = (st.ravel() == 1) & (stb.ravel() == 1) & fe.in_image(p1, float(cfg["margin_px"])) & \
        (np.linalg.norm(pb.reshape(-1, 2) - corners, axis=1) < float(cfg["new_points_forward_backward_px"]))
    if good.sum() < 8:
        return None
    corners, xn_c, xn_o = corners[good], xn_c[good], fe.normalize(p1[good])
    X, ok, _ = checked_triangulation(kf.T_cw, other.T_cw, xn_c, xn_o, float(cfg["outlier_px"]) / f,
                                     np.radians(float(cfg["new_points_min_parallax_deg"])))
    if not ok.any():
        return None
    # ORB descriptors (the all-keyframes search and loop closing match points by them); a corner
    # too near the border for ORB's patch gets none and is not added
    og = gray if orb_gray is None else orb_gray
    angles = intensity_centroid_angles(og, corners[ok])
    kps = [cv2.KeyPoint(float(u), float(v), 31.0, float(a), 0, 0, j)
           for j, ((u, v), a) in enumerate(zip(corners[ok].tolist(), angles.tolist()))]
    kps, desc = fe.orb.compute(og, kps)
    if desc is None or not len(kps):
        return None
    idx = np.flatnonzero(ok)[[kp.class_id for kp in kps]]
    if bgr is None:         # tracking's prepared grey frame only (the input is not read again): its grey
        bgr = cv2.cvtColor(og, cv2.COLOR_GRAY2BGR)
    color = fe.colors(bgr, corners[idx])
    return NewPoints(X[idx], desc, color, xn_c[idx], xn_o[idx], kf.segment)
