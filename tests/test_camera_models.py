"""Central camera models against OpenCV, round trips over the whole image, validity, camera.yaml fields."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vbm.camera import (CAMERA_MODELS, FisheyeCamera, OpenCVCamera, PinholeCamera, RationalCamera,
                        StereoRig, camera_from_dict, camera_from_opencv)
from vbm.errors import ConfigError

W, H = 640, 480


def cameras() -> dict[str, object]:
    """One realistic camera per central model (webcam-like barrel distortion, a wide fisheye)."""
    return {
        "pinhole": PinholeCamera(W, H, 417.0, 419.0, 321.3, 238.2),
        "opencv": OpenCVCamera(W, H, 417.0, 419.0, 321.3, 238.2, k1=-0.28, k2=0.09, p1=1e-3, p2=-5e-4, k3=-0.01),
        "rational": RationalCamera(W, H, 417.0, 419.0, 321.3, 238.2, k1=0.2, k2=-0.02, p1=8e-4, p2=-6e-4,
                                   k3=0.001, k4=0.45, k5=0.01, k6=0.001),
        "fisheye": FisheyeCamera(W, H, 260.0, 261.0, 320.5, 240.5, k1=0.05, k2=-0.01, k3=0.002, k4=-3e-4),
    }


def image_pixels(cam, step: int = 16) -> np.ndarray:
    """A grid over the whole image plus its four extreme corners."""
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])
    return np.vstack([cam.pixel_grid(step), corners])


def random_points_in_view(rng: np.random.Generator, n: int, half_angle: float) -> np.ndarray:
    """Points at 0.05–20 m within ``half_angle`` of the optical axis."""
    th = rng.uniform(0, half_angle, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    return d * rng.uniform(0.05, 20.0, (n, 1))


@pytest.mark.parametrize("name", ["pinhole", "opencv", "rational"])
def test_project_matches_cv2(name):
    cam = cameras()[name]
    P = random_points_in_view(np.random.default_rng(1), 2000, np.radians(40))
    px, valid = cam.project(P)
    dist = getattr(cam, "dist_coeffs", np.zeros(5))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, dist)
    assert valid.all()
    np.testing.assert_allclose(px, ref[:, 0], atol=1e-9, rtol=0)


def test_fisheye_matches_cv2():
    cam = cameras()["fisheye"]
    P = random_points_in_view(np.random.default_rng(2), 2000, np.radians(80))
    px, valid = cam.project(P)
    ref, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    assert valid.all()
    np.testing.assert_allclose(px, ref[:, 0], atol=1e-9, rtol=0)
    und = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist_coeffs,
                                      criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16))
    ok = np.all(und[:, 0] > -1e5, axis=1)  # cv2.fisheye marks points it gives up on with -1e6
    assert ok.mean() > 0.8
    xy = cam.undistort(px)
    np.testing.assert_allclose(xy[ok], und[ok, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(cam.distort(xy), px, atol=1e-9, rtol=0)


@pytest.mark.parametrize("name", ["opencv", "rational"])
def test_undistort_matches_cv2_and_inverts_distort(name):
    cam = cameras()[name]
    px = image_pixels(cam, 8)
    xy = cam.undistort(px)
    assert np.all(np.isfinite(xy))
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist_coeffs,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-18))[:, 0]
    np.testing.assert_allclose(xy, ref, atol=1e-9, rtol=0)
    # distort(undistort(px)) == px: the Newton solution is exact, not just OpenCV-close.
    np.testing.assert_allclose(cam.distort(xy), px, atol=1e-9, rtol=0)


@pytest.mark.parametrize("name", list(cameras()))
def test_round_trip_whole_image_all_depths(name):
    cam = cameras()[name]
    px = image_pixels(cam, 8)
    o, d = cam.unproject(px)
    assert np.all(np.isfinite(d)) and np.all(o == 0)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    for depth in (0.05, 0.3, 1.0, 5.0, 20.0):
        q, valid = cam.project(o + depth * d)
        assert valid.all()
        np.testing.assert_allclose(q, px, atol=1e-6, rtol=0)


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(list(cameras())), u=st.floats(-0.5, W - 0.5), v=st.floats(-0.5, H - 0.5),
       depth=st.floats(0.05, 20.0))
def test_round_trip_property(name, u, v, depth):
    cam = cameras()[name]
    o, d = cam.unproject(np.array([[u, v]]))
    q, valid = cam.project(o + depth * d)
    assert valid[0]
    assert np.abs(q[0] - [u, v]).max() < 1e-6


def test_points_outside_domain_are_invalid_and_nan():
    cams = cameras()
    behind = np.array([[0.1, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 1.0, -1e-3]])
    for name in ("pinhole", "opencv", "rational"):
        px, valid = cams[name].project(behind)
        assert not valid.any() and np.isnan(px).all()
    # Strong barrel distortion folds back beyond max_radius: those points must be invalid.
    cam = OpenCVCamera(W, H, 300, 300, 320, 240, k1=-0.4)
    r_fold = cam.max_radius
    assert math.isclose(r_fold, math.sqrt(1 / (3 * 0.4)), rel_tol=1e-9)  # d/dr (r - 0.4 r³) = 0
    P = np.array([[0.9 * r_fold, 0, 1], [1.1 * r_fold, 0, 1], [0, 3 * r_fold, 1]])
    px, valid = cam.project(P)
    assert valid.tolist() == [True, False, False] and np.isnan(px[1:]).all()
    # A pixel beyond the largest distorted radius has no ray.
    far = np.array([[320 + 300 * 2.0, 240]])
    _, d, ok = cam.unproject_valid(far)
    assert not ok[0] and np.isnan(d).all()
    # Fisheye: valid beyond 90° up to its fold, invalid after it.
    fe = FisheyeCamera(W, H, 200, 200, 320, 240, k1=-0.05)
    tmax = fe.max_theta
    assert 1.5 < tmax < math.pi
    ang = np.array([0.5 * tmax, 0.99 * tmax, 1.01 * tmax])
    px, valid = fe.project(np.column_stack([np.sin(ang), np.zeros(3), np.cos(ang)]))
    assert valid.tolist() == [True, True, False]


@pytest.mark.parametrize("name", list(cameras()))
def test_dict_round_trip(name):
    cam = cameras()[name]
    d = cam.to_dict()
    assert d["model"] == name and CAMERA_MODELS[name] is type(cam)
    again = camera_from_dict(d)
    assert again.to_dict() == d
    np.testing.assert_array_equal(again.project(np.array([[0.1, 0.2, 1.0]]))[0],
                                  cam.project(np.array([[0.1, 0.2, 1.0]]))[0])


@pytest.mark.parametrize("field,value", [("fx", "abc"), ("fy", -3.0), ("width", 0), ("height", 12.5),
                                         ("k1", [1, 2]), ("cx", float("nan")), ("k_1", 0.1), ("model", "opencv5")])
def test_from_dict_rejects_wrong_field(field, value):
    d = cameras()["opencv"].to_dict()
    d[field] = value
    with pytest.raises(ConfigError) as e:
        camera_from_dict(d)
    assert e.value.field == field and field in str(e.value)


def test_from_dict_missing_field_and_defaults():
    d = cameras()["opencv"].to_dict()
    del d["fx"]
    with pytest.raises(ConfigError, match="'fx'"):
        camera_from_dict(d)
    cam = camera_from_dict({"model": "rational", "width": 10, "height": 8, "fx": 5, "fy": 5, "cx": 5, "cy": 4,
                            "k4": 0.1, "calibration": {"rms_px": 0.2}})
    assert cam.dist_coeffs.tolist() == [0, 0, 0, 0, 0, 0.1, 0, 0]


def test_camera_from_opencv():
    K = np.array([[400.0, 0, 320], [0, 401, 240], [0, 0, 1]])
    assert isinstance(camera_from_opencv(K, None, W, H), PinholeCamera)
    assert isinstance(camera_from_opencv(K, [0.1, 0, 0, 0], W, H), OpenCVCamera)
    c = camera_from_opencv(K, [0.1, 0.01, 0, 0, 0.001, 0.2, 0, 0, 0, 0, 0, 0], W, H)
    assert isinstance(c, RationalCamera) and c.k4 == 0.2
    f = camera_from_opencv(K, [0.01, 0, 0, 0], W, H, fisheye=True)
    assert isinstance(f, FisheyeCamera) and f.k1 == 0.01


def test_stereo_rig():
    cams = cameras()
    ang = 0.1
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([-0.12, 0.001, 0.002])
    rig = StereoRig(cams["opencv"], cams["pinhole"], R, t)
    X_l = np.array([0.3, -0.2, 2.0])
    np.testing.assert_allclose((rig.T_right_left @ np.append(X_l, 1))[:3], R @ X_l + t)
    np.testing.assert_allclose(rig.T_left_right @ rig.T_right_left, np.eye(4), atol=1e-15)
    assert math.isclose(rig.baseline, np.linalg.norm(t))
    again = StereoRig.from_dict(rig.to_dict())
    assert again.to_dict() == rig.to_dict()
    bad = rig.to_dict()
    bad["R"] = (2 * R).tolist()
    with pytest.raises(ConfigError, match="'R'"):
        StereoRig.from_dict(bad)
    bad = rig.to_dict()
    bad["left"]["fx"] = "x"
    with pytest.raises(ConfigError, match="left.fx"):
        StereoRig.from_dict(bad)


@settings(max_examples=40, deadline=None)
@given(k1=st.floats(-0.4, 0.4), k2=st.floats(-0.1, 0.1), p1=st.floats(-2e-3, 2e-3), p2=st.floats(-2e-3, 2e-3),
       k3=st.floats(-0.02, 0.02), k456=st.tuples(st.floats(0, 0.5), st.floats(-0.05, 0.05), st.floats(-0.01, 0.01)),
       rational=st.booleans(), seed=st.integers(0, 2**31))
def test_radtan_property_vs_cv2(k1, k2, p1, p2, k3, k456, rational, seed):
    """Any coefficients: projection equals cv2's, and undistort inverts it, inside the model's monotonic radius."""
    args = dict(k1=k1, k2=k2, p1=p1, p2=p2, k3=k3)
    cam = RationalCamera(W, H, 400, 410, 320, 240, **args, k4=k456[0], k5=k456[1], k6=k456[2]) if rational \
        else OpenCVCamera(W, H, 400, 410, 320, 240, **args)
    r_max = min(0.7 * cam.max_radius, 1.0)
    rng = np.random.default_rng(seed)
    r = r_max * np.sqrt(rng.uniform(0, 1, 200))
    a = rng.uniform(0, 2 * np.pi, 200)
    xy = np.column_stack([r * np.cos(a), r * np.sin(a)])
    P = np.column_stack([xy, np.ones(200)]) * rng.uniform(0.05, 20, (200, 1))
    px, valid = cam.project(P)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    assert valid.all()
    np.testing.assert_allclose(px, ref[:, 0], atol=1e-9, rtol=0)
    back = cam.undistort(px)
    # Tangential terms can fold the map slightly inside the radial limit; where Newton succeeds it is exact.
    ok = np.all(np.isfinite(back), axis=1)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(back[ok], xy[ok], atol=1e-9, rtol=0)
