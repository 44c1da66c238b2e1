"""Frame-to-frame chaining (vbm.slam.chain): a low-rate frame that shares too few map points for
PnP is posed from the last keyframe by the essential matrix, scaled by the keyframe's map depths."""
from __future__ import annotations

import numpy as np

from vbm.slam import default_config
from vbm.slam.chain import ChainResult, chain_from_keyframe
from vbm.slam.frontend import Frontend
from vbm.slam.map import Map
from vbm.slam.synthetic import PlanarClip, default_camera, look_down_pose


def _on_seabed(T_wc: np.ndarray, xn: np.ndarray) -> np.ndarray:
    """Where the rays of normalised points ``xn`` of camera ``T_wc`` meet the seabed plane z = 0."""
    d = (T_wc[:3, :3] @ np.c_[xn, np.ones(len(xn))].T).T
    c = T_wc[:3, 3]
    return c + (-c[2] / d[:, 2])[:, None] * d


def _sees(T_wc: np.ndarray, X: np.ndarray, cam) -> np.ndarray:
    Xc = (np.linalg.inv(T_wc) @ np.c_[X, np.ones(len(X))].T).T[:, :3]
    u = cam.K[0, 0] * Xc[:, 0] / Xc[:, 2] + cam.K[0, 2]
    v = cam.K[1, 1] * Xc[:, 1] / Xc[:, 2] + cam.K[1, 2]
    w, h = cam.image_size
    return (Xc[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def test_a_low_pass_frame_is_chained_where_pnp_has_too_few_points():
    """Three stills 0.6 m apart 1 m above the seabed (~57 % overlap with the next, ~14 % with the
    one after): the keyframe's map points are those it shares with the still before it, and fewer
    of them than PnP asks (wide_baseline.min_inliers) fall in the third still. Chained from the
    keyframe it is placed within 1 % of the step, at the map's scale."""
    cam = default_camera()
    cfg = default_config()
    wc = cfg["wide_baseline"]
    fe = Frontend(cam, cfg["frontend"])
    T = np.array([look_down_pose(-1.0 + 0.6 * i, 0.05 * i, 1.0 + 0.03 * i, yaw=0.04 * i, roll=0.02 * i)
                  for i in range(3)])
    clip = PlanarClip(cam, T, fps=1.0)
    px1, d1 = fe.detect(fe.preprocess(clip.render(1)), wide=True)
    px2, d2 = fe.detect(fe.preprocess(clip.render(2)), wide=True)
    xn1 = fe.normalize(px1)
    X1 = _on_seabed(T[1], xn1)
    # the map as a pair restart leaves it: points where the keyframe overlaps the still before it,
    # ~100 of its keypoints (the ratio matches that triangulated: 80-160 on the 1 fps survey)
    in0 = np.flatnonzero(_sees(T[0], X1, cam))
    pts = in0[np.linspace(0, len(in0) - 1, min(len(in0), 100)).astype(int)]
    m = Map()
    kf = m.new_keyframe(1, 1.0, np.linalg.inv(T[1]))
    pids = m.add_points(X1[pts], d1[pts], np.zeros((len(pts), 3), np.uint8))
    m.add_observations(kf, pids, xn1[pts])
    kp_pid = np.full(len(px1), -1, np.int64)
    kp_pid[pts] = pids
    kf.kp_xn, kf.desc, kf.kp_pid = xn1.astype(np.float32), d1, kp_pid
    shared = int(_sees(T[2], X1[pts], cam).sum())
    assert shared < int(wc["min_inliers"]), shared       # what PnP against the map would have
    r = chain_from_keyframe(m, fe, kf, px2, d2, m.local_points([kf.id]), wc, cfg["tracking"], cfg["initializer"])
    assert isinstance(r, ChainResult), r
    T_wc = np.linalg.inv(r.est.T_cw)
    step = np.linalg.norm(T[2][:3, 3] - T[1][:3, 3])
    assert np.linalg.norm(T_wc[:3, 3] - T[2][:3, 3]) < 0.01 * step, (T_wc[:3, 3], T[2][:3, 3])
    assert r.n_shared >= int(wc["chain"]["min_depth_pairs"])
    assert len(r.new_kp) > 50          # the two views' other matches: candidates for new points
    # no depth pairs (the keyframe's map points all outside the third still): refused, not guessed
    far = np.flatnonzero(~_sees(T[2], X1[pts], cam))
    m2 = Map()
    kf2 = m2.new_keyframe(1, 1.0, np.linalg.inv(T[1]))
    p2 = m2.add_points(X1[pts[far]], d1[pts[far]], np.zeros((len(far), 3), np.uint8))
    m2.add_observations(kf2, p2, xn1[pts[far]])
    kp2 = np.full(len(px1), -1, np.int64)
    kp2[pts[far]] = p2
    kf2.kp_xn, kf2.desc, kf2.kp_pid = xn1.astype(np.float32), d1, kp2
    r2 = chain_from_keyframe(m2, fe, kf2, px2, d2, m2.local_points([kf2.id]), wc, cfg["tracking"], cfg["initializer"])
    assert r2 == "shared points", r2
