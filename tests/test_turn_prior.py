"""The rotation prior for thin KLT poses at low frame rates (wide_baseline.max_turn_deg / turn_prior_deg)."""
import cv2
import numpy as np

from vbm.geometry.lie import make_pose, rotation_angle
from vbm.slam.tracking import estimate_pose, pose_with_rotation_prior, project


def rotation_angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.degrees(rotation_angle(T_a[:3, :3] @ T_b[:3, :3].T)))


CFG = {"min_inliers": 15, "outlier_px": 2.5, "max_outlier_px": 2.5}
F = 500.0


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) * np.deg2rad(deg))[0]


def _scene(xn_lo, xn_hi, n, rng, noise=0.5, bad=20.0):
    """Seabed points 1.26 m below a camera looking down, seen by T_true in the window [lo, hi] of
    normalised coordinates; returns (X, xn with ``noise`` px noise and 4 tracks ``bad`` px off, T_true)."""
    T_true = make_pose(_rot([0.3, 1.0, 0.2], 3.0), np.array([0.05, -0.40, 0.02]))
    xn = rng.uniform(xn_lo, xn_hi, (n, 2))
    Rt, tt = T_true[:3, :3], T_true[:3, 3]
    # back-project onto the plane z_world = 1.26 (camera frame of the identity pose)
    C = -Rt.T @ tt
    d = (np.c_[xn, np.ones(n)]) @ Rt          # rays in world, Rt.T @ ray
    s = (1.26 - C[2]) / d[:, 2]
    X = C + s[:, None] * d
    obs, _ = project(T_true, X)
    obs = obs + rng.normal(0, noise / F, obs.shape)
    obs[:4, 1] += bad / F                     # wrong KLT tracks
    return X, obs, T_true


def test_a_strip_of_overlap_takes_its_unobservable_turn_from_the_prior():
    rng = np.random.default_rng(1)
    # a strip 100 x 5 px at the bottom edge (f 500 px), 1 px noise, 4 tracks 6 px off
    X, xn, T_true = _scene([0.0, 0.47], [0.2, 0.48], 60, rng, noise=1.0, bad=6.0)
    T_prior = make_pose(_rot([1.0, 0.0, 0.0], 2.4) @ T_true[:3, :3], T_true[:3, 3])
    pnp = estimate_pose(X, xn, T_prior, F, {**CFG, "ransac_px": 2.5, "ransac_iterations": 200,
                                           "refine_iterations": 20})
    assert pnp.ok and rotation_angle_deg(pnp.T_cw, T_true) > 8.0     # the degenerate PnP turns far off
    est = pose_with_rotation_prior(X, xn, pnp.T_cw, T_prior, F, 2.0, CFG)
    assert est.ok and est.n_inliers >= 50
    assert rotation_angle_deg(est.T_cw, T_true) < 2.5


def test_points_over_the_whole_image_outweigh_a_wrong_prior():
    rng = np.random.default_rng(4)
    X, xn, T_true = _scene([-0.6, -0.45], [0.6, 0.45], 60, rng)
    T_prior = make_pose(_rot([0.0, 0.0, 1.0], 10.0) @ T_true[:3, :3], T_true[:3, 3])
    est = pose_with_rotation_prior(X, xn, T_prior, T_prior, F, 2.0, CFG)
    assert est.ok
    assert rotation_angle_deg(est.T_cw, T_true) < 0.3
    assert rotation_angle_deg(est.T_cw, T_prior) > 9.0
