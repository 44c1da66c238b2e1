"""Unit tests of the SLAM building blocks: triangulation, two-view initialisation, BA, BoW, map."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vbm.geometry.lie import rotation_angle, se3_exp
from vbm.geometry.triangulation import (camera_centre, checked_triangulation, parallax_angles,
                                        triangulate_dlt, triangulate_midpoint)
from vbm.slam import default_config
from vbm.slam.initializer import initialize
from vbm.slam.map import Map
from vbm.slam.optimizer import bundle_adjust


def _scene(n=400, seed=0, planar=False):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1.5, -1.0, 3.0], [1.5, 1.0, 5.0], (n, 3))
    if planar:
        X[:, 2] = 4.0 + 0.1 * X[:, 0]
    return X


def _proj(T, X):
    P = X @ T[:3, :3].T + T[:3, 3]
    return P[:, :2] / P[:, 2:3]


def test_triangulation_recovers_points_and_parallax():
    X = _scene()
    T1 = np.eye(4)
    T2 = se3_exp(np.array([-0.3, 0.02, 0.01, 0.01, -0.03, 0.02]))
    Xt = triangulate_dlt(T1, T2, _proj(T1, X), _proj(T2, X))
    assert np.max(np.abs(Xt - X)) < 1e-8
    Xg, good, par = checked_triangulation(T1, T2, _proj(T1, X), _proj(T2, X), 1e-3, np.deg2rad(1.0))
    assert good.all()
    ref = parallax_angles(X, camera_centre(T1), camera_centre(T2))
    assert np.allclose(par, ref)
    # midpoint of exact rays is the point itself
    C2 = camera_centre(T2)
    d1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    d2 = (X - C2) / np.linalg.norm(X - C2, axis=1, keepdims=True)
    assert np.allclose(triangulate_midpoint(np.zeros_like(X), d1, np.tile(C2, (len(X), 1)), d2), X)


def test_triangulation_rejects_points_behind_and_low_parallax():
    X = _scene(50)
    T1 = np.eye(4)
    T2 = se3_exp(np.array([-0.001, 0, 0, 0, 0, 0]))  # 1 mm baseline at 4 m: parallax ≈ 0.014°
    _, good, _ = checked_triangulation(T1, T2, _proj(T1, X), _proj(T2, X), 1e-3, np.deg2rad(1.0))
    assert not good.any()


@pytest.mark.parametrize("planar", [False, True])
def test_initializer_recovers_motion_up_to_scale(planar):
    cfg = default_config()["initializer"]
    X = _scene(500, planar=planar)
    T2 = se3_exp(np.array([-0.4, 0.05, 0.02, 0.02, -0.05, 0.01]))
    rng = np.random.default_rng(1)
    x1 = _proj(np.eye(4), X) + rng.normal(0, 0.5 / 450, (len(X), 2))
    x2 = _proj(T2, X) + rng.normal(0, 0.5 / 450, (len(X), 2))
    res = initialize(x1, x2, 450.0, cfg)
    assert res.ok, res.reason
    assert res.model == ("homography" if planar else "essential")
    # rotation exact, translation direction exact, median depth 1
    assert np.rad2deg(rotation_angle(res.T_cw[:3, :3] @ T2[:3, :3].T)) < 2.0  # before BA: 5-point RANSAC model
    t_dir = T2[:3, 3] / np.linalg.norm(T2[:3, 3])
    assert np.dot(res.T_cw[:3, 3] / np.linalg.norm(res.T_cw[:3, 3]), t_dir) > 0.99
    assert abs(np.median(res.X[res.good, 2]) - 1.0) < 1e-9
    s = np.median(X[res.good, 2])
    # structure right to a few per cent of the 4 m depth before BA (BA follows in the tracker)
    assert np.median(np.linalg.norm(res.X[res.good] * s - X[res.good], axis=1)) < 0.15


def test_initializer_refuses_pure_rotation():
    cfg = default_config()["initializer"]
    X = _scene(500)
    T2 = se3_exp(np.array([0, 0, 0, 0.01, -0.06, 0.02]))   # ~3.6° rotation, no translation
    res = initialize(_proj(np.eye(4), X), _proj(T2, X), 450.0, cfg)
    assert not res.ok
    assert res.model == "homography"


def test_bundle_adjustment_reduces_error_and_rejects_outliers():
    rng = np.random.default_rng(0)
    X = _scene(600)
    m = Map()
    poses = [se3_exp(np.array([-0.15 * k, 0.01 * k, 0, 0, 0.01 * k, 0])) for k in range(5)]
    Xn = X + rng.normal(0, 0.02, X.shape)
    ids = m.add_points(Xn, np.zeros((len(X), 32), np.uint8), np.zeros((len(X), 3), np.uint8))
    for k, T in enumerate(poses):
        Tn = T if k < 2 else se3_exp(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.003, 3)]) @ T
        kf = m.new_keyframe(k, k / 30, Tn)
        x = _proj(T, X) + rng.normal(0, 0.3 / 450, (len(X), 2))
        if k == 3:
            x[:20] += 0.05  # gross outliers (22 px)
        m.add_observations(kf, ids, x)
    r = bundle_adjust(m, list(range(5)), 450, 450, 320, 240, 640, 480, fixed_kfs=[0, 1], min_fixed=2,
                      max_iterations=50)
    assert r is not None and r.final_cost < 0.1 * r.initial_cost
    assert r.n_outliers >= 20
    for k in (2, 3, 4):
        assert np.linalg.norm(m.keyframes[k].T_cw[:3, 3] - poses[k][:3, 3]) < 0.01
    before = np.median(np.linalg.norm(Xn - X, axis=1))
    assert np.median(np.linalg.norm(m.xyz[ids] - X, axis=1)) < 0.7 * before
    assert not np.isin(ids[:20], m.keyframes[3].pids).any()


def test_bundle_adjustment_dense_schur_and_convergence_stop():
    """BAProblem.dense_max_images: a BA of more images than COLMAP's 50 factored dense reaches the
    sparse factorisation's solution; function_tolerance: a converged BA stops before
    max_iterations (the refinement's global BA, refinement.ba_function_tolerance) at the same cost."""
    from dataclasses import replace

    from vbm.slam.optimizer import build_problem, solve_problem
    rng = np.random.default_rng(1)
    X = _scene(300)
    m = Map()
    ids = m.add_points(X + rng.normal(0, 0.01, X.shape), np.zeros((len(X), 32), np.uint8),
                       np.zeros((len(X), 3), np.uint8))
    for k in range(60):
        T = se3_exp(np.array([-0.01 * k, 0.004 * k, 0, 0, 0.002 * k, 0]))
        Tn = T if k < 2 else se3_exp(np.r_[rng.normal(0, 0.002, 3), rng.normal(0, 0.002, 3)]) @ T
        m.add_observations(m.new_keyframe(k, k / 30, Tn), ids, _proj(T, X) + rng.normal(0, 0.3 / 450, (len(X), 2)))
    pb = build_problem(m, list(range(60)), 450, 450, 320, 240, 640, 480, max_iterations=30, fixed_kfs=[0, 1])
    sparse = solve_problem(pb)
    dense = solve_problem(replace(pb, dense_max_images=100))
    assert np.allclose(dense.xyz, sparse.xyz, atol=1e-9) and np.allclose(dense.T_cw, sparse.T_cw, atol=1e-9)
    assert sparse.final_cost < 0.1 * sparse.initial_cost
    early = solve_problem(replace(pb, dense_max_images=100, function_tolerance=1e-4))
    assert 0 < early.iterations < dense.iterations, (early.iterations, dense.iterations)
    assert early.final_cost < (1 + 1e-3) * dense.final_cost


def test_map_covisibility_and_keyframe_removal():
    m = Map(capacity=2)
    ids = m.add_points(np.zeros((5, 3)), np.zeros((5, 32), np.uint8), np.zeros((5, 3), np.uint8))
    k0, k1, k2 = (m.new_keyframe(i, 0.0, np.eye(4)) for i in range(3))
    m.add_observations(k0, ids, np.zeros((5, 2)))
    m.add_observations(k1, ids[:3], np.zeros((3, 2)))
    m.add_observations(k2, ids[:1], np.zeros((1, 2)))
    assert m.covisible(k0.id) == [k1.id, k2.id]
    assert m.covis[k0.id][k1.id] == 3
    m.remove_keyframe(k1.id)
    assert m.covisible(k0.id) == [k2.id]
    assert m.point(int(ids[1])).keyframes == (k0.id,)


def test_redundant_keyframe_is_kept_when_it_links_its_neighbours():
    """A keyframe whose points are all seen by 3 others is culled only if the keyframes before and
    after it still share kf_cull_min_link x its points (else the chain of views breaks)."""
    from vbm.slam.local_mapping import cull_keyframes

    def build():
        m = Map()
        kfs = [m.new_keyframe(i, i / 30.0, np.eye(4)) for i in range(6)]
        groups = {(0, 1, 2, 5): 60, (2, 3, 4, 5): 60, (1, 2, 3, 4): 20}   # seen by these keyframes
        for seen, n in groups.items():
            pids = m.add_points(np.zeros((n, 3)), np.zeros((n, 32), np.uint8), np.zeros((n, 3), np.uint8))
            for k in seen:
                m.add_observations(kfs[k], pids, np.zeros((n, 2)))
        return m, kfs

    cfg = {**default_config()["mapping"], "kf_redundancy": 0.9, "kf_redundant_observers": 3}
    for link, culled in ((0.5, []), (0.1, [2])):   # keyframes 1 and 3 share 20 of keyframe 2's 140 points
        m, kfs = build()
        out = cull_keyframes(m, kfs[5], {0, 1, 3, 4}, {**cfg, "kf_cull_min_link": link})
        assert [k for k, _, _ in out] == culled
        assert (2 in m.keyframes) == (not culled)


def test_vocabulary_finds_the_same_place():
    from vbm.slam.bow import Vocabulary
    rng = np.random.default_rng(0)
    places = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(5)]
    voc = Vocabulary({"words": 500, "min_word_distance": 20})
    for p in places:
        voc.train(p)
    for k, p in enumerate(places):
        voc.add(k, p)
    # a noisy revisit of place 3: flip a few bits in most descriptors
    q = places[3].copy()
    flips = rng.integers(0, 32, (300, 2))
    q[np.arange(300), flips[:, 0]] ^= np.uint8(1)
    best = voc.query(voc.transform(q[:200]), top=2)
    assert best[0][0] == 3


