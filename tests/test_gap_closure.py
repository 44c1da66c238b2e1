"""Gap closure: small maps between two frames of the main map placed by the chain closed at both ends."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vbm.geometry.lie import pose_inverse
from vbm.geometry.triangulation import camera_centre
from vbm.slam.gap_closure import Step, solve_chain


def _turn(n: int = 12, step: float = 0.45) -> list[np.ndarray]:
    """World -> camera poses of a downward camera along a lawn-mower turn (a half circle of radius
    0.75 m after a straight leg), one pose a second at a steady 0.45 m/s, the altitude varying."""
    T = []
    for k in range(n):
        s = k * step
        if s < 1.5:
            c, yaw = np.array([s, 0.0, 1.0]), 0.0
        else:
            a = (s - 1.5) / 0.75
            c, yaw = np.array([1.5 + 0.75 * np.sin(a), 0.75 - 0.75 * np.cos(a), 1.0 + 0.1 * np.sin(a)]), a
        R_wc = Rotation.from_euler("z", yaw).as_matrix() @ np.diag([1.0, -1.0, -1.0])   # looking down
        Tk = np.eye(4)
        Tk[:3, :3], Tk[:3, 3] = R_wc.T, -R_wc.T @ c
        T.append(Tk)
    return T


def _chain(T: list[np.ndarray], maps: list[list[int]], scales: list[float], rng: np.random.Generator,
           joint_error_deg: float = 0.0) -> tuple[list[Step], np.ndarray]:
    """Steps A -> ... -> B: within map u the relative pose in its own units (true / scales[u]),
    between maps a joint with unit translation; priors at the true mean speed x (1 ± 10 %)."""
    of = {k: u for u, ks in enumerate(maps) for k in ks}
    steps, prior = [], [0.0] * len(maps)
    own = np.zeros(len(maps))
    for k in range(len(T) - 1):
        rel = T[k + 1] @ pose_inverse(T[k])
        if k in of and k + 1 in of and of[k] == of[k + 1]:
            u = of[k]
            steps.append(Step(rel[:3, :3], rel[:3, 3] / scales[u], u, 1.0))
            own[u] += np.linalg.norm(rel[:3, 3]) / scales[u]
            continue
        R = rel[:3, :3]
        if joint_error_deg:
            R = Rotation.from_rotvec(np.deg2rad(joint_error_deg) * np.array([0.0, 0.6, 0.8])).as_matrix() @ R
        steps.append(Step(R, rel[:3, 3] / np.linalg.norm(rel[:3, 3]), len(prior), 1.0))
        prior.append(0.45 * (1 + 0.1 * rng.standard_normal()))
    for u, ks in enumerate(maps):
        prior[u] = 0.45 * (len(ks) - 1) / own[u] * (1 + 0.1 * rng.standard_normal())
    return steps, np.array(prior)


def test_a_turn_in_two_small_maps_is_placed_by_both_ends():
    """A turn tracked as two small maps (records 1-5 and 6-10, each at its own scale) between two
    frames of the main map (0 and 11): the joints A->1, 5->6 and 10->B are known in direction only.
    Closed at both ends with priors 10 % off, every camera lands within 10 cm of the truth (a step
    is 45 cm) and the maps' scales within 10 %, closer than the free run at the priors, which
    misses the main map's frame B."""
    rng = np.random.default_rng(3)
    T = _turn()
    maps, scales = [list(range(1, 6)), list(range(6, 11))], [0.3, 2.5]
    steps, prior = _chain(T, maps, scales, rng)
    sol = solve_chain(T[0], T[-1], steps, prior)
    assert sol is not None
    assert sol.rotation_closure_deg < 1e-6
    err = [np.linalg.norm(camera_centre(a) - camera_centre(b)) for a, b in zip(sol.T_cw, T)]
    c, free_err = camera_centre(T[0]), []
    for st, Tk in zip(steps, sol.T_cw[1:]):           # the priors' lengths along the same directions
        c = c - Tk[:3, :3].T @ st.t * prior[st.unknown]
        free_err.append(np.linalg.norm(c - camera_centre(T[len(free_err) + 1])))
    assert max(err) < 0.10 and max(err) < max(free_err), (err, free_err)
    assert np.allclose(sol.x[:2], scales, rtol=0.10), sol.x
    assert sol.miss > 0.02 and sol.max_change < 0.35


