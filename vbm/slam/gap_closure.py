"""Close a gap of the main map: the small maps between two of its frames placed by both ends.

At a low frame rate a lawn-mower survey's turn breaks tracking into a run of small maps of 3-7
frames (the 1 fps survey: frames 2100-2280 in three maps, 3210-3315 in two). Consecutive frames
overlap (~40 %), so each small map's own motion is good up to its scale and the step between two
maps has a two-view relative pose, but three consecutive frames share no point at a turn: no
point carries the scale across a joint, and the turn looks at seabed no other line mapped (its
frames see 4-56 of the main map's points at their true poses). What does constrain the run is
that the main map holds the frame just before it (A) and just after it (B): the chain of
rotations from A must arrive at B's rotation, and the chain of steps, each along its measured
direction, must arrive at B's position. That is a pose graph over the gap with relative-pose
edges whose lengths are unknown (one scale per small map, one length per joint), closed at both
ends: ORB-SLAM's essential-graph loop correction applied to a chain whose scales are free.

``solve_chain`` spreads the rotation closure at B over the steps and finds the camera centres
and the unknown lengths by linear least squares, both ends fixed, the steps' measured directions
and the main map's speed around the gap (a survey's steady speed) as priors. The run is joined
only when it is checked on both ends: the rotation chain closes within ``max_rotation_deg_per_step``
x its steps, the free run at the prior speed misses B by at most ``max_miss`` x the gap's length,
no length moves by more than ``max_speed_change`` (relative) from its prior, no step bends by more
than ``max_bend_deg`` from its measured direction, and no two consecutive steps change course by
more than ``max_turn_deg`` as seen from their cameras (a flipped two-view direction, which free
lengths could absorb, points behind the camera; at a hairpin the heading turns with the course). Each
small map then moves into the main map by its Sim(3): its scale, the chain's rotation and position
at its first frame; its first keyframe is a gauge of the global BA (no points join the parts).

A run may also hold frames no map posed (``unposed_frames``: the 1 fps survey seed 1's turn, 23 frames
where tracking's initialiser failed on every pair and RootSIFT fits them all): their steps are SIFT
two-view joints whose lengths only the speed prior measures (``unposed_speed_sigma``, tighter: free,
they absorbed the closure), and each frame takes the closed chain's pose, held to A's keyframe.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.geometry.lie import pose_inverse
from vbm.geometry.triangulation import camera_centre
from vbm.slam.relocalizer import match_descriptors
from vbm.slam.two_view import essential_two_view


def _angle_deg(R: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


@dataclass
class Step:
    """One step of the chain, from record k to record k+1: the relative pose (camera k -> camera
    k+1, X_{k+1} = R X_k + t) in the units of ``unknown`` (a small map's scale) or with unit
    translation (a joint: ``unknown`` is its own length); ``dt`` the time between the records."""

    R: np.ndarray
    t: np.ndarray
    unknown: int
    dt: float


@dataclass
class ChainSolution:
    """The chain's unknowns (scales / lengths), the cameras' poses in the main map (world ->
    camera, records A..B), and the checks' figures."""

    x: np.ndarray
    T_cw: list[np.ndarray]
    rotation_closure_deg: float
    miss: float                  # free run at the priors: distance to B / the gap's length
    max_change: float            # largest relative change of an unknown from its prior
    max_bend_deg: float          # largest angle between a step as solved and its measured direction
    max_turn_deg: float          # largest change of course between consecutive measured steps, seen
                                 # from their cameras


def solve_chain(T_A: np.ndarray, T_B: np.ndarray, steps: list[Step], prior: np.ndarray,
                direction_sigma: float = 0.05, speed_sigma: float | np.ndarray = 0.2) -> ChainSolution | None:
    """The cameras of the chain of ``steps`` from pose ``T_A`` to ``T_B``, and its unknowns.

    Rotations are chained from A (R_{k+1} = R_k^rel R_k) and the closure rotation at B is spread
    evenly over the steps (camera -> world W_k = R_k^T corrected by Exp(k/N w) on the world side,
    w = Log(W_B W_B,chain^T): a pose graph's answer for equal rotation noise per step). A step then
    moves the camera centre by x_u d_k, d_k = -R_{k+1}^T t_k in the main map's world, x_u its
    unknown (a small map's scale, a joint's length). The centres c_1..c_{N-1} and the unknowns
    x_u = p_u r_u are the linear least-squares solution, with c_0 = C_A and c_N = C_B fixed, of
    (c_{k+1} - c_k - p_u r_u d_k) / (``direction_sigma`` x the step's prior length) = 0 for every
    step and (r_u - 1) / ``speed_sigma`` = 0 for every unknown: the directions bend a little, the
    lengths stretch a little, whichever closes the gap cheaper (a linear pose graph once the
    rotations are fixed). None for a degenerate system."""
    n, N = len(prior), len(steps)
    if N < 2 or not np.all(prior > 0):
        return None
    R = [T_A[:3, :3]]
    for st in steps:
        R.append(st.R @ R[-1])
    closure = _angle_deg(R[-1] @ T_B[:3, :3].T)
    w = cv2.Rodrigues(T_B[:3, :3].T @ R[-1])[0].ravel()
    R = [Rk @ cv2.Rodrigues(-(k / N) * w)[0] for k, Rk in enumerate(R)]
    d = np.array([-R_next.T @ st.t for st, R_next in zip(steps, R[1:])])
    u = np.array([st.unknown for st in steps])
    L = prior[u] * np.linalg.norm(d, axis=1)              # the steps' prior lengths
    if not np.all(L > 0):
        return None
    C_A, C_B = camera_centre(T_A), camera_centre(T_B)
    nc = 3 * (N - 1)
    A = np.zeros((3 * N + n, nc + n))
    b = np.zeros(3 * N + n)
    for k in range(N):
        rows = slice(3 * k, 3 * k + 3)
        wk = 1.0 / (direction_sigma * L[k])
        if k < N - 1:
            A[rows, 3 * k:3 * k + 3] += wk * np.eye(3)         # + c_{k+1}
        else:
            b[rows] -= wk * C_B
        if k > 0:
            A[rows, 3 * (k - 1):3 * k] -= wk * np.eye(3)       # - c_k
        else:
            b[rows] += wk * C_A
        A[rows, nc + u[k]] -= wk * prior[u[k]] * d[k]
    sig = np.broadcast_to(np.asarray(speed_sigma, float), (n,))
    A[3 * N:, nc:] = np.diag(1.0 / sig)
    b[3 * N:] = 1.0 / sig
    z, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)       # (the fixed ends moved to b's side)
    if rank < A.shape[1]:
        return None
    c = np.vstack([C_A, z[:nc].reshape(-1, 3), C_B])
    r = z[nc:]
    free = C_A + np.sum(prior[u][:, None] * d, axis=0)
    moved = np.diff(c, axis=0)
    cosb = np.sum(moved * d, axis=1) / np.maximum(np.linalg.norm(moved, axis=1) * np.linalg.norm(d, axis=1), 1e-12)
    bend = float(np.rad2deg(np.arccos(np.clip(cosb, -1.0, 1.0))).max())
    dn = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    # the change of course between consecutive steps seen from the camera: each step's direction in
    # the frame of its first camera, and in that of its last, the smaller change of the two. A
    # vehicle's heading follows its course (a 1 fps hairpin: course and camera turn ~180 deg in one
    # step, the step straight ahead of the camera at its end); a flipped two-view direction points
    # behind the camera in both frames
    turn = 0.0
    for k in range(N - 1):
        changes = []
        for a_, b_ in ((R[k], R[k + 1]), (R[k + 1], R[k + 2])):
            x, y = a_ @ dn[k], b_ @ dn[k + 1]
            changes.append(float(np.rad2deg(np.arccos(np.clip(x @ y, -1.0, 1.0)))))
        turn = max(turn, min(changes))
    T = []
    for k, Rk in enumerate(R):
        Tk = np.eye(4)
        Tk[:3, :3], Tk[:3, 3] = Rk, -Rk @ c[k]
        T.append(Tk)
    return ChainSolution(r * prior, T, closure, float(np.linalg.norm(C_B - free)) / float(L.sum()),
                         float(np.max(np.abs(r - 1.0))), bend, turn)