def test_a_keyframe_that_scores_high_against_anything_does_not_hide_the_true_match():
    """A hub (every common seabed word) beats the true match by the plain score; standardised by each
    candidate's typical score against the other maps' keyframes, the true match comes first."""
    from vbm.slam.bow import BowVector, Vocabulary

    def vec(words: np.ndarray) -> BowVector:
        w = np.array(sorted(words.tolist()), np.int32)
        return BowVector(w, np.full(len(w), 1.0 / len(w), np.float32))
    rng = np.random.default_rng(0)
    common = np.arange(50)
    voc = Vocabulary({"words": 100, "min_word_distance": 40})
    voc.vectors[0] = vec(common)                                                   # the hub
    voc.vectors[1] = vec(np.r_[rng.choice(common, 12, replace=False), 60 + np.arange(10)])   # the true match
    for k in [*range(2, 12), *range(100, 120)]:          # the old map's other keyframes, then other maps'
        voc.vectors[k] = vec(rng.choice(common, 25, replace=False))
    q = vec(np.r_[rng.choice(common, 25, replace=False), 60 + np.arange(10)])
    old = set(range(12))
    raw = max(old, key=lambda k: Vocabulary.score(q, voc.vectors[k]))
    assert raw == 0
    typical = voc.typical_scores(sorted(old), list(range(100, 120)))
    best = voc.query_standardised(q, 3, old, typical)
    assert best[0][0] == 1 and best[0][1] > 3.0
    assert voc.query_standardised(q, 3, old, typical, min_score=0.9) == []


