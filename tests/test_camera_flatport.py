"""Flat-port refraction: round trips, reduction to the lens, Snell's law, reachability, fields."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vbm.camera import (GLASS_INDEX, WATER_INDEX, FisheyeCamera, FlatPortCamera, FlatPortHousing,
                        OpenCVCamera, PinholeCamera, RationalCamera, camera_from_dict)
from vbm.errors import ConfigError

W, H = 640, 480
F = 320 / math.tan(math.radians(37.5))  # 75° horizontal field of view


def lenses() -> dict[str, object]:
    return {
        "pinhole": PinholeCamera(W, H, F, F, 319.5, 239.5),
        "opencv": OpenCVCamera(W, H, F, F * 1.01, 322.0, 237.0, k1=-0.12, k2=0.03, p1=4e-4, p2=-3e-4, k3=-0.002),
        "rational": RationalCamera(W, H, F, F, 319.5, 239.5, k1=0.2, k2=-0.02, p1=5e-4, p2=-2e-4,
                                   k3=0.001, k4=0.35, k5=0.01, k6=0.001),
        "fisheye": FisheyeCamera(W, H, 400.0, 400.0, 320.5, 240.5, k1=0.05, k2=-0.01, k3=0.002, k4=-3e-4),
    }


def tilted(deg: float, azimuth_deg: float = 30.0) -> tuple[float, float, float]:
    t, a = math.radians(deg), math.radians(azimuth_deg)
    return (math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t))


HOUSINGS = {
    "square": FlatPortHousing(distance=0.03, thickness=0.005),
    "tilted": FlatPortHousing(normal=tilted(8.0), distance=0.01, thickness=0.008, n_glass=GLASS_INDEX["glass"],
                              n_water=WATER_INDEX["sea"]),
    "far_thin": FlatPortHousing(normal=tilted(2.0, -100), distance=0.06, thickness=0.002),
}


def image_pixels(step: int = 16) -> np.ndarray:
    u, v = np.meshgrid(np.arange(0, W, step, dtype=float), np.arange(0, H, step, dtype=float))
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])
    return np.vstack([np.column_stack([u.ravel(), v.ravel()]), corners])


@pytest.mark.parametrize("housing", list(HOUSINGS))
@pytest.mark.parametrize("lens", list(lenses()))
def test_round_trip_whole_image_all_depths(lens, housing):
    cam = FlatPortCamera(lenses()[lens], HOUSINGS[housing])
    assert not cam.is_central
    px = image_pixels(8)
    o, d, ok = cam.unproject_valid(px)
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    h = cam.housing
    # Origins lie on the outer glass surface.
    np.testing.assert_allclose(o @ h.normal_array, h.distance + h.thickness, atol=1e-12)
    for depth in (0.05, 0.1, 0.3, 1.0, 5.0, 20.0):
        q, valid = cam.project(o + depth * d)
        assert valid.all()
        np.testing.assert_allclose(q, px, atol=1e-6, rtol=0)


@settings(max_examples=60, deadline=None)
@given(lens=st.sampled_from(list(lenses())), tilt=st.floats(0.0, 25.0), az=st.floats(0, 360),
       distance=st.floats(0.0, 0.1), thickness=st.floats(0.0, 0.02), n_glass=st.floats(1.0, 1.9),
       n_water=st.floats(1.0, 1.5), u=st.floats(-0.5, W - 0.5), v=st.floats(-0.5, H - 0.5),
       depth=st.floats(0.05, 20.0))
def test_round_trip_property(lens, tilt, az, distance, thickness, n_glass, n_water, u, v, depth):
    cam = FlatPortCamera(lenses()[lens], FlatPortHousing(normal=tilted(tilt, az), distance=distance,
                                                         thickness=thickness, n_glass=n_glass, n_water=n_water))
    o, d, ok = cam.unproject_valid(np.array([[u, v]]))
    assert ok[0]  # water is denser than air: no total reflection for any ray that meets the port
    q, valid = cam.project(o + depth * d)
    assert valid[0]
    assert np.abs(q[0] - [u, v]).max() < 1e-6


@pytest.mark.parametrize("tilt", [0.0, 5.0, 20.0])
@pytest.mark.parametrize("lens", list(lenses()))
def test_equal_indices_reduce_to_the_lens(lens, tilt):
    L = lenses()[lens]
    for n in (1.0, 1.333, 1.7):
        cam = FlatPortCamera(L, FlatPortHousing(normal=tilted(tilt), distance=0.03, thickness=0.01,
                                                n_air=n, n_glass=n, n_water=n))
        px = image_pixels(16)
        _, d_lens = L.unproject(px)
        o, d = cam.unproject(px)
        np.testing.assert_allclose(d, d_lens, atol=1e-12)
        np.testing.assert_allclose(np.cross(o, d_lens), 0.0, atol=1e-12)  # origin on the lens ray
        P = d_lens * np.random.default_rng(3).uniform(0.05, 20.0, (len(px), 1))
        P = P[P @ cam.housing.normal_array > 0.04 + 1e-9]  # in the water, beyond the glass
        q, valid = cam.project(P)
        q_lens, valid_lens = L.project(P)
        assert valid.all() and valid_lens.all()
        np.testing.assert_allclose(q, q_lens, atol=1e-9, rtol=0)


def _sin_to_normal(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.cross(v, n), axis=1) / np.linalg.norm(v, axis=1)


@pytest.mark.parametrize("housing", list(HOUSINGS))
@pytest.mark.parametrize("lens", ["opencv", "fisheye"])
def test_snell_law_at_both_interfaces(lens, housing):
    """Rebuild the path from the lens ray and the returned water ray; check n1 sin θ1 = n2 sin θ2 and coplanarity."""
    L, h = lenses()[lens], HOUSINGS[housing]
    cam = FlatPortCamera(L, h)
    px = image_pixels(8)
    o, d_water = cam.unproject(px)
    _, d_air = L.unproject(px)
    n = h.normal_array
    p_inner = d_air * (h.distance / (d_air @ n))[:, None]
    d_glass = o - p_inner
    d_glass /= np.linalg.norm(d_glass, axis=1, keepdims=True)
    np.testing.assert_allclose(p_inner @ n, h.distance, atol=1e-12)
    s_air, s_glass, s_water = (_sin_to_normal(v, n) for v in (d_air, d_glass, d_water))
    assert s_air.max() > 0.5  # the test covers steep rays
    np.testing.assert_allclose(h.n_air * s_air, h.n_glass * s_glass, atol=1e-10)
    np.testing.assert_allclose(h.n_glass * s_glass, h.n_water * s_water, atol=1e-10)
    for a, b in ((d_air, d_glass), (d_glass, d_water)):
        np.testing.assert_allclose(np.cross(a, b) @ n, 0.0, atol=1e-12)  # coplanar
        assert np.all(a @ n > 0) and np.all(b @ n > 0)  # transmitted, not reflected


def test_unreachable_and_outside_points_are_invalid():
    L = lenses()["pinhole"]
    cam = FlatPortCamera(L, FlatPortHousing(distance=0.02, thickness=0.005))
    P = np.array([[0.0, 0.0, 0.01],     # inside the housing, between lens and glass
                  [0.0, 0.0, 0.024],    # inside the glass
                  [0.1, 0.0, -1.0],     # behind the camera
                  [0.0, 0.0, 1.0]])     # on the axis: valid
    px, valid = cam.project(P)
    assert valid.tolist() == [False, False, False, True]
    assert np.isnan(px[:3]).all() and np.allclose(px[3], [319.5, 239.5], atol=1e-9)
    # A port at the projection centre with no glass: the water ray cannot leave the normal by more
    # than asin(n_air/n_water) (critical angle), so points beyond it are out of reach.
    cam0 = FlatPortCamera(L, FlatPortHousing(distance=0.0, thickness=0.0, n_water=1.333))
    crit = math.asin(1 / 1.333)
    ang = np.array([0.5 * crit, 0.95 * crit, 1.05 * crit, 1.4])
    P = np.column_stack([np.sin(ang), np.zeros(4), np.cos(ang)]) * 2.0
    px, valid = cam0.project(P)
    assert valid.tolist() == [True, True, False, False] and np.isnan(px[2:]).all()
    # A lens whose distortion folds: refracted rays beyond its domain are invalid, not garbage.
    folded = FlatPortCamera(OpenCVCamera(W, H, 300, 300, 320, 240, k1=-0.4), FlatPortHousing(distance=0.02,
                                                                                            thickness=0.005))
    r = folded.lens.max_radius  # tan of the largest air angle
    s_max = r / math.hypot(1, r)
    water = math.asin(min(1.0, s_max / 1.333))
    ang = np.array([0.9 * water, 1.1 * water])
    px, valid = folded.project(np.column_stack([np.sin(ang), np.zeros(2), np.cos(ang)]) * 5.0)
    assert valid.tolist() == [True, False]


def test_total_internal_reflection_is_invalid():
    """Light from a denser medium inside (an oil-filled housing) into air-like water reflects at steep angles."""
    L = lenses()["pinhole"]
    cam = FlatPortCamera(L, FlatPortHousing(distance=0.01, thickness=0.005, n_air=1.6, n_glass=1.6, n_water=1.0))
    px = image_pixels(16)
    _, d_air = L.unproject(px)
    s_air = np.linalg.norm(d_air[:, :2], axis=1)
    o, d, ok = cam.unproject_valid(px)
    np.testing.assert_array_equal(ok, 1.6 * s_air < 1.0)
    assert (~ok).any() and ok.any() and np.isnan(d[~ok]).all()


@pytest.mark.parametrize("lens", list(lenses()))
def test_dict_round_trip(lens):
    cam = FlatPortCamera(lenses()[lens], HOUSINGS["tilted"])
    d = cam.to_dict()
    assert d["model"] == "flatport" and d["lens_model"] == lens and set(d["housing"]) == {
        "normal", "distance", "thickness", "n_air", "n_glass", "n_water"}
    again = camera_from_dict(d)
    assert isinstance(again, FlatPortCamera) and again.to_dict() == d
    P = np.array([[0.2, -0.1, 1.5]])
    np.testing.assert_array_equal(again.project(P)[0], cam.project(P)[0])


def test_housing_presets_by_name():
    d = FlatPortCamera(lenses()["pinhole"], HOUSINGS["square"]).to_dict()
    d["housing"]["n_water"] = "sea"
    d["housing"]["n_glass"] = "glass"
    cam = camera_from_dict(d)
    assert cam.housing.n_water == 1.340 and cam.housing.n_glass == 1.52


@pytest.mark.parametrize("path,value,field", [
    (("housing", "distance"), -0.01, "housing.distance"),
    (("housing", "thickness"), "thick", "housing.thickness"),
    (("housing", "normal"), [0, 0, -1], "housing.normal"),
    (("housing", "normal"), [0, 1], "housing.normal"),
    (("housing", "n_water"), "lake", "housing.n_water"),
    (("housing", "n_glass"), 0.5, "housing.n_glass"),
    (("housing", "depth"), 1.0, "housing.depth"),
    (("lens_model",), "flatport", "lens_model"),
    (("fx",), "abc", "fx"),
    (("k1",), [0.1], "k1"),
])
def test_from_dict_rejects_wrong_field(path, value, field):
    d = FlatPortCamera(lenses()["opencv"], HOUSINGS["square"]).to_dict()
    target = d
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    with pytest.raises(ConfigError) as e:
        camera_from_dict(d)
    assert e.value.field == field and f"'{field}'" in str(e.value)


def test_from_dict_missing_housing():
    d = FlatPortCamera(lenses()["opencv"], HOUSINGS["square"]).to_dict()
    del d["housing"]
    with pytest.raises(ConfigError, match="'housing'"):
        camera_from_dict(d)


def test_central_approximation():
    # All indices equal: the flat port is invisible and the fit recovers the lens exactly.
    L = lenses()["pinhole"]
    same = FlatPortCamera(L, FlatPortHousing(distance=0.03, thickness=0.005, n_air=1.0, n_glass=1.0, n_water=1.0))
    approx, rms = same.central_approximation(1.0)
    assert rms < 1e-6
    np.testing.assert_allclose([approx.fx, approx.fy, approx.cx, approx.cy], [L.fx, L.fy, L.cx, L.cy], atol=1e-5)
    # A real port: good at the fitted distance, worse away from it (refraction is not central).
    cam = FlatPortCamera(L, FlatPortHousing(distance=0.03, thickness=0.005))
    approx, rms = cam.central_approximation(1.0)
    assert rms < 0.05
    assert approx.fx > 1.25 * L.fx  # water magnifies by about n_water / n_air
    e_near = cam.approximation_errors(approx, 0.3)
    assert np.sqrt(np.mean(e_near ** 2)) > 20 * rms
    with pytest.raises(ConfigError, match="distance_m"):
        cam.central_approximation(-1.0)


def test_housing_presets_file():
    from vbm.camera.flatport import housing_preset, housing_presets

    presets = housing_presets()
    assert {"webcam_box_acrylic", "gopro_flat"} <= set(presets)
    web = housing_preset("webcam_box_acrylic")
    assert (web.distance, web.thickness, web.n_glass, web.n_water) == (0.010, 0.005, 1.49, 1.333)
    for housing in presets.values():
        cam = FlatPortCamera(lenses()["opencv"], housing)
        px = image_pixels(32)
        o, d, ok = cam.unproject_valid(px)
        q, valid = cam.project(o + 2.0 * d)
        assert ok.all() and valid.all() and np.abs(q - px).max() < 1e-6
    with pytest.raises(ConfigError, match="housing"):
        housing_preset("no_such_housing")
