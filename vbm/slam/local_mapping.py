"""Local mapping at each keyframe: new points, guided search of the local map, local BA, culling.

ORB-SLAM's local-mapping thread (Mur-Artal et al. 2015, §VI): (A) insert the keyframe and
its observations, (B) cull recent points that are not re-observed, (C) triangulate new points
— here candidate KLT tracks whose parallax between their birth keyframe and this one is now
large enough, (D) local BA on the covisibility window through pycolmap, (E) cull keyframes
whose points are ≥ 90 % seen by three other keyframes.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from vbm.geometry.triangulation import checked_triangulation
from vbm.slam.frontend import Frontend
from vbm.slam.map import KeyFrame, Map
from vbm.slam.optimizer import BAProblem, BAResult, build_problem, bundle_adjust
from vbm.slam.tracking import Tracks, project

_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(1).astype(np.int32)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances between binary descriptors a, b [N,32] uint8."""
    return _POPCOUNT[np.bitwise_xor(a, b)].sum(-1)


def one_to_one(query: np.ndarray, train: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matches (query, train) with each train index kept once: a keypoint claimed twice goes to
    the closest descriptor (ties: the lower query index). Sorted by train index."""
    q, t = np.asarray(query, np.int64), np.asarray(train, np.int64)
    o = np.lexsort((q, np.asarray(dist, float), t))
    q, t = q[o], t[o]
    first = np.r_[True, t[1:] != t[:-1]] if len(t) else np.zeros(0, bool)
    return q[first], t[first]


def triangulate_candidates(m: Map, tracks: Tracks, kf: KeyFrame, xn_cur: np.ndarray, f: float,
                           cfg: dict[str, Any], refraction=None) -> int:
    """Turn candidate tracks with enough parallax into map points; drop inconsistent ones.

    With ``refraction`` (metric map, flat port) the triangulation is repeated on observations
    corrected at the first estimate, so points and their checks use exact flat-port residuals.
    """
    cand = np.flatnonzero(tracks.pid < 0)
    if not len(cand):
        return 0
    max_err = float(cfg["max_reproj_px"]) / f
    min_par = np.deg2rad(float(cfg["min_parallax_deg"]))
    drop = np.zeros(len(tracks), bool)
    n_new = 0
    for b in np.unique(tracks.birth_kf[cand]).tolist():
        idx = cand[tracks.birth_kf[cand] == b]
        if b == kf.id:
            continue
        if b not in m.keyframes:
            drop[idx] = True
            continue
        kb = m.keyframes[b]
        xb, xc = tracks.birth_xn[idx], xn_cur[idx]
        X, good, par = checked_triangulation(kb.T_cw, kf.T_cw, xb, xc, max_err, min_par)
        for _ in range(2 if refraction is not None else 0):
            xb = refraction.correct_keyframe(kb.T_cw, X, tracks.birth_xn[idx])
            xc = refraction.correct_keyframe(kf.T_cw, X, xn_cur[idx])
            X, good, par = checked_triangulation(kb.T_cw, kf.T_cw, xb, xc, max_err, min_par)
        # epipolar-inconsistent tracks (KLT drift) are dropped: both reprojections fit only when consistent
        finite = np.all(np.isfinite(X), 1)
        Xs = np.where(finite[:, None], X, 0)
        x1, z1 = project(kb.T_cw, Xs)
        x2, z2 = project(kf.T_cw, Xs)
        e = np.maximum(np.linalg.norm(x1 - xb, axis=1), np.linalg.norm(x2 - xc, axis=1))
        inconsistent = ~finite | ~(e < float(cfg["drop_reproj_factor"]) * max_err) | ((par >= min_par) & ~good)
        drop[idx[inconsistent & ~good]] = True
        if good.any():
            gi = idx[good]
            ids = m.add_points(X[good], tracks.birth_desc[gi], tracks.birth_rgb[gi], kf.segment)
            m.add_observations(kb, ids, tracks.birth_xn[gi])
            m.add_observations(kf, ids, xn_cur[gi])
            tracks.pid[gi] = ids
            # the birth keyframe's ORB keypoint now has a 3D point (for relocalisation)
            bk = tracks.birth_kp[gi]
            has = (bk >= 0) & (bk < len(kb.kp_pid))
            kb.kp_pid[bk[has]] = ids[has]
            n_new += len(ids)
    if drop.any():
        tracks.keep(~drop)
    return n_new


def match_projected(px_proj: np.ndarray, desc_proj: np.ndarray, kp_px: np.ndarray, kp_desc: np.ndarray,
                    radius: float, max_hamming: int, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Guided matching by projection: (point index, keypoint index) pairs, one-to-one.

    Each projected point takes the best keypoint within ``radius`` px if its Hamming distance
    is ≤ ``max_hamming`` and below ``ratio`` times the second best (ORB-SLAM §V-D).
    """
    if not len(px_proj) or not len(kp_px):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    tree = cKDTree(kp_px)
    k = min(8, len(kp_px))
    d, j = tree.query(px_proj, k=k, distance_upper_bound=radius)
    d = d.reshape(len(px_proj), k)
    j = j.reshape(len(px_proj), k)
    valid = np.isfinite(d)
    jj = np.where(valid, j, 0)
    hd = hamming(desc_proj[:, None, :], kp_desc[jj])
    hd = np.where(valid, hd, 10_000)
    order = np.argsort(hd, axis=1, kind="stable")
    best = np.take_along_axis(hd, order[:, :1], 1)[:, 0]
    second = np.take_along_axis(hd, order[:, 1:2], 1)[:, 0] if k > 1 else np.full(len(hd), 10_000)
    bj = np.take_along_axis(jj, order[:, :1], 1)[:, 0]
    ok = (best <= max_hamming) & (best < ratio * second)
    pi = np.flatnonzero(ok)
    if not len(pi):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return one_to_one(pi, bj[ok], best[ok])


def search_local_map(m: Map, tracks: Tracks, kf: KeyFrame, fe: Frontend, kp_px: np.ndarray,
                     kp_desc: np.ndarray, cfg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Find untracked points of the local map among this keyframe's ORB keypoints.

    Returns (keypoint indices, map point ids) that were matched and added as tracks.
    """
    window = [kf.id] + m.covisible(kf.id)[: int(cfg["window"])]
    pts = m.local_points(window)
    pts = np.setdiff1d(pts, tracks.pid[tracks.pid >= 0])
    if not len(pts) or not len(kp_px):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    xn, z = project(kf.T_cw, m.xyz[pts])
    front = z > 0
    pts, xn = pts[front], xn[front]
    px = fe.to_pixels(xn)
    inside = fe.in_image(px, 2.0)
    pts, px = pts[inside], px[inside]
    pi, kj = match_projected(px, m.desc[pts], kp_px, kp_desc, float(cfg["search_radius_px"]),
                             int(cfg["max_hamming"]), float(cfg["match_ratio"]))
    if not len(pi):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pids = pts[pi]
    xk = fe.normalize(kp_px[kj])
    m.add_observations(kf, pids, xk)
    tracks.append(kp_px[kj], pids, kf.id, xk, kp_desc[kj], m.color[pids])
    return kj, pids


def add_candidates(tracks: Tracks, kf: KeyFrame, fe: Frontend, bgr: np.ndarray, kp_px: np.ndarray,
                   kp_desc: np.ndarray, used: np.ndarray, cfg: dict[str, Any]) -> int:
    """New candidate tracks from keypoints away from existing tracks, up to the track budget."""
    budget = int(cfg["target_tracks"]) - len(tracks)
    if budget <= 0 or not len(kp_px):
        return 0
    free = ~used
    if len(tracks):
        d, _ = cKDTree(tracks.px).query(kp_px, k=1)
        free &= d > float(cfg["min_feature_distance_px"])
    idx = np.flatnonzero(free)[:budget]
    if not len(idx):
        return 0
    tracks.append(kp_px[idx], np.full(len(idx), -1), kf.id, fe.normalize(kp_px[idx]), kp_desc[idx],
                  fe.colors(bgr, kp_px[idx]), idx)
    return len(idx)


def local_bundle_adjustment(m: Map, kf: KeyFrame, fe: Frontend, cfg: dict[str, Any]) -> BAResult | None:
    """Local BA of the keyframe and its covisible window (pycolmap), fixing the rest."""
    window = [kf.id] + m.covisible(kf.id, int(cfg["min_covisible"]))[: int(cfg["window"])]
    cam = fe.camera
    return bundle_adjust(m, window, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                         huber_px=float(cfg["huber_px"]), max_iterations=int(cfg["ba_iterations"]),
                         outlier_px=float(cfg["ba_outlier_px"]), min_fixed=2, refraction=fe.refraction)


def local_ba_problem(m: Map, kf: KeyFrame, fe: Frontend, cfg: dict[str, Any]) -> BAProblem | None:
    """The local BA of ``local_bundle_adjustment`` as a problem to solve elsewhere."""
    window = [kf.id] + m.covisible(kf.id, int(cfg["min_covisible"]))[: int(cfg["window"])]
    cam = fe.camera
    return build_problem(m, window, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                         huber_px=float(cfg["huber_px"]), max_iterations=int(cfg["ba_iterations"]), min_fixed=2,
                         refraction=fe.refraction)


def cull_keyframes(m: Map, kf: KeyFrame, protected: set[int], cfg: dict[str, Any]
                   ) -> list[tuple[int, int, np.ndarray]]:
    """Remove covisible keyframes whose points are ≥ ``redundancy`` seen by ≥ 3 other keyframes.

    Returns (removed, parent, T_removed_parent) triples; the parent is the most covisible
    remaining keyframe, so frames tracked against a removed keyframe can be re-expressed
    through the relative pose (ORB-SLAM §VI-E, its spanning tree).

    A keyframe is kept, however redundant, when the keyframes before and after it in its map
    would share fewer than ``kf_cull_min_link`` × its points: "seen by ≥ 3 others" counts
    keyframes that are culled in turn, and along a survey line the cascade left neighbours
    73 frames apart sharing a strip of 135 points (20 % of a keyframe's), over which a flat
    seabed confounds their relative rotation with a translation (1080p survey at 960 px: a
    0.6° fold, 5.1 mm ATE against 0.5 mm without culling).
    """
    removed = []
    red = float(cfg["kf_redundancy"])
    min_link = float(cfg.get("kf_cull_min_link", 0.0))
    for k in m.covisible(kf.id)[: int(cfg["window"])]:
        if k in protected or k == kf.id or k not in m.keyframes:
            continue
        c = m.keyframes[k]
        p = c.pids[m.alive[c.pids]]
        if len(p) < int(cfg["kf_cull_min_points"]):
            continue
        nobs = np.fromiter((len(m.point_kfs[q]) for q in p.tolist()), np.int64, len(p))
        if np.mean(nobs - 1 >= int(cfg["kf_redundant_observers"])) >= red and \
                _link_after_removal(m, c) >= min_link * len(p):
            parents = [q for q in m.covisible(k) if q != k and q in m.keyframes]
            if not parents:
                continue
            T_k_parent = c.T_cw @ np.linalg.inv(m.keyframes[parents[0]].T_cw)
            m.remove_keyframe(k)
            # points left with a single view cannot be constrained any more
            left = np.fromiter((len(m.point_kfs[q]) for q in p.tolist()), np.int64, len(p))
            m.kill_points(p[left < 2])
            removed.append((k, parents[0], T_k_parent))
    return removed


def _link_after_removal(m: Map, c: KeyFrame) -> int:
    """Alive points shared by the keyframes just before and just after ``c`` in its map (by id: in time).

    Without a keyframe on one side, ``c`` is an end of the chain and removing it breaks no link
    (a large count is returned). The neighbours are found by walking the ids outward from ``c``
    (ids are consecutive; culling leaves short gaps), not by sorting every keyframe per candidate.
    """
    last = next(reversed(m.keyframes))   # the newest id (keyframes are only ever added with a new, larger id)

    def neighbour(step: int) -> KeyFrame | None:
        k = c.id + step
        while 0 <= k <= last:
            x = m.keyframes.get(k)
            if x is not None and x.segment == c.segment:
                return x
            k += step
        return None

    before, after = neighbour(-1), neighbour(1)
    if before is None or after is None:
        return np.iinfo(np.int64).max
    shared = np.intersect1d(before.pids, after.pids)
    return int(m.alive[shared].sum())