def test_statistical_outlier_removal_matches_open3d():
    import open3d as o3d

    from vbm.io.run_outputs import statistical_outliers
    rng = np.random.default_rng(3)
    xyz = np.r_[rng.normal(0, 1, (2000, 3)), rng.uniform(-30, 30, (50, 3))]
    keep = statistical_outliers(xyz, 20, 2.0)
    _, idx = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).remove_statistical_outlier(20, 2.0)
    assert np.array_equal(np.flatnonzero(keep), np.sort(np.asarray(idx)))
    assert keep[2000:].sum() < 5 and keep[:2000].mean() > 0.95


def test_sim3_keyframe_correction_keeps_projections():
    from vbm.geometry.lie import sim3_exp
    from vbm.slam.loop_closing import apply_sim3_to_keyframe
    from vbm.slam.map import KeyFrame
    X = _scene(50)
    T = se3_exp(np.array([0.1, -0.2, 0.3, 0.05, 0.02, -0.1]))
    kf = KeyFrame(0, 0, 0.0, T.copy())
    S = sim3_exp(np.array([0.3, 0.1, -0.2, 0.1, -0.05, 0.2, np.log(1.7)]))
    s = apply_sim3_to_keyframe(kf, S)
    Xs = X @ S[:3, :3].T + S[:3, 3]
    assert abs(s - 1.7) < 1e-12
    assert np.allclose(_proj(kf.T_cw, Xs), _proj(T, X))   # the image of the moved scene is unchanged