def test_a_wrong_joint_does_not_close():
    """A joint whose rotation is 8 deg off (a wrong two-view pose) leaves the rotation chain 8 deg
    from the main map's frame after the gap: the figure gap_closure's check refuses."""
    rng = np.random.default_rng(4)
    T = _turn()
    steps, prior = _chain(T, [list(range(1, 6)), list(range(6, 11))], [0.3, 2.5], rng, joint_error_deg=8.0)
    sol = solve_chain(T[0], T[-1], steps, prior)
    assert sol is not None and sol.rotation_closure_deg > 7.0


def test_a_joint_pointing_backwards_is_seen_as_a_reversal_of_course():
    """A joint whose direction is flipped (a two-view fit on wrong matches, the twofold ambiguity of
    the essential matrix): the lengths alone can absorb it (with two joints and two scales free the
    endpoint still closes within gap_closure's max_speed_change 0.5), so the chain is also held to
    the vehicle's course: consecutive steps of a 0.75 m-radius turn at 0.45 m a step turn by ~34 deg,
    a flipped one by ~180 (max_turn_deg 75 in configs/track.yaml)."""
    rng = np.random.default_rng(5)
    T = _turn()
    steps, prior = _chain(T, [list(range(1, 6)), list(range(6, 11))], [0.3, 2.5], rng)
    ok = solve_chain(T[0], T[-1], steps, prior)
    k = next(q for q, st in enumerate(steps) if st.unknown >= 2 and q > 0)
    steps[k].t = -steps[k].t
    bad = solve_chain(T[0], T[-1], steps, prior)
    assert ok is not None and ok.max_turn_deg < 40.0 and ok.max_bend_deg < 10.0 and ok.max_change < 0.5
    assert bad is not None and bad.max_turn_deg > 120.0, bad.max_turn_deg


def _unposed_case(rng: np.random.Generator, n: int = 14, unposed: range = range(3, 10)):
    """A turn of ``n`` records one a second whose records ``unposed`` no map posed (tracking could
    not initialise there) and whose others the main map (0) holds at their true poses; every
    record has SIFT-like features: a textured seabed's points (z = 0 +- 5 cm) seen by it, one
    descriptor per point (RootSIFT-normalised), 0.5 px noise at f = 500 px."""
    from types import SimpleNamespace

    from vbm.config import load_config
    from vbm.slam.sift_pair import SiftFeatures
    T = _turn(n)
    cfg = load_config("track")
    f = 500.0
    P = np.c_[rng.uniform(-1.5, 3.5, (8000, 2)), rng.uniform(-0.05, 0.05, 8000)]
    D = rng.random((len(P), 128)).astype(np.float32)
    D = np.sqrt(D / D.sum(1, keepdims=True))
    sift, recs, poses = {}, [], []
    for k, Tk in enumerate(T):
        Xc = P @ Tk[:3, :3].T + Tk[:3, 3]
        xn = Xc[:, :2] / Xc[:, 2:3]
        seen = (Xc[:, 2] > 0) & (np.abs(xn[:, 0]) < 0.64) & (np.abs(xn[:, 1]) < 0.48)
        sf = SiftFeatures.__new__(SiftFeatures)
        xs = xn[seen] + rng.normal(0, 0.5 / f, (int(seen.sum()), 2))
        sf.px, sf.desc = xs * f, D[seen]
        sift[k] = (sf, xs)
        main = k not in unposed
        recs.append(SimpleNamespace(index=15 * k, timestamp=float(k), ref_kf=100 + k if main else -1,
                                    T_c_ref=np.eye(4) if main else None, ref_scale=1.0, keyframe=main,
                                    state="tracked" if main else "lost", inliers=0.0, segment=0 if main else -1))
        poses.append((Tk, 0, 100 + k) if main else None)
    slam = SimpleNamespace(map=SimpleNamespace(keyframes={}), records=recs, fe=SimpleNamespace(f=f),
                           cfg=cfg, atlas=None, events=[],
                           keyframe_pose=lambda kf: (T[kf - 100], 0, 1.0))
    return slam, poses, cfg["registration"], sift, T


