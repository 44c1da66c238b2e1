"""Pose-graph (essential-graph) loop correction: the optimiser, and a second loop on a map."""
from __future__ import annotations

import numpy as np

from vbm.geometry.lie import make_pose, se3_exp, so3_exp
from vbm.slam.loop_closing import LoopCandidate, correct_loop
from vbm.slam.map import Map
from vbm.slam.pose_graph import essential_graph, optimize_pose_graph


def _ring_pose(angle: float, radius: float) -> np.ndarray:
    """World→camera pose on a circle in the plane z = 0, heading along it."""
    R = so3_exp(np.array([0.0, 0.0, angle]))
    c = radius * np.array([np.cos(angle), np.sin(angle), 0.0])
    return make_pose(R.T, -R.T @ c)


def _centres(T: np.ndarray) -> np.ndarray:
    return np.array([-np.linalg.inv(t[:3, :3]) @ t[:3, 3] for t in T])


def _drifted(T_true: np.ndarray, start: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Odometry along T_true from ``start``: each step's motion with a small, biased error."""
    out = [start]
    for k in range(1, len(T_true)):
        rel = T_true[k] @ np.linalg.inv(T_true[k - 1])
        err = se3_exp(np.r_[rng.normal(0, 0.004, 3) + [0.004, 0, 0], rng.normal(0, 0.002, 3) + [0, 0, 0.004]])
        out.append(err @ rel @ out[-1])
    return out


def test_pose_graph_closes_a_drifted_ring() -> None:
    rng = np.random.default_rng(0)
    K = 60
    T_true = np.array([_ring_pose(a, 2.0) for a in np.linspace(0, 2 * np.pi, K, endpoint=False)])
    S = np.array(_drifted(T_true, T_true[0], rng))
    edges = [(k - 1, k) for k in range(1, K)] + [(k - 2, k) for k in range(2, K)]
    meas = [S[a] @ np.linalg.inv(S[b]) for a, b in edges]
    edges.append((0, K - 1))
    meas.append(T_true[0] @ np.linalg.inv(T_true[K - 1]))
    fixed = np.zeros(K, bool)
    fixed[0] = True
    r = optimize_pose_graph(S, np.array(edges), np.array(meas), fixed, 30)
    before = np.abs(_centres(S) - _centres(T_true)).max()
    after = np.abs(_centres(r.S) - _centres(T_true)).max()
    assert r.cost_after < 0.05 * r.cost_before
    assert after < 0.25 * before, (before, after)
    np.testing.assert_allclose(r.S[0], S[0])          # the gauge holds


def test_essential_graph_keeps_strong_covisibility_the_spanning_tree_and_loops() -> None:
    covis = {0: {1: 300, 2: 50}, 1: {0: 300, 2: 40, 3: 120}, 2: {0: 50, 1: 40}, 3: {1: 120}}
    e = essential_graph([0, 1, 2, 3], covis, 100, {(3, 0)}).tolist()
    # (0,1) and (1,3) are strong; (0,2) joins 2 to the tree (heavier than (1,2)); (0,3) is the loop
    assert e == [[0, 1], [0, 2], [0, 3], [1, 3]]


def _two_lap_map(rng: np.random.Generator, K1: int, K2: int) -> tuple[Map, np.ndarray]:
    """Keyframes on two laps of a circle (radius 2 m, then 2.2 m), each seeing 3 blocks of 120 points
    shared with its neighbours (covisibility 240 / 120), with drifted poses; returns (map, true poses)."""
    a1 = np.linspace(0, 2 * np.pi, K1, endpoint=False)
    a2 = np.linspace(0, 2 * np.pi, K2 - K1, endpoint=False)
    T_true = np.array([_ring_pose(a, 2.0) for a in a1] + [_ring_pose(a, 2.2) for a in a2])
    T_est = _drifted(T_true, T_true[0], rng)
    m = Map()
    blocks = [m.add_points(rng.normal(0, 1, (120, 3)), np.zeros((120, 32), np.uint8), np.zeros((120, 3), np.uint8))
              for _ in range(K2 + 2)]
    for k in range(K2):
        kf = m.new_keyframe(k, k / 10, T_est[k])
        p = np.concatenate([blocks[b] for b in range(max(0, k - 2), k + 1)])
        m.add_observations(kf, p, np.zeros((len(p), 2)))
    return m, T_true


def _loop(m: Map, T_true: np.ndarray, cur: int, c: int) -> LoopCandidate:
    """The exact loop: the Sim(3) putting ``cur`` where the truth has it relative to ``c``."""
    T_c = m.keyframes[c].T_cw
    T_cur_corr = T_true[cur] @ np.linalg.inv(T_true[c]) @ T_c
    S = np.linalg.inv(T_cur_corr) @ m.keyframes[cur].T_cw        # X_loop = S X_current
    return LoopCandidate(cur, c, S, np.zeros((0, 2), np.int64), 100)


def test_a_second_loop_does_not_bend_what_the_first_corrected() -> None:
    """Lap 1 closes on keyframe 0; lap 2 then closes on the middle of lap 1. Spreading the second
    correction along keyframe ids bends the second half of lap 1 again; the pose graph, which
    keeps the first loop's edge, must leave lap 1 nearly as the first correction left it."""
    K1, K2 = 40, 80
    change = {}
    for pose_graph in (True, False):
        m, T_true = _two_lap_map(np.random.default_rng(1), K1, K2)
        cfg = {"pose_graph": {"enabled": pose_graph, "min_shared": 100, "loop_window": 3, "iterations": 30},
               "fixed": [0]}
        edges: set[tuple[int, int]] = set()
        scales: dict[int, float] = {}
        correct_loop(m, _loop(m, T_true, K1 - 1, 0), list(range(1, K1)), 0, scales, edges, cfg)
        lap1 = _centres([m.keyframes[k].T_cw for k in range(K1)])
        err1 = np.linalg.norm(lap1 - _centres(T_true[:K1]), axis=1).max()
        c = K1 // 2
        loop2 = _loop(m, T_true, K2 - 1, c)
        correct_loop(m, loop2, list(range(c + 1, K2)), c, scales, edges, cfg)
        lap1_after = _centres([m.keyframes[k].T_cw for k in range(K1)])
        change[pose_graph] = np.linalg.norm(lap1_after - lap1, axis=1).max()
        # the second loop's end sits where the truth has it relative to the loop keyframe
        rel = m.keyframes[K2 - 1].T_cw @ np.linalg.inv(m.keyframes[c].T_cw)
        assert np.linalg.norm(_centres([rel])[0] - _centres([T_true[K2 - 1] @ np.linalg.inv(T_true[c])])[0]) < 0.1
        if pose_graph:
            assert err1 < 0.1, err1                     # the first loop was closed (path ~12.6 m)
            assert (0, K1 - 1) in {tuple(sorted(e)) for e in edges}
    assert change[False] > 0.1                          # the linear spread moves lap 1 by decimetres
    assert change[True] < 0.25 * change[False], change