def test_ba_worker_process_gives_the_in_process_solution():
    from vbm.slam.optimizer import BAWorker, build_problem, solve_problem
    rng = np.random.default_rng(0)
    X = _scene(200)
    m = Map()
    ids = m.add_points(X + rng.normal(0, 0.02, X.shape), np.zeros((len(X), 32), np.uint8),
                       np.zeros((len(X), 3), np.uint8))
    for k in range(4):
        T = se3_exp(np.array([-0.15 * k, 0, 0, 0, 0.01 * k, 0]))
        kf = m.new_keyframe(k, 0.0, se3_exp(np.r_[rng.normal(0, 0.01, 3), 0, 0, 0]) @ T if k > 1 else T)
        m.add_observations(kf, ids, _proj(T, X))
    pb = build_problem(m, [0, 1, 2, 3], 450, 450, 320, 240, 640, 480, fixed_kfs=[0, 1], min_fixed=2)
    local = solve_problem(pb)
    w = BAWorker()
    try:
        w.submit(pb)
        got_pb, remote = w.collect()
    finally:
        w.close()
    assert got_pb is pb
    assert np.array_equal(local.T_cw, remote.T_cw) and np.array_equal(local.xyz, remote.xyz)
    assert remote.final_cost < remote.initial_cost
    assert remote.iterations == local.iterations >= 1


def test_ba_worker_solve_waits_for_the_same_solution_and_counts_the_childs_cpu():
    """``BAWorker.solve`` (the offline refinement's global BA in the child, this process's GIL free
    meanwhile): the in-process solution to the bit, its iterations, the child's solve CPU in ``cpu_s``."""
    from vbm.slam.optimizer import BAWorker, build_problem, solve_problem
    rng = np.random.default_rng(1)
    X = _scene(300)
    m = Map()
    ids = m.add_points(X + rng.normal(0, 0.02, X.shape), np.zeros((len(X), 32), np.uint8),
                       np.zeros((len(X), 3), np.uint8))
    for k in range(5):
        T = se3_exp(np.array([-0.12 * k, 0.02 * k, 0, 0, 0.01 * k, 0]))
        kf = m.new_keyframe(k, 0.0, se3_exp(np.r_[rng.normal(0, 0.01, 3), 0, 0, 0]) @ T if k > 1 else T)
        m.add_observations(kf, ids, _proj(T, X))
    pb = build_problem(m, [0, 1, 2, 3, 4], 450, 450, 320, 240, 640, 480, fixed_kfs=[0, 1], min_fixed=2)
    local = solve_problem(pb)
    w = BAWorker()
    try:
        remote = w.solve(pb)
        assert w.pending is None
        again = w.solve(pb)
    finally:
        w.close()
    for r in (remote, again):
        assert np.array_equal(local.T_cw, r.T_cw) and np.array_equal(local.xyz, r.xyz)
        assert r.iterations == local.iterations and r.final_cost == local.final_cost
    assert w.cpu_s > 0.0


def test_frontend_mask_hides_overlay_and_checks_size():
    from vbm.errors import InputError
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    cam = default_camera()
    cfg = default_config()["frontend"]
    img = PlanarClip(cam, survey_path(1)).render(0)
    mask = np.full((480, 640), 255, np.uint8)
    mask[400:, :300] = 0          # a burnt-in timestamp box
    fe = Frontend(cam, cfg, mask)
    px, desc = fe.detect(fe.preprocess(img))
    assert len(px) > 300 and len(desc) == len(px)
    assert not np.any((px[:, 1] >= 400) & (px[:, 0] < 300))
    with pytest.raises(InputError):
        Frontend(cam, cfg, np.zeros((100, 100), np.uint8))
    with pytest.raises(InputError):
        fe.preprocess(np.zeros((240, 320, 3), np.uint8))