def joint_step(kf1: Any, kf2: Any, tv: dict[str, Any], max_hamming: int, f: float, seed: int
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, unit t) from keyframe ``kf1``'s camera to ``kf2``'s by the essential matrix of their
    ORB matches (``two_view.essential_two_view``: inliers that triangulate, median parallax),
    None if it fails."""
    q, t_ = match_descriptors(kf2.desc, kf1.desc, float(tv["match_ratio"]), int(max_hamming))
    if len(q) < int(tv["min_inliers"]):
        return None
    fit = essential_two_view(kf1.kp_xn[t_].astype(float), kf2.kp_xn[q].astype(float), tv, f, seed)
    if fit is None:
        return None
    T_rel = fit[0]
    return T_rel[:3, :3], T_rel[:3, 3] / np.linalg.norm(T_rel[:3, 3])


def _main_speed(recs: Any, poses: list, lo: int, hi: int, target: int) -> float | None:
    """Median camera speed (map units / s) of the main map's consecutive records in [lo, hi]."""
    v = []
    for i in range(max(lo, 0), min(hi, len(poses) - 1)):
        a, b = poses[i], poses[i + 1]
        if a is None or b is None or a[1] != target or b[1] != target:
            continue
        dt = abs(recs[i + 1].timestamp - recs[i].timestamp)
        if dt > 0:
            v.append(float(np.linalg.norm(camera_centre(b[0]) - camera_centre(a[0]))) / dt)
    return float(np.median(v)) if len(v) >= 2 else None


