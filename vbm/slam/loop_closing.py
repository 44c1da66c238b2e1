"""Loop closing and map merging: place recognition, Sim(3) from matched points, correction, fusion.

ORB-SLAM §VII, simplified: (A) candidates are keyframes that are not covisible with the new
one and score at least as high in the bag of words as its least similar covisible neighbour,
plus the keyframes nearest to it by tracked pose (a survey's neighbouring lines are revisits
seen from a side-step, which appearance alone rarely proposes); (B) ORB descriptors of the two
keyframes are matched where both carry map points, and a Sim(3) between the two sets of 3D
points is found by RANSAC over Umeyama fits (Horn's closed form in ORB-SLAM); when the
descriptor matches alone are too few, the loop side's local map is projected through that
Sim(3) into the new keyframe for more (ORB-SLAM's search by projection), the Sim(3) is refitted,
then checked by reprojection in both keyframes; (C) the correction is spread over the
keyframes between the loop ends along the Sim(3) geodesic (exp(w·log S)), which starts the
essential-graph optimisation (``pose_graph``: spanning tree, strong covisibility and every loop
edge so far, Sim(3) per keyframe) that moves every keyframe of the map; points follow their
first observer, matched points are fused, and the global bundle adjustment (pycolmap) that
follows does the rest. The same Sim(3) merges a newer map segment into an older one when the
places meet (``atlas``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import cv2
import numpy as np

from vbm.errors import DataError
from vbm.geometry.lie import sim3_exp, sim3_log
from vbm.geometry.triangulation import camera_centre
from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam.bow import Vocabulary
from vbm.slam.map import KeyFrame, Map
from vbm.slam.pose_graph import essential_graph, optimize_pose_graph
from vbm.slam.relocalizer import match_descriptors
from vbm.slam.tracking import project


@dataclass
class LoopCandidate:
    """A verified loop: S maps coordinates on the current side to the loop side (X_l = S X_c)."""

    kf_current: int
    kf_loop: int
    S: np.ndarray
    pairs: np.ndarray        # [M,2] (current-side point id, loop-side point id) inliers
    n_inliers: int


def detect_candidates(m: Map, voc: Vocabulary, kf: KeyFrame, cfg: dict[str, Any]) -> list[int]:
    """Keyframes that look like ``kf`` but are far from it in the covisibility graph."""
    v = voc.vectors.get(kf.id)
    if not v:
        return []
    neigh = set(m.covisible(kf.id)) | {kf.id}
    # keyframes close in time are never loops
    # (within one map segment: an older segment may be met again at any time)
    recent = {k for k, x in m.keyframes.items()
              if x.segment == kf.segment and abs(k - kf.id) <= int(cfg["min_keyframe_gap"])}
    min_score = min((voc.score(v, voc.vectors[k]) for k in neigh if k in voc.vectors and k != kf.id),
                    default=0.0)
    res = voc.query(v, int(cfg["candidates"]), exclude=neigh | recent)
    out = [k for k, s in res if s >= max(min_score, float(cfg["min_score"]))]
    near = nearby_keyframes(m, kf, neigh | recent | set(out), float(cfg["proximity_radius"]),
                            float(cfg["proximity_max_angle_deg"]), int(cfg["proximity_candidates"]))
    when = other_maps_near_in_time(m, kf, neigh | set(out) | set(near), float(cfg["time_window_s"]),
                                   int(cfg["time_candidates"]))
    return out + near + when


def other_maps_near_in_time(m: Map, kf: KeyFrame, exclude: set[int], window_s: float, n: int,
                            segment: int | None = None) -> list[int]:
    """Keyframes of other maps (or of map ``segment``) within ``window_s`` of ``kf`` in time, nearest first.

    A map started after a loss usually begins where the last one ended (the camera moved on a
    little while the view was bad), so the old map's last keyframes are worth a geometric check
    even when place recognition, in poor water, does not propose them.
    """
    if n <= 0:
        return []
    ids = [k for k, x in m.keyframes.items() if k not in exclude and
           (x.segment == segment if segment is not None else x.segment != kf.segment)]
    dt = np.array([abs(m.keyframes[k].timestamp - kf.timestamp) for k in ids])
    order = np.argsort(dt, kind="stable")
    return [ids[i] for i in order[:n].tolist() if dt[i] <= window_s]


def nearby_keyframes(m: Map, kf: KeyFrame, exclude: set[int], radius: float, max_angle_deg: float,
                     n: int) -> list[int]:
    """Keyframes of the same segment whose camera is within ``radius`` × the scene depth of ``kf``'s.

    Place recognition by appearance misses revisits seen from a side-step (a survey's adjacent
    lines); the tracked pose, whose drift is a small fraction of the distance travelled, still
    puts the camera near where it was. Candidates also look the same way (optical axes within
    ``max_angle_deg``); the nearest ``n`` are returned, to be verified geometrically like any other.
    """
    if n <= 0 or not len(kf.pids):
        return []
    ids = [k for k, x in m.keyframes.items() if x.segment == kf.segment and k not in exclude and k != kf.id]
    if not ids:
        return []
    _, z = project(kf.T_cw, m.xyz[kf.pids[m.alive[kf.pids]]])
    z = z[np.isfinite(z) & (z > 0)]
    if not len(z):
        return []
    depth = float(np.median(z))
    T = np.array([m.keyframes[k].T_cw for k in ids])
    axes = T[:, 2, :3]                                                 # optical axes in the world
    d = np.linalg.norm(camera_centre(T) - camera_centre(kf.T_cw), axis=1)
    cosang = axes @ kf.T_cw[2, :3]
    ok = (d < radius * depth) & (cosang > np.cos(np.deg2rad(max_angle_deg)))
    order = np.flatnonzero(ok)[np.argsort(d[ok], kind="stable")]
    return [ids[i] for i in order[:n].tolist()]


def _sim3_ransac(A: np.ndarray, B: np.ndarray, iters: int, thr: np.ndarray | float, rng: np.random.Generator,
                 errors: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None
                 ) -> tuple[np.ndarray | None, np.ndarray]:
    """Sim(3) with B ≈ s R A + t by RANSAC over 3-point Umeyama fits.

    A pair is an inlier of a hypothesis when its error is below ``thr`` (per pair, or one value):
    by default the 3D distance |s R A + t − B|; ``errors(R [K,3,3], t [K,3], s [K]) -> [K, n]``
    replaces it (the reprojection errors of ``_ReprojectionCheck``)."""
    n = len(A)
    best, best_in = None, np.zeros(n, bool)
    if n >= 3 and iters > 0:
        R, t, s = _minimal_sim3_batch(A, B, _distinct_triples(n, iters, rng))
        if len(s):
            # errors of every hypothesis on every pair, in one go: [K, n]
            e = np.linalg.norm(s[:, None, None] * np.einsum("kij,nj->kni", R, A) + t[:, None, :] - B[None], axis=2) \
                if errors is None else errors(R, t, s)
            inl = e < np.asarray(thr)[None] if np.ndim(thr) else e < thr
            k = int(np.argmax(inl.sum(1)))      # the first of the best, as a sequential loop would pick
            best, best_in = (R[k], t[k], s[k]), inl[k]
    if best is None or best_in.sum() < 3:
        return None, best_in
    S = _fit_sim3(A[best_in], B[best_in])
    if S is None:  # inliers on a line (or one point matched many times): no unique Sim(3), no loop
        return None, np.zeros(n, bool)
    return S, best_in


class _ReprojectionCheck:
    """Inliers of a Sim(3) between two keyframes by reprojection, as ORB-SLAM's Sim3Solver does:
    the current side's point mapped by S and seen from the loop keyframe must land on its
    observation there, and the loop side's point mapped by S⁻¹ on its observation in the current
    keyframe (normalised image coordinates ``oc``, ``ol``).

    A 3D distance between the two maps' copies of a point would have to allow for their depth
    errors — at a low frame rate a new map's first points come from one baseline of a few
    tenths of the depth, several times less precise in depth than across the image — while the
    reprojection error is what both maps' bundle adjustments hold small."""

    def __init__(self, Xc: np.ndarray, Xl: np.ndarray, oc: np.ndarray, ol: np.ndarray,
                 T_c: np.ndarray, T_l: np.ndarray):
        self.Xc, self.Xl, self.oc, self.ol, self.T_c, self.T_l = Xc, Xl, oc, ol, T_c, T_l

    @staticmethod
    def _err(P: np.ndarray, o: np.ndarray) -> np.ndarray:
        z = P[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(P[..., :2] / z[..., None] - o, axis=-1)
        return np.where(z > 1e-9, e, np.inf)

    def __call__(self, R: np.ndarray, t: np.ndarray, s: np.ndarray) -> np.ndarray:
        """[K, n] larger of the two reprojection errors per hypothesis (R [K,3,3], t [K,3], s [K]) and pair."""
        Rl, tl, Rc, tc = self.T_l[:3, :3], self.T_l[:3, 3], self.T_c[:3, :3], self.T_c[:3, 3]
        Y = s[:, None, None] * np.einsum("kij,nj->kni", R, self.Xc) + t[:, None, :]      # in the loop map
        el = self._err(Y @ Rl.T + tl, self.ol)
        Z = np.einsum("kji,knj->kni", R, self.Xl[None] - t[:, None, :]) / s[:, None, None]   # in the current map
        ec = self._err(Z @ Rc.T + tc, self.oc)
        return np.maximum(el, ec)

    def of(self, S: np.ndarray) -> np.ndarray:
        """[n] errors of one similarity S (4×4)."""
        sc = float(np.cbrt(np.linalg.det(S[:3, :3])))
        return self(S[None, :3, :3] / sc, S[None, :3, 3], np.array([sc]))[0]

    def subset(self, sel: np.ndarray) -> "_ReprojectionCheck":
        return _ReprojectionCheck(self.Xc[sel], self.Xl[sel], self.oc[sel], self.ol[sel], self.T_c, self.T_l)


def _fit_sim3(A: np.ndarray, B: np.ndarray) -> np.ndarray | None:
    """The 4×4 similarity S with B ≈ S·A (Umeyama), or None when the points admit no unique one."""
    try:
        R, t, s = umeyama_alignment(A, B, with_scale=True)
    except DataError:
        return None
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = t
    return S


def _sim3_errors(S: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distances |S·A − B| per point pair."""
    return np.linalg.norm(A @ S[:3, :3].T + S[:3, 3] - B, axis=1)


def _pair_thresholds(cand: KeyFrame, Xl: np.ndarray, f: float, cfg: dict[str, Any]) -> np.ndarray:
    """3D inlier distance per pair, proportional to depth: ~ the ``sim3_px`` reprojection tolerance there."""
    _, zl = project(cand.T_cw, Xl)
    return np.maximum(zl, 1e-6) * float(cfg["sim3_px"]) / f


def _mapped_keypoints(m: Map, kf: KeyFrame) -> np.ndarray:
    """Indices of the keyframe's ORB keypoints that show an alive map point."""
    return np.flatnonzero((kf.kp_pid >= 0) & m.alive[np.maximum(kf.kp_pid, 0)])


def _distinct_triples(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """k random index triples [k,3] of three different indices below n."""
    out = np.zeros((0, 3), np.int64)
    while len(out) < k:
        c = rng.integers(0, n, (2 * k, 3))
        c = c[(c[:, 0] != c[:, 1]) & (c[:, 0] != c[:, 2]) & (c[:, 1] != c[:, 2])]
        out = np.concatenate([out, c])
    return out[:k]


def _minimal_sim3_batch(A: np.ndarray, B: np.ndarray, idx: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Umeyama's closed form (PAMI 1991, Eqs. 40–42) for many 3-point samples at once.

    Returns R [K,3,3], t [K,3], s [K] of the non-degenerate samples (three points not on a line).
    """
    a, b = A[idx], B[idx]                                   # [K,3,3]: sample, point, xyz
    ma, mb = a.mean(1), b.mean(1)
    ac, bc = a - ma[:, None], b - mb[:, None]
    var_a = (ac ** 2).sum((1, 2)) / 3.0
    cov = np.einsum("kpi,kpj->kij", bc, ac) / 3.0
    U, D, Vt = np.linalg.svd(cov)
    ok = (var_a > 1e-12) & (D[:, 1] > 1e-9 * np.maximum(D[:, 0], 1e-300))
    sign = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    Sd = np.ones((len(idx), 3))
    Sd[:, 2] = sign
    R = np.einsum("kij,kj,kjl->kil", U, Sd, Vt)
    s = (D * Sd).sum(1) / np.where(ok, var_a, 1.0)
    t = mb - s[:, None] * np.einsum("kij,kj->ki", R, ma)
    return R[ok], t[ok], s[ok]


def verify(m: Map, kf: KeyFrame, cand: KeyFrame, f: float, cfg: dict[str, Any], seed: int = 0,
           why: dict[str, int] | None = None) -> LoopCandidate | None:
    """Geometric check of a loop candidate: matched points, Sim(3) RANSAC, reprojection.

    ``cfg["sim3_check"]``: ``reprojection`` (ORB-SLAM's Sim3Solver: a pair supports a Sim(3)
    when each side's point, mapped into the other keyframe, lands within ``sim3_px`` of its
    observation there) or ``3d`` (the distance between the two copies of a point within
    ``sim3_px`` at its depth). ``why`` (optional) counts the refusals by the step that refused
    (for run.json)."""
    def refuse(reason: str) -> None:
        if why is not None:
            why[reason] = why.get(reason, 0) + 1

    n0 = int(cfg["min_initial_inliers"])   # enough to start; the Sim(3) must reach min_inliers in the end
    a, b = _mapped_keypoints(m, kf), _mapped_keypoints(m, cand)
    if len(a) < n0 or len(b) < n0:
        return refuse("few mapped keypoints")
    qi, ti = match_descriptors(kf.desc[a], cand.desc[b], float(cfg["match_ratio"]), int(cfg["max_hamming"]))
    if len(qi) < n0:
        return refuse("few descriptor matches")
    pc = kf.kp_pid[a[qi]]
    pl = cand.kp_pid[b[ti]]
    keep = pc != pl
    pc, pl = pc[keep], pl[keep]
    if len(pc) < n0:
        return refuse("few descriptor matches")
    Xc, Xl = m.xyz[pc], m.xyz[pl]
    reproj = str(cfg.get("sim3_check", "3d")) == "reprojection"
    rng = np.random.default_rng(seed)
    if reproj:
        chk = _ReprojectionCheck(Xc, Xl, kf.kp_xn[a[qi][keep]], cand.kp_xn[b[ti][keep]], kf.T_cw, cand.T_cw)
        thr: np.ndarray | float = float(cfg["sim3_px"]) / f
        S, inl = _sim3_ransac(Xc, Xl, int(cfg["ransac_iterations"]), thr, rng, errors=chk)
        if S is not None:
            S, inl = _refit_reprojection(S, Xc, Xl, chk, thr)
    else:
        chk = None
        thr = _pair_thresholds(cand, Xl, f, cfg)
        S, inl = _sim3_ransac(Xc, Xl, int(cfg["ransac_iterations"]), thr, rng)
    if S is None or inl.sum() < n0:
        return refuse("few Sim(3) inliers")
    if inl.sum() < int(cfg["min_inliers"]):
        # too few descriptor matches between the two keyframes alone: with the Sim(3) in hand,
        # look for more among the loop side's local map by projection (ORB-SLAM §VII-B), refit
        pc, pl, Xc, Xl, thr, inl, S, chk = _grow_by_projection(m, kf, cand, S, pc[inl], pl[inl], f, cfg,
                                                               chk.subset(inl) if chk is not None else None)
        if S is None or inl.sum() < int(cfg["min_inliers"]):
            return refuse("few inliers after the projection search")
    if chk is not None:
        ok = chk.subset(inl).of(S) * f < 2 * float(cfg["sim3_px"])
    else:
        # reprojection check in the loop keyframe of the corrected current-side points
        Xs = Xc[inl] @ S[:3, :3].T + S[:3, 3]
        x, z = project(cand.T_cw, Xs)
        x0, _ = project(cand.T_cw, Xl[inl])
        ok = (z > 0) & (np.linalg.norm(x - x0, axis=1) * f < 2 * float(cfg["sim3_px"]))
    if ok.sum() < int(cfg["min_inliers"]):
        return refuse("reprojection check")
    pairs = np.column_stack([pc[inl][ok], pl[inl][ok]])
    return LoopCandidate(kf.id, cand.id, S, pairs, int(ok.sum()))


def _refit_reprojection(S: np.ndarray, Xc: np.ndarray, Xl: np.ndarray, chk: "_ReprojectionCheck", thr: float,
                        rounds: int = 3) -> tuple[np.ndarray | None, np.ndarray]:
    """Refit S (Umeyama) on the pairs it explains by reprojection and select again, a few rounds."""
    inl = chk.of(S) < thr
    for _ in range(rounds):
        if inl.sum() < 3:
            return None, inl
        S2 = _fit_sim3(Xc[inl], Xl[inl])
        if S2 is None:
            return None, np.zeros(len(Xc), bool)
        inl2 = chk.of(S2) < thr
        if inl2.sum() < inl.sum():      # the 3D fit weighs depth errors the reprojection test forgives
            break
        S, inl = S2, inl2
    return S, inl


def _grow_by_projection(m: Map, kf: KeyFrame, cand: KeyFrame, S: np.ndarray, pc0: np.ndarray, pl0: np.ndarray,
                        f: float, cfg: dict[str, Any], chk0: "_ReprojectionCheck | None" = None):
    """More (current, loop) point pairs for a tentative loop S: the loop side's local map projected
    into ``kf`` through S⁻¹ and matched to its keypoints; then S refitted on all pairs it explains.

    With ``chk0`` (the reprojection check of the pairs so far) the new pairs are checked by
    reprojection too: in ``kf`` against the matched keypoint, in ``cand`` against the loop-side
    point's own projection (it may not be observed there)."""
    from vbm.slam.local_mapping import match_projected

    win = [cand.id] + m.covisible(cand.id)[: int(cfg["projection_window"])]
    pl_all = m.local_points(win)
    Si = np.linalg.inv(S)
    Xc_est = m.xyz[pl_all] @ Si[:3, :3].T + Si[:3, 3]
    xn, z = project(kf.T_cw, Xc_est)
    front = (z > 0) & np.all(np.isfinite(xn), 1)
    kp = _mapped_keypoints(m, kf)
    pi, kj = match_projected(xn[front] * f, m.desc[pl_all[front]], kf.kp_xn[kp] * f, kf.desc[kp],
                             float(cfg["projection_radius_px"]), int(cfg["max_hamming"]),
                             float(cfg["projection_ratio"]))
    pc = np.concatenate([pc0, kf.kp_pid[kp[kj]]])
    pl = np.concatenate([pl0, pl_all[front][pi]])
    if chk0 is not None:
        ol_new = project(cand.T_cw, m.xyz[pl_all[front][pi]])[0]
        oc = np.concatenate([chk0.oc, kf.kp_xn[kp[kj]]])
        ol = np.concatenate([chk0.ol, ol_new])
        pairs, first = np.unique(np.column_stack([pc, pl]), axis=0, return_index=True)
        oc, ol = oc[first], ol[first]
    else:
        pairs = np.unique(np.column_stack([pc, pl]), axis=0)
    dif = pairs[:, 0] != pairs[:, 1]
    pairs = pairs[dif]
    pc, pl = pairs[:, 0], pairs[:, 1]
    Xc, Xl = m.xyz[pc], m.xyz[pl]
    chk = None
    if chk0 is not None:
        chk = _ReprojectionCheck(Xc, Xl, oc[dif], ol[dif], kf.T_cw, cand.T_cw)
        thr: np.ndarray | float = float(cfg["sim3_px"]) / f
        S, inl = _refit_reprojection(S, Xc, Xl, chk, thr)
        if S is None:
            return pc, pl, Xc, Xl, thr, inl, None, chk
        e = chk.of(S)
    else:
        thr = _pair_thresholds(cand, Xl, f, cfg)
        for _ in range(3):   # refit on the pairs S explains, then re-select (a small IRLS)
            inl = _sim3_errors(S, Xc, Xl) < thr
            S = _fit_sim3(Xc[inl], Xl[inl]) if inl.sum() >= 3 else None
            if S is None:
                return pc, pl, Xc, Xl, thr, inl, None, chk
        e = _sim3_errors(S, Xc, Xl)
    inl = e < thr
    # one partner per point: the pair S explains best wins
    order = np.argsort(np.where(inl, e, np.inf), kind="stable")
    first_c = np.zeros(len(pc), bool)
    first_l = np.zeros(len(pc), bool)
    first_c[order[np.unique(pc[order], return_index=True)[1]]] = True
    first_l[order[np.unique(pl[order], return_index=True)[1]]] = True
    return pc, pl, Xc, Xl, thr, inl & first_c & first_l, S, chk


def apply_sim3_to_keyframe(kf: KeyFrame, S: np.ndarray) -> float:
    """Move a keyframe by the world similarity S (X' = s R X + t); returns s.

    Camera coordinates scale by s with the world, so R_cw' = R_cw Rᵀ, t_cw' = s t_cw − R_cw' t.
    """
    sR = S[:3, :3]
    s = float(np.cbrt(np.linalg.det(sR)))
    R = sR / s
    Rn = kf.T_cw[:3, :3] @ R.T
    tn = s * kf.T_cw[:3, 3] - Rn @ S[:3, 3]
    kf.T_cw = np.eye(4)
    kf.T_cw[:3, :3] = Rn
    kf.T_cw[:3, 3] = tn
    return s


def correct_loop(m: Map, loop: LoopCandidate, side: list[int], first: int, scales: dict[int, float],
                 loop_edges: set[tuple[int, int]] | None = None, cfg: dict[str, Any] | None = None) -> int:
    """Correct a verified loop in its map; returns the number of fused points.

    ``side`` are the keyframes after the loop end ``first`` up to the current one (in order).
    Keyframe j of ``side`` first gets exp(w_j log S), w_j rising linearly from 0 after ``first``
    to 1 at the current keyframe. With ``cfg["pose_graph"]["enabled"]`` that is only the start
    of the essential-graph optimisation over every keyframe of the map, holding ``first`` and
    the map's first keyframe (``cfg["fixed"]``) and the earlier ``loop_edges`` (the new one is
    added). Points move with their first observer; matched pairs are then fused (the current
    side's observations move to the loop side's point). ``scales`` accumulates each keyframe's
    applied scale.
    """
    xi = sim3_log(loop.S)
    n = len(side)
    S_of = {k: sim3_exp((i + 1) / n * xi) for i, k in enumerate(side)}
    pg = (cfg or {}).get("pose_graph", {})
    if pg.get("enabled", False):
        S_of = _pose_graph_correction(m, loop, S_of, first, loop_edges if loop_edges is not None else set(),
                                      pg, cfg.get("fixed", []))
        move_points_with_first_observer(m, S_of)
    else:
        move_points(m, S_of)
    for k in S_of:
        s = apply_sim3_to_keyframe(m.keyframes[k], S_of[k])
        scales[k] = scales.get(k, 1.0) * s
    if loop_edges is not None:
        loop_edges.add((loop.kf_current, loop.kf_loop))
    return fuse_points(m, loop.pairs)


def _pose_graph_correction(m: Map, loop: LoopCandidate, S_start: dict[int, np.ndarray], first: int,
                           loop_edges: set[tuple[int, int]], pg: dict[str, Any], fixed: list[int]
                           ) -> dict[int, np.ndarray]:
    """World corrections X' = W_k X for every keyframe of the loop's map, from the essential graph.

    Edges keep the relative similarities of the poses before the correction; the new loop's
    edges (the current keyframe and its covisible ones to the loop keyframe and its covisible
    ones, ORB-SLAM's loop connections) take the corrected ones. The start is the geodesic spread
    ``S_start``; the loop keyframe and ``fixed`` keyframes hold still.
    """
    seg = m.keyframes[loop.kf_current].segment
    kfs = sorted(k for k, x in m.keyframes.items() if x.segment == seg)
    index = {k: i for i, k in enumerate(kfs)}
    T = np.array([m.keyframes[k].T_cw for k in kfs])
    S0 = np.array([T[index[k]] @ np.linalg.inv(S_start[k]) if k in S_start else T[index[k]] for k in kfs])
    edges = essential_graph(kfs, m.covis, int(pg["min_shared"]), loop_edges)
    meas = T[edges[:, 0]] @ np.linalg.inv(T[edges[:, 1]])
    w = int(pg["loop_window"])
    cur = [loop.kf_current] + [k for k in m.covisible(loop.kf_current)[:w] if k in S_start]
    old = [loop.kf_loop] + [k for k in m.covisible(loop.kf_loop)[:w] if k in index and k not in S_start]
    Si = np.linalg.inv(loop.S)
    new_e = np.array([(index[a], index[b]) for a in cur for b in old if a != b], np.int64).reshape(-1, 2)
    new_m = np.array([T[a] @ Si @ np.linalg.inv(T[b]) for a, b in new_e.tolist()]).reshape(-1, 4, 4)
    fix = np.zeros(len(kfs), bool)
    for k in [first, loop.kf_loop, *fixed]:
        if k in index:
            fix[index[k]] = True
    r = optimize_pose_graph(S0, np.concatenate([edges, new_e]), np.concatenate([meas, new_m]), fix,
                            int(pg["iterations"]))
    # X_new = S_k⁻¹ x_cam = S_k⁻¹ T_k X_old
    return {k: np.linalg.inv(r.S[index[k]]) @ T[index[k]] for k in kfs}


def move_points(m: Map, S_of: dict[int, np.ndarray]) -> int:
    """Move points seen only by corrected keyframes with their earliest observer's similarity.

    Points also seen by a keyframe outside ``S_of`` are anchored there and stay.
    """
    moved = set()
    for k in S_of:
        for p in m.keyframes[k].pids.tolist():
            if p in moved or not m.alive[p]:
                continue
            obs = [q for q in m.point_kfs[p] if q in m.keyframes]
            if not obs or any(q not in S_of for q in obs):
                continue
            S = S_of[min(obs)]
            m.xyz[p] = S[:3, :3] @ m.xyz[p] + S[:3, 3]
            moved.add(p)
    return len(moved)


def move_points_with_first_observer(m: Map, S_of: dict[int, np.ndarray]) -> int:
    """Move every alive point seen by a keyframe of ``S_of`` with its first observer's similarity."""
    ref = np.full(m.n_points, -1, np.int64)
    for k in sorted(S_of):
        p = m.keyframes[k].pids
        p = p[(ref[p] < 0) & m.alive[p]]
        ref[p] = k
    pts = np.flatnonzero(ref >= 0)
    order = pts[np.argsort(ref[pts], kind="stable")]
    ks, starts = np.unique(ref[order], return_index=True)
    for k, group in zip(ks.tolist(), np.split(order, starts[1:])):
        S = S_of[k]
        m.xyz[group] = m.xyz[group] @ S[:3, :3].T + S[:3, 3]
    return len(pts)


def fuse_points(m: Map, pairs: np.ndarray, fused: list[int] | None = None) -> int:
    """Replace each current-side point by its loop-side twin in every keyframe that sees it.

    The pairs (current, loop) are taken in order, each as if alone: a pair whose points are one,
    or either of them dead by then (fused by an earlier pair), is skipped; in each keyframe that
    observes the current point, its observations go (all of them) and, unless the keyframe sees
    the twin already, the twin is observed at the first one's position (appended), its keypoints
    relabelled; then the current point dies. ``fused``: the indices of the pairs that were fused
    are appended to it.

    The keyframes' arrays are edited once per call, not once per pair and keyframe (``_KeyframeEdit``:
    the same arrays, in the same order, as editing them pair by pair): the refinement fuses ~3,000
    pairs on a 300-frame survey, each touching ~4 keyframes with ~6 passes over their ~1,500
    observations (1080p survey: 0.32 s CPU).
    """
    n = 0
    edits: dict[int, _KeyframeEdit] = {}
    covis, point_kfs = m.covis, m.point_kfs
    for j, (pc, pl) in enumerate(np.asarray(pairs, np.int64).reshape(-1, 2).tolist()):
        if pc == pl or not (m.alive[pc] and m.alive[pl]):
            continue
        for k in list(point_kfs[pc]):
            kf = m.keyframes.get(k)
            if kf is None:
                continue
            e = edits.get(k)
            if e is None:
                e = edits[k] = _KeyframeEdit(kf)
            xn = e.first_xn(pc)
            if xn is None:                      # listed, but not among its observations
                continue
            # Map.remove_observation(kf, [pc])
            e.remove(pc)
            cv, lst = covis[k], point_kfs[pc]
            if k in lst:
                lst.remove(k)
                for k2 in lst:
                    cv[k2] -= 1
                    covis[k2][k] -= 1
            # Map.add_observations(kf, [pl], xn)
            lpl = point_kfs[pl]
            if k not in lpl:
                e.append(pl, xn)
                for k2 in lpl:
                    cv[k2] += 1
                    covis[k2][k] += 1
                lpl.append(k)
            e.relabel(pc, pl)
        m.alive[pc] = False
        n += 1
        if fused is not None:
            fused.append(j)
    for e in edits.values():
        e.apply()
    return n


class _KeyframeEdit:
    """A keyframe's observations and keypoint labels edited in place of its arrays (``fuse_points``).

    Each observation is a token: its row for the keyframe's observations, ``n0 + i`` for the i-th
    appended one; ``apply`` writes back the tokens still there in token order (the rows kept in
    order, then the appended ones), as cutting rows out and appending them one at a time would.
    Keypoint relabellings (every keypoint labelled a → b) are composed and applied once.
    """

    def __init__(self, kf: KeyFrame):
        self.kf = kf
        self.n0 = len(kf.pids)
        # a point's rows among the keyframe's observations: looked up in them sorted (stable: in row
        # order), not indexed into a dict of all ~1,500 (most are never asked for)
        self._order = np.argsort(kf.pids, kind="stable")
        self._sorted = kf.pids[self._order]
        self._gone: set[int] = set()                 # points whose rows were removed
        self.removed: list[int] = []
        self.new: dict[int, tuple[int, np.ndarray]] = {}   # token -> (point id, xn [1,2])
        self.new_of: dict[int, list[int]] = {}      # point id -> its appended tokens, in order
        self.origins: dict[int, list[int]] = {}     # current label -> the original labels it stands for
        self._next = self.n0                          # the next appended observation's token

    def _rows(self, p: int) -> np.ndarray:
        if p in self._gone:
            return self._order[:0]
        return self._order[np.searchsorted(self._sorted, p, "left"): np.searchsorted(self._sorted, p, "right")]

    def first_xn(self, p: int) -> np.ndarray | None:
        """The position [1,2] of ``p``'s first observation (None: it has none)."""
        rows = self._rows(p)
        if len(rows):
            r = int(rows[0])
            return self.kf.xn[r: r + 1]
        t = self.new_of.get(p)
        return self.new[t[0]][1] if t else None

    def remove(self, p: int) -> None:
        self.removed.extend(self._rows(p).tolist())
        self._gone.add(p)
        for t in self.new_of.pop(p, ()):
            del self.new[t]

    def append(self, p: int, xn: np.ndarray) -> None:
        t = self._next
        self._next += 1
        self.new[t] = (p, np.asarray(xn, float).reshape(1, 2))
        self.new_of.setdefault(p, []).append(t)

    def relabel(self, a: int, b: int) -> None:
        got = self.origins.pop(a, [a])
        self.origins.setdefault(b, [b]).extend(got)

    def apply(self) -> None:
        kf = self.kf
        if self.removed or self.new:
            keep = np.ones(self.n0, bool)
            keep[self.removed] = False
            pids, xn = kf.pids[keep], kf.xn[keep]
            if self.new:
                pids = np.concatenate([pids, np.array([p for p, _ in self.new.values()], np.int64)])
                xn = np.concatenate([xn, np.concatenate([x for _, x in self.new.values()])])
            kf.pids, kf.xn = pids, xn
        src = [(o, cur) for cur, os_ in self.origins.items() for o in os_ if o != cur]
        if src and len(kf.kp_pid):
            frm = np.array([o for o, _ in src], np.int64)
            to = np.array([c for _, c in src], np.int64)
            order = np.argsort(frm)
            frm, to = frm[order], to[order]
            j = np.minimum(np.searchsorted(frm, kf.kp_pid), len(frm) - 1)
            hit = frm[j] == kf.kp_pid
            kf.kp_pid[hit] = to[j[hit]]


@dataclass
class PnPMerge:
    """Keyframe ``kf_current`` of one map located in another map around ``kf_loop`` by 2D–3D
    matches (``locate_keyframe``), with the two maps' scale from the depths both give it.

    ``S`` maps the current map's coordinates to the loop map's (X_l = S X_c); ``T_cw`` is the
    keyframe's pose in the loop map; its keypoints ``kp`` show the loop map's points ``pids``
    (PnP inliers); ``pairs`` (current-map point, loop-map point) are those of them whose keypoint
    also shows a point of its own map (fused by the merge)."""

    kf_current: int
    kf_loop: int
    S: np.ndarray
    T_cw: np.ndarray
    kp: np.ndarray
    pids: np.ndarray
    pairs: np.ndarray
    n_inliers: int
    scale_pairs: int
    log_scale_spread: float
    scale_error: float


def locate_keyframe(m: Map, kf: KeyFrame, cand: KeyFrame, f: float, cfg: dict[str, Any],
                    track_cfg: dict[str, Any], scale_cfg: dict[str, Any], window: int,
                    why: dict[str, int] | None = None) -> PnPMerge | None:
    """Locate keyframe ``kf`` (of a map other than ``cand``'s) in ``cand``'s map by PnP, and the
    Sim(3) between the two maps from that pose and the scale its two depth maps agree on.

    The 3D–3D check (``verify``) needs keypoints of both keyframes that each show a point of its
    own map. At low frame rates a keyframe's points come from one or two neighbours of little
    overlap (1 fps survey: 5-30 % of its ~2,000 keypoints mapped), so two overlapping keyframes
    of different maps rarely share more than a few such keypoints (a lane seen again at 60-70 %
    overlap: 15-57 descriptor matches, nearly all wrong, while all their keypoints give 250-430).
    Here every keypoint of ``kf`` is matched to the points ``cand`` shows (ratio test), the pose
    found by PnP-RANSAC (``cfg["pnp_min_inliers"]``), then grown by projecting ``cand``'s local
    map (``projection_window`` covisible keyframes) into ``kf`` and refitted (ORB-SLAM's
    relocalisation). The scale is the median log ratio of the two maps' depths at the same image
    places of ``kf`` (``vbm.slam.map_scale.depth_log_ratios``, ``scale_cfg`` = the shared-frame
    merge's ``relocalization.bridge``: ``radius_px``, ``min_pairs``, ``max_spread``,
    ``max_scale_error``), as a merge by a shared frame takes it: the located keyframe is a frame
    both maps pose. ``why`` counts the refusals by step (run.json's merge_checks)."""
    from vbm.slam.local_mapping import match_projected
    from vbm.slam.map_scale import depth_log_ratios, log_ratio_stats
    from vbm.slam.tracking import estimate_pose
    from vbm.slam.wide_baseline import local_window

    def refuse(reason: str) -> None:
        if why is not None:
            why[reason] = why.get(reason, 0) + 1

    n_min = int(cfg["pnp_min_inliers"])
    b = _mapped_keypoints(m, cand)
    if len(b) < n_min or not len(kf.desc):
        return refuse("PnP: few mapped keypoints")
    qi, ti = match_descriptors(kf.desc, cand.desc[b], float(cfg["match_ratio"]), int(cfg["max_hamming"]))
    if len(qi) < n_min:
        return refuse("PnP: few descriptor matches")
    pids = cand.kp_pid[b[ti]]
    first = np.unique(pids, return_index=True)[1]      # one keypoint per point (a point shown twice)
    qi, pids = qi[np.sort(first)], pids[np.sort(first)]
    if len(qi) < n_min:
        return refuse("PnP: few descriptor matches")
    tc = {**track_cfg, "min_inliers": n_min, "ransac_iterations": int(cfg["ransac_iterations"])}
    try:
        est = estimate_pose(m.xyz[pids], kf.kp_xn[qi].astype(np.float64), None, f, tc)
    except cv2.error:        # SQPnP refuses degenerate point sets (nearly all on one point)
        return refuse("PnP: few inliers")
    if not est.ok:
        return refuse("PnP: few inliers")
    kp_idx, pl = qi[est.inliers], pids[est.inliers]
    seg_l = cand.segment
    win = [cand.id] + [k for k in m.covisible(cand.id) if m.keyframes[k].segment == seg_l][: int(cfg["projection_window"])]
    lp = np.setdiff1d(m.local_points(win), pl)
    lp = lp[m.segment[lp] == seg_l]
    if len(lp):
        xn, z = project(est.T_cw, m.xyz[lp])
        front = (z > 0) & np.all(np.isfinite(xn), 1)
        free = np.ones(len(kf.kp_xn), bool)
        free[kp_idx] = False
        fidx = np.flatnonzero(free)
        pi, kj = match_projected(xn[front] * f, m.desc[lp[front]], kf.kp_xn[fidx].astype(np.float64) * f,
                                 kf.desc[fidx], float(cfg["projection_radius_px"]), int(cfg["max_hamming"]),
                                 float(cfg["projection_ratio"]))
        if len(pi):
            kp_all = np.r_[kp_idx, fidx[kj]]
            pl_all = np.r_[pl, lp[front][pi]]
            est2 = estimate_pose(m.xyz[pl_all], kf.kp_xn[kp_all].astype(np.float64), est.T_cw, f, tc)
            if est2.ok and est2.n_inliers >= est.n_inliers:
                est, kp_idx, pl = est2, kp_all[est2.inliers], pl_all[est2.inliers]
    if len(pl) < int(cfg["pnp_min_inliers_grown"]):
        return refuse("PnP: few inliers after the projection search")
    # the scale: both maps' depths at the same places of kf's image
    T_old, T_new = est.T_cw, kf.T_cw
    ww = int(window)
    lo = m.local_points(local_window(m, cand.id, ww))
    lo = lo[m.alive[lo] & (m.segment[lo] == seg_l)]
    ln = m.local_points(local_window(m, kf.id, ww))
    ln = ln[m.alive[ln] & (m.segment[ln] == kf.segment)]
    lr = depth_log_ratios(T_old, m.xyz[lo], T_new, m.xyz[ln], float(scale_cfg["radius_px"]) / f)
    med, spread, se = log_ratio_stats(lr)
    if len(lr) < int(scale_cfg["min_pairs"]):
        return refuse("PnP: few depth-ratio pairs")
    if not spread <= float(scale_cfg["max_spread"]) or not se <= float(scale_cfg["max_scale_error"]):
        return refuse("PnP: scale spread")
    s = float(np.exp(med))
    S = np.linalg.inv(T_old) @ np.diag([s, s, s, 1.0]) @ T_new     # X_old = S X_new
    own = kf.kp_pid[kp_idx]
    has = (own >= 0) & m.alive[np.maximum(own, 0)] & (m.segment[np.maximum(own, 0)] == kf.segment)
    pairs = np.unique(np.column_stack([own[has], pl[has]]), axis=0).reshape(-1, 2)
    if len(pairs):   # one partner per point
        pairs = pairs[np.unique(pairs[:, 0], return_index=True)[1]]
        pairs = pairs[np.unique(pairs[:, 1], return_index=True)[1]]
    return PnPMerge(kf.id, cand.id, S, T_old, kp_idx, pl, pairs, int(len(pl)), int(len(lr)),
                    float(spread), float(se))