def test_frontend_detect_descriptors_are_those_orb_computes_for_the_kept_keypoints():
    """Frontend.detect takes keypoints and descriptors from one detectAndCompute pass and keeps the
    bucketed subset: detect() finds the same keypoints, and compute() on a subset (the pyramid built
    again for it) gives those rows' descriptors, masked or not; detect() returns such rows."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    cam = default_camera()
    cfg = default_config()["frontend"]
    mask = np.full((480, 640), 255, np.uint8)
    mask[:120, 500:] = 0
    for m in (None, mask):
        fe = Frontend(cam, cfg, m)
        g = fe.preprocess(PlanarClip(cam, survey_path(3)).render(2))
        kps, desc = fe.orb.detectAndCompute(g, fe.mask)
        det = fe.orb.detect(g, fe.mask)
        assert [(k.pt, k.octave, k.angle) for k in det] == [(k.pt, k.octave, k.angle) for k in kps]
        sub = list(range(0, len(kps), 3))
        kept, ref = fe.orb.compute(g, [det[i] for i in sub])
        assert len(kept) == len(sub) and np.array_equal(ref, desc[sub])
        px, d = fe.detect(g)
        assert 300 < len(px) <= fe.n_features and d.shape == (len(px), 32)
        rows = {(k.pt, bytes(desc[i])) for i, k in enumerate(kps)}
        assert all((tuple(np.float32(p).tolist()), bytes(r)) in rows for p, r in zip(px, d))


def _frames_with_a_timestamp(n: int = 100, every: int = 5) -> list[np.ndarray]:
    """Survey frames (BGR) with a white date/time line burnt in at the bottom, like a camera's overlay."""
    import cv2

    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    clip = PlanarClip(default_camera(), survey_path(n))
    frames = []
    for i in range(0, n, every):
        img = clip.render(i)
        cv2.putText(img, f"2020-07-01 08:00:{i // 30:02d}.{(i * 33) % 1000:03d}", (5, 470),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        frames.append(img)
    return frames


def test_static_overlay_is_found_and_masked():
    import cv2

    from vbm.slam.frontend import detect_static_overlay
    grays = [cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) for img in _frames_with_a_timestamp()]
    m = detect_static_overlay(grays, 15, 0.2, 6, 0.5)
    assert m is not None
    ys, xs = np.nonzero(m == 0)
    assert ys.min() >= 440 and xs.max() < 330          # only the text line is hidden ...
    assert (m[455:472, 5:230] == 0).mean() > 0.95     # ... and all of it, changing digits included
    # a still camera: everything is static, nothing can be told apart
    assert detect_static_overlay([grays[0]] * 5, 15, 0.2, 6, 0.5) is None


