"""SIFT-guided two-view initialisation of a low-overlap pair (``vbm.slam.sift_pair``)."""
from __future__ import annotations

import numpy as np

from vbm.geometry.lie import pose_inverse
from vbm.slam.frontend import Frontend
from vbm.slam.initializer import initialize
from vbm.slam.relocalizer import match_descriptors
from vbm.slam.run import default_config
from vbm.slam.sift_pair import SiftFeatures, initialize_by_sift
from vbm.slam.synthetic import PlanarClip, default_camera, look_down_pose


def test_a_turn_orb_cannot_initialise_is_initialised_by_sift():
    """Two stills 1.2 m apart at 1.5 m (40 % of the view shared), turned by 34°: ORB's ratio test over
    the whole image leaves the homography ambiguous; SIFT gives the motion, and ORB matched along its
    epipolar lines gives the points, at the true relative pose (up to scale)."""
    cfg = default_config()
    cam = default_camera()
    fe = Frontend(cam, cfg["frontend"], None, (640, 480))
    icfg = {**cfg["initializer"], "min_triangulated": int(cfg["wide_baseline"]["restart_min_triangulated"])}
    T_wc = np.array([look_down_pose(0.0, 0.0, 1.5), look_down_pose(1.2, 0.1, 1.4, yaw=0.6, roll=0.05)])
    clip = PlanarClip(cam, T_wc, fps=1.0)
    g = [fe.preprocess(clip.render(i)) for i in range(2)]
    (p1, d1), (p2, d2) = fe.detect(g[0], wide=True), fe.detect(g[1], wide=True)
    qi, ti = match_descriptors(d1, d2, float(cfg["wide_baseline"]["init_ratio"]), 64)
    assert not initialize(fe.normalize(p1[qi]), fe.normalize(p2[ti]), fe.f, icfg).ok    # what this guards
    s1, s2 = SiftFeatures(g[0], 2000), SiftFeatures(g[1], 2000)
    res, i1, i2 = initialize_by_sift(s1, s2, fe.normalize(s1.px), fe.normalize(s2.px), fe.normalize(p1), d1,
                                     fe.normalize(p2), d2, fe.f, icfg, cfg["registration"]["sift"])
    assert res.ok, res.reason
    assert res.n_good >= icfg["min_triangulated"] and len(i1) == len(i2) == len(res.good)
    T_true = pose_inverse(T_wc[1]) @ T_wc[0]          # view 1 -> view 2
    dR = res.T_cw[:3, :3] @ T_true[:3, :3].T
    assert np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1.0
    t, tt = res.T_cw[:3, 3], T_true[:3, 3]
    assert np.rad2deg(np.arccos(t @ tt / np.linalg.norm(t) / np.linalg.norm(tt))) < 3.0
    # the ORB points lie on the seabed at their true depths (view 1's median depth is 1 unit)
    X = res.X[res.good]
    z_true = 1.5 / np.median(X[:, 2])        # metres per unit, from the camera's height
    assert np.percentile(np.abs(X[:, 2] * z_true - 1.5), 90) < 0.1


def test_three_view_scale_from_the_strip_three_stills_share():
    """Three stills 0.8 m apart at 1.5 m: a and c share a fifth of the view. The old map's a-b pair and
    the new map's b-c pair (half its scale) give back the factor 2 from the SIFT tracks over the strip."""
    from vbm.slam.sift_pair import three_view_scale
    cfg = default_config()
    cam = default_camera()
    fe = Frontend(cam, cfg["frontend"], None, (640, 480))
    T_wc = np.array([look_down_pose(0.0, 0.0, 1.5), look_down_pose(0.8, 0.05, 1.45, yaw=0.2),
                     look_down_pose(1.6, 0.0, 1.5, yaw=0.5, roll=0.04)])
    clip = PlanarClip(cam, T_wc, fps=1.0)
    s = [SiftFeatures(fe.preprocess(clip.render(i)), 2000) for i in range(3)]
    x = [fe.normalize(f.px) for f in s]
    T_cw = [pose_inverse(T) for T in T_wc]
    T_ab = T_cw[0] @ T_wc[1]
    T_cb = T_cw[2] @ T_wc[1]
    T_cb[:3, 3] *= 0.5                                   # the new map's units: half the old map's
    got = three_view_scale(s[0], s[1], s[2], x[0], x[1], x[2], T_ab, T_cb, fe.f, cfg["registration"]["sift"])
    assert got is not None
    log_s, se, n = got
    assert n >= 8 and abs(np.exp(log_s) - 2.0) < 0.02 and se < 0.01, got
    # and a new map that is not the old one's continuation (c seen from elsewhere) gives none
    T_far = pose_inverse(look_down_pose(4.0, 3.0, 1.5)) @ T_wc[1]
    s_far = SiftFeatures(fe.preprocess(PlanarClip(cam, np.array([look_down_pose(1.6, 0.0, 1.5, yaw=0.5)]),
                                                   fps=1.0, seed=3).render(0)), 2000)
    assert three_view_scale(s[0], s[1], s_far, x[0], x[1], fe.normalize(s_far.px), T_ab, T_far, fe.f,
                            cfg["registration"]["sift"]) is None