def sift_joint(a: tuple[Any, np.ndarray], b: tuple[Any, np.ndarray], f: float, icfg: dict[str, Any],
               ratio: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, unit t) from view ``a`` to ``b`` by their RootSIFT matches (``vbm.slam.sift_pair``: at
    a turn ORB's two views keep 9-15 right matches of 60-120, SIFT 190-280 of 200-300) and the
    initialiser's two-view model selection and checks; ``a``/``b`` are (SiftFeatures, normalised
    keypoints)."""
    from vbm.slam.initializer import initialize
    from vbm.slam.sift_pair import match_sift
    ia, ib = match_sift(a[0], b[0], ratio)
    if len(ia) < int(icfg["min_matches"]):
        return None
    r = initialize(a[1][ia], b[1][ib], f, icfg)
    if not r.ok:
        return None
    t = r.T_cw[:3, 3]
    return r.T_cw[:3, :3], t / np.linalg.norm(t)


def enclosed_maps(poses: list, target: int | None, max_frames: int) -> set[int]:
    """The maps other than the main one ``target``, of at most ``max_frames`` posed records, whose
    posed records all lie between two consecutive records of the main map (``poses``:
    ``registration.record_poses``).

    Such a map sits inside one gap of the main map: a 1 fps survey's low pass (the seabed ~1 m
    below, consecutive frames ~55-65 % overlapping and three of them ~10-30 %)
    breaks tracking into maps of 3-15 frames, and one of more than ``small_maps.max_frames`` ended
    the run at it ("not between two frames of the main map"), so the small maps beside it were not
    placed either. Its own motion is a chain of steps up to one scale like a small map's, and the
    same closure at both ends checks it. The bound keeps the runs short: the rotation check allows
    ``max_rotation_deg_per_step`` per step, loose over a run of a hundred steps, and a map of
    dozens of frames is for place recognition to merge, not the camera's speed."""
    if target is None or max_frames <= 0:
        return set()
    seg = [None if p is None else int(p[1]) for p in poses]
    main = np.asarray([i for i, s in enumerate(seg) if s == target])
    if len(main) < 2:
        return set()
    span: dict[int, list[int]] = {}
    for i, s in enumerate(seg):
        if s is not None and s != target:
            span.setdefault(s, [i, i, 0])
            span[s][1] = i
            span[s][2] += 1
    out = set()
    for L, (lo, hi, n) in span.items():
        k = int(np.searchsorted(main, lo))        # the first main-map record after lo
        if n <= max_frames and 0 < k < len(main) and main[k] > hi:
            out.add(int(L))
    return out