def test_static_overlay_is_found_in_hazy_low_contrast_frames():
    """In turbid water most of a frame varies by less than max_range while the seabed moves;
    that is not a still camera, and the timestamp must still be hidden."""
    import cv2

    from vbm.slam.frontend import detect_static_overlay
    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    clip = PlanarClip(default_camera(), survey_path(100), noise=0.5)
    grays = []
    for i in range(0, 100, 5):
        img = (clip.render(i).astype(np.float32) * 0.08 + 180).astype(np.uint8)   # haze: ~1/12 of the contrast
        cv2.putText(img, f"2020-07-01 08:00:{i // 30:02d}.{(i * 33) % 1000:03d}", (5, 470),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
        grays.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    stack = np.stack(grays)
    assert np.mean(stack.max(0) - stack.min(0) <= 15) > 0.5          # most pixels look "static"
    m = detect_static_overlay(grays, 15, 0.2, 6, 0.5)
    assert m is not None
    ys, xs = np.nonzero(m == 0)
    assert ys.min() >= 440 and xs.max() < 330 and (m[455:472, 5:230] == 0).mean() > 0.95


def test_pixel_noise_tolerances_are_not_scaled_below_the_reference_width():
    from vbm.config import load_config
    from vbm.slam.processing import scale_pixel_settings
    cfg = load_config("track")
    small, big = scale_pixel_settings(cfg, 0.5), scale_pixel_settings(cfg, 1.5)
    for section, key in (("tracking", "ransac_px"), ("tracking", "outlier_px"), ("loop_closing", "sim3_px"),
                         ("mapping", "ba_outlier_px")):
        assert small[section][key] == cfg[section][key]                 # noise: never tighter
        assert big[section][key] == cfg[section][key]                   # nor looser (pixel_noise_max_scale 1)
        loose = scale_pixel_settings({**cfg, "frontend": {**cfg["frontend"], "pixel_noise_max_scale": 2.0}}, 1.5)
        assert loose[section][key] == pytest.approx(1.5 * cfg[section][key])
    for section, key in (("wide_baseline", "search_radius_px"), ("initializer", "min_flow_px")):
        assert small[section][key] == pytest.approx(0.5 * cfg[section][key])   # windows: both ways
        assert big[section][key] == pytest.approx(1.5 * cfg[section][key])


def test_keyframe_refinement_removes_accumulated_klt_drift():
    """A feature whose chained KLT position has drifted 0.8 px is put back where the keyframe's
    patch is, to a small fraction of a pixel; a refinement that would jump too far is refused."""
    import cv2

    from vbm.slam.tracking import KLT

    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
    anchor = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    shift = np.array([7.3, -4.6])                        # the scene moved by this since the keyframe
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    cur = cv2.warpAffine(anchor, M, (640, 480), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    a_px = np.column_stack([rng.uniform(100, 540, 50), rng.uniform(100, 380, 50)]).astype(np.float32)
    truth = a_px + shift
    drift = rng.normal(size=(50, 2))
    drift = 0.8 * drift / np.linalg.norm(drift, axis=1, keepdims=True)
    chained = (truth + drift).astype(np.float32)
    klt = KLT(default_config()["klt"])
    out = klt.refine(anchor, cur, a_px, chained, max_shift_px=2.0)
    err = np.linalg.norm(out - truth, axis=1)
    assert np.median(err) < 0.05 and err.max() < 0.2
    far = (truth + 3.0).astype(np.float32)              # a 4.2 px jump is not a drift correction
    assert np.array_equal(klt.refine(anchor, cur, a_px, far, max_shift_px=2.0), far)


def test_klt_split_over_a_helper_thread_gives_the_same_tracks(monkeypatch):
    """A frame's KLT with ``klt.split_points`` or more points runs half of them in a helper
    thread (the tracking thread is the frame loop's critical path): positions, and which points
    are kept, are those of one call over all of them, to the bit, with and without a guess; a
    helper that cannot start in time is not waited for."""
    import threading

    import cv2

    import vbm.slam.tracking as tracking
    from vbm.slam.tracking import KLT

    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 1.5)
    prev = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    M = np.float32([[1.01, 0.02, 5.2], [-0.02, 1.01, -3.1]])
    cur = cv2.warpAffine(prev, M, (640, 480), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    pts = np.column_stack([rng.uniform(-20, 660, 701), rng.uniform(-20, 500, 701)]).astype(np.float32)
    guess = (pts + [5.0, -3.0]).astype(np.float32)      # some start outside the image: lost points too
    cfg = default_config()["klt"]
    one = KLT({**cfg, "split_points": 0})
    split = KLT({**cfg, "split_points": 300})
    lk = cv2.calcOpticalFlowPyrLK
    helper_in, sync, seen = threading.Event(), [True], set()

    def traced(*a, **k):
        # on a loaded machine the helper may start late: here this thread waits for it (the
        # fall-back when it does not start is tested below, deterministically)
        name = threading.current_thread().name
        seen.add(name)
        if name.startswith("vbm-klt"):
            helper_in.set()
        elif sync[0] and len(a[2]) == len(pts) // 2:   # this thread's half of a split call
            assert helper_in.wait(10.0)
            helper_in.clear()
        return lk(*a, **k)

    monkeypatch.setattr(tracking, "_LATE", np.inf)
    monkeypatch.setattr(cv2, "calcOpticalFlowPyrLK", traced)
    try:
        for g in (None, guess):
            p1, ok1 = one.track(prev, cur, pts, g)
            p2, ok2 = split.track(prev, cur, pts, g)
            assert np.array_equal(ok1, ok2) and 50 < ok1.sum() < len(pts)
            assert np.array_equal(p1[ok1], p2[ok2])
        assert split.n_split == 2 and one.n_split == 0 and any(n.startswith("vbm-klt") for n in seen)
        small = split.track(prev, cur, pts[:299], None)          # below split_points: one call
        assert split.n_split == 2 and np.array_equal(small[1], one.track(prev, cur, pts[:299], None)[1])
        # a helper that cannot start (its thread held by another task here; a busy core in a run)
        # is not waited for: this thread takes its half back, and the next calls run whole
        sync[0] = False
        hold = threading.Event()
        split._pool.submit(hold.wait, 10.0)
        try:
            p3, ok3 = split.track(prev, cur, pts, guess)
        finally:
            hold.set()
        assert split.n_late == 1 and split.n_split == 2
        assert np.array_equal(ok3, ok2) and np.array_equal(p3[ok3], p2[ok2])
        split.track(prev, cur, pts, guess)
        assert split.n_split == 2 and split._skip == tracking._BACKOFF - 1
    finally:
        split.close()


def test_windowed_global_ba_recovers_poses_like_the_full_one():
    """Global BA of a 14-keyframe strip in windows of 6 (the bounded-memory path of long dives)
    pulls keyframes perturbed by ~17 mm back to within a few mm of the truth. It is a block
    coordinate descent, so it converges less far than one BA over all of them (measured here:
    4.1 mm with one sweep, 2.4 mm with two, 0.8 mm for the full BA): the price of bounded memory."""
    from vbm.geometry.umeyama import umeyama_alignment
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import default_camera
    from vbm.slam.system import SlamSystem

    cam = default_camera()
    f = 0.5 * (cam.fx + cam.fy)
    rng = np.random.default_rng(4)
    X = rng.uniform([-1.5, -1.0, 3.0], [3.6, 1.0, 4.5], (1500, 3))
    poses = [se3_exp(np.array([-0.15 * k, 0.05 * np.sin(k), 0.05 * np.cos(k), 0, 0.01 * np.sin(k), 0]))
             for k in range(14)]
    errors = {}
    for name, n_max, sweeps in (("full", 100, 1), ("windows", 6, 1), ("windows2", 6, 2)):
        m = Map()
        ids = m.add_points(X + rng.normal(0, 0.01, X.shape), np.zeros((len(X), 32), np.uint8),
                           np.zeros((len(X), 3), np.uint8))
        r2 = np.random.default_rng(5)
        for k, T in enumerate(poses):
            Tn = T if k == 0 else se3_exp(np.r_[r2.normal(0, 0.01, 3), r2.normal(0, 0.003, 3)]) @ T
            kf = m.new_keyframe(k, k / 30, Tn)
            x = _proj(T, X)
            seen = np.all(np.abs(x) < [0.55, 0.4], axis=1)       # a strip: each point in a few views
            m.add_observations(kf, ids[seen], x[seen] + r2.normal(0, 0.3 / f, (int(seen.sum()), 2)))
        cfg = default_config()
        cfg["global_ba"]["max_keyframes"] = n_max
        cfg["global_ba"]["window_sweeps"] = sweeps
        s = SlamSystem(Frontend(cam, cfg["frontend"]), cfg)
        s.map, s.atlas.segment_first_kf = m, {0: 0}
        s.global_ba(0, 30)
        C = np.array([m.keyframes[k].T_wc[:3, 3] for k in range(14)])
        Ct = np.array([np.linalg.inv(T)[:3, 3] for T in poses])
        R, t, c = umeyama_alignment(C, Ct, with_scale=True)
        errors[name] = (np.sqrt(np.mean(np.sum(((c * C @ R.T) + t - Ct) ** 2, 1))), s.ba_stats["global"])
    assert errors["full"][1] == 1 and errors["windows"][1] >= 3 and errors["windows2"][1] == 2 * errors["windows"][1]
    assert errors["full"][0] < 1.5e-3
    assert errors["windows"][0] < 5e-3 and errors["windows2"][0] < 3.5e-3


def test_an_unused_ba_worker_is_ended_at_once_not_after_its_imports():
    """A run that fails in its set-up closes a child that never got a problem: killed, not waited
    for (it may still be importing); one that solved problems ends on the end message."""
    from vbm.slam.optimizer import BAWorker
    w = BAWorker()
    w.close()
    assert w._proc.returncode is not None and w._proc.returncode < 0   # killed
    w.close()   # twice is harmless (the run's ExitStack closes it again)


def test_closing_the_ba_worker_without_waiting_leaves_its_exit_to_a_later_close():
    """``close(wait=False)`` (track_video after its last BA): the end message is sent and the
    child's exit is not awaited; the run's final ``close()`` reaps it (exit code 0: it ended on the message)."""
    from vbm.slam.optimizer import BAWorker, build_problem
    X = _scene(60)
    m = Map()
    ids = m.add_points(X, np.zeros((len(X), 32), np.uint8), np.zeros((len(X), 3), np.uint8))
    for k in range(3):
        T = se3_exp(np.array([-0.15 * k, 0, 0, 0, 0, 0]))
        m.add_observations(m.new_keyframe(k, 0.0, T), ids, _proj(T, X))
    w = BAWorker()
    w.solve(build_problem(m, [0, 1, 2], 450, 450, 320, 240, 640, 480, fixed_kfs=[0, 1], min_fixed=2))
    w.close(wait=False)
    assert w._proc.returncode is None          # not reaped by this call
    w.close()
    assert w._proc.returncode == 0 and w._in.closed


def test_the_ba_worker_child_imports_the_optimizer_alone_not_the_tracker():
    """The local-BA child starts at every run (``BAWorker``): ``import vbm.slam.optimizer`` (its
    ``python -c`` line) loads neither the tracker's modules nor numba, only numpy and the map
    (``vbm.slam`` hands out ``track_video`` and co on first use)."""
    import subprocess
    import sys

    code = ("import sys; import vbm.slam.optimizer; "
            "print(sorted(m for m in ('numba', 'cv2', 'vbm.slam.run', 'vbm.slam.system', 'vbm.camera') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
    import vbm.slam
    assert vbm.slam.track_video.__module__ == "vbm.slam.run" and callable(vbm.slam.default_config)
    with pytest.raises(AttributeError):
        vbm.slam.no_such_name


def test_ba_worker_pipe_carries_no_pickle():
    """The local-BA child reads and writes .npy arrays only (issue 18): nothing executable crosses."""
    import inspect

    from vbm.slam import optimizer

    src = inspect.getsource(optimizer)
    assert "pickle" not in src.replace("allow_pickle=False", "")


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 3000), st.integers(0, 2 ** 32 - 1))
def test_frontend_medians_equal_numpys(n, seed):
    """The adaptive CLAHE's medians (partition, uint8 histogram) are np.median's, odd and even sizes."""
    from vbm.slam.frontend import _median, _median_u8
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, n).astype(np.uint8)
    assert _median_u8(a) == float(np.median(a))
    x = rng.normal(0, 3, n).astype(np.float32)
    assert _median(x) == pytest.approx(float(np.median(x)), abs=1e-6)