def test_unposed_frames_between_two_main_map_frames_take_the_chain_of_sift_joints():
    """Seven consecutive records tracking never posed (the 1 fps survey seed 1's turn, where the
    initialiser failed on every pair) between two frames of the main map: each step is a SIFT
    two-view joint of unknown length, the chain is closed on both ends, and every record gets its
    pose in the main map, held to the keyframe before the gap, within 10 cm of the truth (a step
    is 45 cm)."""
    from vbm.slam.gap_closure import close_gaps
    from vbm.slam.refinement import frame_poses
    import cv2
    cv2.setRNGSeed(0)
    slam, poses, cfg, sift, T = _unposed_case(np.random.default_rng(6))
    joins, refused = close_gaps(slam, poses, 0, set(), cfg, sift)
    assert refused == [] and len(joins) == 1, (joins, refused)
    assert joins[0]["posed_frames"] == [15 * k for k in range(3, 10)]
    est, seg = frame_poses(slam)
    for k in range(3, 10):
        assert slam.records[k].state == "relocalized" and seg[k] == 0
        assert np.linalg.norm(camera_centre(est[k]) - camera_centre(T[k])) < 0.10, k


def test_unposed_frames_stay_unposed_when_a_joint_fails():
    """The same gap with one record's features replaced by another view's (a pair of it that cannot
    be fitted): the run is refused, no record gets a pose."""
    from vbm.slam.gap_closure import close_gaps
    slam, poses, cfg, sift, T = _unposed_case(np.random.default_rng(7))
    sift[6] = (sift[6][0].__class__.__new__(sift[6][0].__class__), np.zeros((0, 2)))
    sift[6][0].px, sift[6][0].desc = np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    joins, refused = close_gaps(slam, poses, 0, set(), cfg, sift)
    assert joins == [] and len(refused) == 1 and "two views fail" in refused[0]["why"]
    assert all(r.state == "lost" for r in slam.records[3:10])


def test_a_hairpin_in_one_step_is_a_turn_of_the_camera_too_not_a_flipped_joint():
    """A lawn-mower's end of line at 1 fps: the camera turns 180 deg between two records and the
    next leg runs back beside the last (the 1 fps survey seed 1, frames 3465-3480). The course
    reverses in the world as a flipped two-view direction would, but seen from the cameras at the
    step's end it goes straight ahead: the chain closes with a small turn figure. A joint flipped
    on the straight leg still points behind its cameras (> 120 deg)."""
    rng = np.random.default_rng(8)
    T = []
    for k in range(9):                       # 4 steps along +x, the hairpin, 3 steps back along -x
        c, yaw = (np.array([0.45 * k, 0.0, 1.6]), 0.0) if k <= 4 else \
            (np.array([0.45 * (8 - k), 0.2, 1.6]), np.pi)
        R_wc = Rotation.from_euler("z", yaw).as_matrix() @ np.diag([1.0, -1.0, -1.0])
        Tk = np.eye(4)
        Tk[:3, :3], Tk[:3, 3] = R_wc.T, -R_wc.T @ c
        T.append(Tk)
    steps, prior = _chain(T, [list(range(1, 4)), list(range(5, 8))], [0.4, 1.7], rng)
    ok = solve_chain(T[0], T[-1], steps, prior)
    assert ok is not None and ok.max_turn_deg < 40.0, ok.max_turn_deg
    # out and back: the two legs' scales trade against each other at the ends, only the speed
    # priors (10 % off here) tell them apart
    err = [np.linalg.norm(camera_centre(a) - camera_centre(b)) for a, b in zip(ok.T_cw, T)]
    assert max(err) < 0.30, err
    k = next(q for q, st in enumerate(steps) if st.unknown >= 2 and q < 3)    # the joint A -> record 1
    steps[k].t = -steps[k].t
    bad = solve_chain(T[0], T[-1], steps, prior)
    assert bad is not None and bad.max_turn_deg > 120.0, bad.max_turn_deg