def close_gaps(slam: Any, poses: list, target: int | None, small_labels: set[int], cfg: dict[str, Any],
               sift: dict[int, tuple[Any, np.ndarray]] | None = None
               ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Join each run of small maps that lies between two frames of the main map ``target``
    (see the module doc). ``poses``: ``registration.record_poses``; ``cfg`` the ``registration``
    section; ``sift``: record -> (SiftFeatures, normalised keypoints) for the joints ORB's two views
    cannot fit. Returns (joins made, runs refused with the reason) for run.json."""
    sift = sift or {}
    gc = cfg["gap_closure"]
    if target is None or not bool(gc["enabled"]):
        return [], []
    m, recs, f = slam.map, slam.records, float(slam.fe.f)
    kf_at: dict[tuple[int, int], Any] = {}          # (frame, map) -> keyframe
    for k in sorted(m.keyframes):
        kf = m.keyframes[k]
        kf_at.setdefault((int(kf.frame), int(kf.segment)), kf)
    seg = [None if p is None else int(p[1]) for p in poses]
    joins: list[dict[str, Any]] = []
    refused: list[dict[str, Any]] = []
    i = 0
    n = len(poses)
    unposed = bool(gc["unposed_frames"])

    def in_run(k: int) -> bool:         # a small map's frame, or (``unposed_frames``) a frame without a pose
        return (seg[k] is None and unposed) or (seg[k] is not None and seg[k] in small_labels)

    while i < n:
        if not in_run(i):
            i += 1
            continue
        j = i
        while j + 1 < n and in_run(j + 1):
            j += 1
        a, b = i - 1, j + 1
        i = j + 1
        run = {"frames": [int(recs[i0].index) for i0 in (a + 1, b - 1)]}
        lone = all(seg[k] is None for k in range(a + 1, b))
        if a < 0 or b >= n or seg[a] != target or seg[b] != target:
            if not lone:            # (unposed frames at a map's end or beside another map: as before, no entry)
                refused.append({**run, "why": "not between two frames of the main map"})
            continue
        labels = sorted({seg[k] for k in range(a + 1, b) if seg[k] is not None})
        order = []
        for k in range(a + 1, b):
            if seg[k] is not None and seg[k] not in order:
                order.append(seg[k])
        if len(order) != len(labels):
            refused.append({**run, "why": "a small map twice in the run"})
            continue
        unknown_of = {L: u for u, L in enumerate(order)}
        steps: list[Step] = []
        prior: list[float] = [0.0] * len(order)
        sigma: list[float] = [float(gc["speed_sigma"])] * len(order)
        why = None
        v = _main_speed(recs, poses, a - int(gc["speed_records"]), b + int(gc["speed_records"]), target)
        if v is None:
            refused.append({**run, "why": "no main-map speed"})
            continue
        own_len = {L: 0.0 for L in order}
        own_dt = {L: 0.0 for L in order}
        for k in range(a, b):
            s1, s2 = seg[k], seg[k + 1]
            dt = abs(recs[k + 1].timestamp - recs[k].timestamp)
            # one map poses both records (the same small map, or a twin keyframe of the other's frame)
            both = next((L for L in (s2, s1) if L in unknown_of and
                         (L == s1 == s2 or (int(recs[k].index), L) in kf_at and (int(recs[k + 1].index), L) in kf_at)),
                        None)
            if both is not None:
                T1 = poses[k][0] if s1 == both else kf_at[(int(recs[k].index), both)].T_cw
                T2 = poses[k + 1][0] if s2 == both else kf_at[(int(recs[k + 1].index), both)].T_cw
                T_rel = T2 @ pose_inverse(T1)
                steps.append(Step(T_rel[:3, :3], T_rel[:3, 3], unknown_of[both], dt))
                own_len[both] += float(np.linalg.norm(T_rel[:3, 3]))
                own_dt[both] += dt
                continue
            kf1, kf2 = kf_at.get((int(recs[k].index), s1)), kf_at.get((int(recs[k + 1].index), s2))
            rel = None
            if kf1 is not None and kf2 is not None and len(kf1.desc) and len(kf2.desc):
                rel = joint_step(kf1, kf2, cfg["two_view"], int(slam.cfg["wide_baseline"]["max_hamming"]), f, k)
            if rel is None and k in sift and k + 1 in sift:
                cv2.setRNGSeed(k)
                rel = sift_joint(sift[k], sift[k + 1], f, slam.cfg["initializer"], float(cfg["sift"]["ratio"]))
            if rel is None:
                why = f"joint {recs[k].index}-{recs[k + 1].index}: two views fail"
                break
            steps.append(Step(rel[0], rel[1], len(prior), dt))
            prior.append(v * dt)
            sigma.append(float(gc["unposed_speed_sigma"]) if seg[k] is None or seg[k + 1] is None
                         else float(gc["speed_sigma"]))
        if why is not None:
            refused.append({**run, "why": why})
            continue
        for L, u in unknown_of.items():
            if not own_len[L] > 0 or not own_dt[L] > 0:
                why = f"map {L}: no motion of its own"
                break
            prior[u] = v * own_dt[L] / own_len[L]
        if why is not None:
            refused.append({**run, "why": why})
            continue
        sol = solve_chain(poses[a][0], poses[b][0], steps, np.array(prior), float(gc["direction_sigma"]),
                          np.array(sigma))
        if sol is None:
            refused.append({**run, "why": "degenerate chain"})
            continue
        figs = {"rotation_closure_deg": round(sol.rotation_closure_deg, 3), "miss": round(sol.miss, 4),
                "max_change": round(sol.max_change, 4), "max_bend_deg": round(sol.max_bend_deg, 2),
                "max_turn_deg": round(sol.max_turn_deg, 1),
                # per step: frames, the map whose motion it is (else a two-view joint), its length / prior
                "steps": [[int(recs[a + q].index), int(recs[a + q + 1].index),
                           int(order[st.unknown]) if st.unknown < len(order) else "joint",
                           round(float(sol.x[st.unknown] / prior[st.unknown]), 3)] for q, st in enumerate(steps)]}
        if sol.rotation_closure_deg > max(float(gc["max_rotation_deg_per_step"]) * len(steps),
                                          float(gc["min_rotation_deg"])) or \
                sol.miss > float(gc["max_miss"]) or sol.max_change > float(gc["max_speed_change"]) or \
                sol.max_bend_deg > float(gc["max_bend_deg"]) or sol.max_turn_deg > float(gc["max_turn_deg"]):
            refused.append({**run, **figs, "why": "checks"})
            continue
        for L in order:
            first = next(k for k in range(a + 1, b) if seg[k] == L)
            T_L, T_main = poses[first][0], sol.T_cw[first - a]
            s = float(sol.x[unknown_of[L]])
            Rm = T_main[:3, :3].T @ T_L[:3, :3]             # L's world -> main world
            S = np.eye(4)
            S[:3, :3] = s * Rm
            S[:3, 3] = camera_centre(T_main) - s * Rm @ camera_centre(T_L)
            kfs_L = sorted(k for k, x in m.keyframes.items() if x.segment == L)
            k_a = poses[a][2]
            info = {"frame": int(recs[first].index), "keyframe": int(kfs_L[0]), "loop_keyframe": int(k_a),
                    "inliers": 0, "found": "gap closed at both ends"}
            slam.atlas.merge(L, target, S, np.zeros((0, 2), np.int64), info)
            slam.atlas.gauge_kfs.setdefault(target, []).append(int(kfs_L[0]))
            slam.events.append({"event": "segment_merged", "frame": int(recs[first].index), "keyframe": int(kfs_L[0]),
                                "loop_keyframe": int(k_a), "inliers": 0, "at": "gap closed at both ends"})
            for k in range(a + 1, b):
                if seg[k] == L:
                    recs[k].segment = target
        k_a = poses[a][2]
        kp = slam.keyframe_pose(k_a) if k_a >= 0 else None
        posed_here = []
        for k in range(a + 1, b):    # an unposed frame: the chain's pose, held to A's keyframe as tracking's frames are
            if seg[k] is not None or kp is None:
                continue
            r = recs[k]
            r.ref_kf, r.T_c_ref, r.ref_scale, r.keyframe = int(k_a), sol.T_cw[k - a] @ pose_inverse(kp[0]), kp[2], False
            r.state, r.inliers, r.segment = "relocalized", 0.0, target
            slam.events.append({"event": "registered", "frame": int(r.index), "how": "gap_closure", "keyframe": int(k_a),
                                "inliers": 0})
            posed_here.append(int(r.index))
        joins.append({**run, **figs, "maps": [int(L) for L in order], "posed_frames": posed_here,
                      "scales": [round(float(sol.x[unknown_of[L]]), 4) for L in order]})
    return joins, refused