def test_tracks_stay_one_length_when_interrupted_mid_append(monkeypatch):
    """A Ctrl-C / SIGTERM inside Tracks.append leaves every column the same length (the save after
    an interrupt indexes them all with one mask; a half-done append broke it in a clean-clone CI)."""
    from vbm.slam import tracking
    from vbm.slam.tracking import Tracks

    tr = Tracks()
    tr.append(np.zeros((5, 2)), np.arange(5), 0, np.zeros((5, 2)), np.zeros((5, 32), np.uint8),
              np.zeros((5, 3), np.uint8))
    calls, real = {"n": 0}, np.concatenate

    def interrupt_on_the_fourth(*a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(tracking.np, "concatenate", interrupt_on_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        tr.append(np.ones((2, 2)), np.arange(2), 1, np.ones((2, 2)), np.ones((2, 32), np.uint8),
                  np.ones((2, 3), np.uint8))
    monkeypatch.undo()
    lengths = {name: len(getattr(tr, name)) for name in Tracks._COLUMNS}
    assert set(lengths.values()) == {5}, lengths
    tr.keep(tr.pid >= 0)    # what the save does
    assert len(tr) == 5


def test_auto_mask_covers_the_same_region_at_any_input_size():
    """The pre-pass searches full-size frames; its dilate_px margin is a processing-size setting,
    so on frames twice the size it must be twice as wide (it was not: a quarter of it at 4K)."""
    import cv2

    from vbm.config import load_config
    from vbm.slam.run import _auto_mask

    class Frames(list):
        expected_frames = 20

    small = _frames_with_a_timestamp()
    big = [cv2.resize(im, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST) for im in small]
    wrap = lambda ims: Frames(type("F", (), {"image": im}) for im in ims)   # noqa: E731
    am = {**load_config("track")["frontend"]["auto_mask"], "frames": 20, "every": 1}
    m1, _ = _auto_mask(wrap(small), am, 1.0)
    m2, _ = _auto_mask(wrap(big), am, 2.0)
    assert m1 is not None and m2 is not None
    down = cv2.resize(m2, (m1.shape[1], m1.shape[0]), interpolation=cv2.INTER_NEAREST)
    assert np.mean(down != m1) < 5e-4    # the same pixels hidden at either size (0.0029 with an unscaled margin)


def test_keyframe_orb_started_on_a_guess_changes_no_trajectory(monkeypatch):
    """``keyframes.orb_ahead``: a frame that will likely be a keyframe has its ORB extraction
    started before it is tracked (in the ORB thread, beside its KLT and pose); a guess that was
    wrong is dropped. Keyframes, points and every frame's pose are those of the extraction made
    after the keyframe decision, to the bit, and most keyframes were guessed."""
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.frontend import Frontend
    from vbm.slam.processing import scale_pixel_settings
    from vbm.slam.synthetic import PlanarClip, survey_path
    from vbm.slam.system import SlamSystem

    guessed: list[int] = []
    likely = SlamSystem._orb_if_keyframe_likely

    def recording(self, index, timestamp, gray):
        before = self._orb_pending
        likely(self, index, timestamp, gray)
        if self._orb_pending is not before:
            guessed.append(index)
    monkeypatch.setattr(SlamSystem, "_orb_if_keyframe_likely", recording)
    cam = PinholeCamera(320, 240, 228.5, 228.5, 159.5, 119.5)
    clip = PlanarClip(cam, survey_path(60, speed=0.008), texture_size=1024)
    out = []
    for ahead in (False, True):
        cfg = scale_pixel_settings(default_config(), 0.5)
        cfg["mapping"]["async_ba"] = False
        cfg["keyframes"]["orb_ahead"] = ahead
        guessed.clear()
        slam = SlamSystem(Frontend(cam, cfg["frontend"]), cfg, None)
        for fr in clip:
            slam.process(fr.index, fr.timestamp, fr.image)
        slam.finish()
        kfs = sorted(r.index for r in slam.records if r.keyframe)
        out.append((list(guessed), kfs, [r.T_c_ref for r in slam.records], slam.map.xyz[: slam.map.n_points].copy()))
    (g0, k0, T0, x0), (g1, k1, T1, x1) = out
    assert g0 == [] and k0 == k1 and len(k1) >= 4
    hits = set(g1) & set(k1)
    assert len(hits) >= len(k1) // 2, (g1, k1)
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(T0, T1))
    assert np.array_equal(x0, x1)