def test_enclosed_maps_are_the_maps_inside_one_gap_of_the_main_map_up_to_a_size():
    """A map of 12 records between two consecutive main-map records is enclosed (more than
    small_maps.max_frames, within gap_closure.enclosed_max_frames); one before the main map's first
    record, one whose records straddle a main-map record, or one larger than the bound, is not."""
    from vbm.config import load_config
    from vbm.slam.gap_closure import enclosed_maps
    I = np.eye(4)
    labels = [3, 3, 0, 0] + [5] * 12 + [0, 7, 0, 7, 0, None, 9, 0]
    poses = [None if s is None else (I, s, k) for k, s in enumerate(labels)]
    bound = int(load_config("track")["registration"]["gap_closure"]["enclosed_max_frames"])
    assert 12 <= bound < 50
    assert enclosed_maps(poses, 0, bound) == {5, 9}
    assert enclosed_maps(poses, 0, 11) == {9}
    assert enclosed_maps(poses, 0, 0) == enclosed_maps(poses, None, bound) == set()


def test_a_map_larger_than_a_small_one_inside_a_gap_is_placed_by_both_ends():
    """A turn whose records 2-13 one map of its own holds (12 frames: its own world and scale, more
    than small_maps.max_frames) between two frames of the main map: as an enclosed map it joins the
    run, the joints to the main map are SIFT two-view steps, and the Sim(3) the closed chain gives
    puts its cameras within 10 cm of the truth (a step is 45 cm)."""
    from types import SimpleNamespace

    from vbm.slam.gap_closure import close_gaps, enclosed_maps
    import cv2
    cv2.setRNGSeed(0)
    slam, poses, cfg, sift, T = _unposed_case(np.random.default_rng(9), n=16, unposed=range(2, 14))
    s_true = 0.37                                   # the map's own units: X_main = s R X_L + t
    R_true = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    t_true = np.array([0.5, -1.0, 0.2])
    for k in range(2, 14):
        TL = np.eye(4)
        TL[:3, :3] = T[k][:3, :3] @ R_true
        TL[:3, 3] = (T[k][:3, :3] @ t_true + T[k][:3, 3]) / s_true
        poses[k] = (TL, 5, 200 + k)
        slam.records[k].segment, slam.records[k].state = 5, "tracked"
    bound = int(cfg["gap_closure"]["enclosed_max_frames"])
    assert enclosed_maps(poses, 0, bound) == {5} and len(poses) - 4 > int(cfg["small_maps"]["max_frames"])
    merged = []
    slam.map = SimpleNamespace(keyframes={202: SimpleNamespace(segment=5, frame=30, desc=np.zeros((0, 32), np.uint8),
                                                               kp_xn=np.zeros((0, 2)))})
    slam.atlas = SimpleNamespace(merge=lambda L, into, S, *a: merged.append((L, into, S)), gauge_kfs={})
    joins, refused = close_gaps(slam, poses, 0, enclosed_maps(poses, 0, bound), cfg, sift)
    assert refused == [] and len(joins) == 1 and joins[0]["maps"] == [5], (joins, refused)
    assert len(merged) == 1 and merged[0][:2] == (5, 0)
    S = merged[0][2]
    for k in range(2, 14):
        c = S[:3, :3] @ camera_centre(poses[k][0]) + S[:3, 3]
        assert np.linalg.norm(c - camera_centre(T[k])) < 0.10, k
        assert slam.records[k].segment == 0