def test_registration_places_a_frame_by_sift_from_its_two_posed_neighbours():
    """Records 0 and 1 posed in the map (true poses, metric), record 2 left over: ``sift_view`` takes
    the motion 1 -> 2 from SIFT and its scale from the tracks over 0, 1, 2, and puts the frame where
    the camera was (the map has no points here: the pose rests on the three views alone)."""
    from types import SimpleNamespace

    from vbm.slam.map import Map
    from vbm.slam.registration import _Registrar

    cfg = default_config()
    cam = default_camera()
    fe = Frontend(cam, cfg["frontend"], None, (640, 480))
    T_wc = np.array([look_down_pose(0.0, 0.0, 1.5), look_down_pose(0.8, 0.05, 1.45, yaw=0.2),
                     look_down_pose(1.6, 0.0, 1.5, yaw=0.5, roll=0.04)])
    T_cw = [pose_inverse(T) for T in T_wc]
    clip = PlanarClip(cam, T_wc, fps=1.0)
    grays = [fe.preprocess(clip.render(i)) for i in range(3)]
    m = Map()
    poses = []
    for k in range(2):
        kf = m.new_keyframe(k, float(k), T_cw[k], 0)
        px, desc = fe.detect(grays[k], wide=True)
        kf.kp_xn, kf.desc, kf.kp_pid = fe.normalize(px).astype(np.float32), desc, np.full(len(px), -1, np.int64)
        poses.append((T_cw[k], 0, kf.id))
    poses.append(None)
    slam = SimpleNamespace(map=m, cfg=cfg, fe=fe, events=[],
                           records=[SimpleNamespace(index=k, timestamp=float(k)) for k in range(3)])
    reg = _Registrar(slam, cfg["registration"])
    for k in range(3):
        s = SiftFeatures(grays[k], 2000)
        reg.sift[k] = (s, fe.normalize(s.px))
    px, desc = fe.detect(grays[2], wide=True)
    got = reg.sift_view(2, px, desc, poses)
    assert got is not None, dict(reg.sift_refused)
    assert got.how == "sift_view" and got.scale_from == "three views" and got.segment == 0
    C = pose_inverse(got.T_cw)[:3, 3]
    assert np.linalg.norm(C - T_wc[2][:3, 3]) < 0.03, C
    dR = got.T_cw[:3, :3] @ T_wc[2][:3, :3]
    assert np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.5
    # without the record beyond its neighbour (no third view) there is no scale: nothing is placed
    assert reg.sift_view(2, px, desc, [None, poses[1], None]) is None


def test_sift_matching_is_opencv_brute_force_knn_with_a_ratio_test():
    """``match_sift`` (nearest two by one matrix product a block of rows at a time) keeps exactly the
    matches OpenCV's brute-force 2-NN with Lowe's ratio and one-to-one would: descriptors of 300 points
    seen twice with noise, among 200 others, RootSIFT-normalised; a block of 64 rows changes nothing."""
    import cv2

    from vbm.slam.local_mapping import one_to_one
    from vbm.slam.sift_pair import match_sift
    rng = np.random.default_rng(3)

    def feats(desc: np.ndarray) -> SiftFeatures:
        s = SiftFeatures.__new__(SiftFeatures)
        desc = np.abs(desc)
        s.desc = np.sqrt(desc / desc.sum(1, keepdims=True)).astype(np.float32)
        s.px = rng.uniform(0, 640, (len(desc), 2))
        return s
    common = rng.gamma(0.5, 1.0, (300, 128))
    a = feats(np.r_[common + rng.normal(0, 0.05, common.shape), rng.gamma(0.5, 1.0, (200, 128))])
    b = feats(np.r_[rng.gamma(0.5, 1.0, (150, 128)), common + rng.normal(0, 0.05, common.shape)])
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.desc, b.desc, k=2)
    ok = [p for p in knn if p[0].distance < 0.8 * p[1].distance]
    want = one_to_one([p[0].queryIdx for p in ok], [p[0].trainIdx for p in ok], [p[0].distance for p in ok])
    for block in (1024, 64):
        got = match_sift(a, b, 0.8, block=block)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert len(want[0]) > 250 and np.all(want[1] == want[0] + 150)
