"""Flat-port calibration and model choice on synthetic corner observations: board corners projected
through a known camera (exact refraction) with Gaussian pixel noise, so the truth is known."""
from __future__ import annotations

import numpy as np
import pytest

from vbm.calibrate import Fitter
from vbm.calibrate.board import make_board
from vbm.calibrate.fit_central import fit_central
from vbm.calibrate.fit_flatport import HousingSpec, angles_from_normal, fit_flatport, normal_from_angles
from vbm.calibrate.model_choice import choose_model
from vbm.calibrate.synthetic import random_board_poses, synthetic_views
from vbm.camera import FlatPortCamera, FlatPortHousing, OpenCVCamera
from vbm.config import load_config

SIZE = (1280, 720)
N_WATER, N_GLASS, THICK = 1.340, 1.49, 0.008


def _true_camera(tilt_deg: tuple[float, float] = (2.0, -1.0), distance: float = 0.03) -> FlatPortCamera:
    lens = OpenCVCamera(*SIZE, 900.0, 900.0, 645.0, 355.0, -0.12, 0.03, 0.0, 0.0, 0.0)
    n = normal_from_angles(np.radians(tilt_deg[0]), np.radians(tilt_deg[1]))
    return FlatPortCamera(lens, FlatPortHousing(tuple(n), distance, THICK, 1.0, N_GLASS, N_WATER))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    true = _true_camera()
    water_board = make_board("9x6", "60mm")
    air_board = make_board("9x6", "25mm")
    water = synthetic_views(true, water_board, random_board_poses(true, water_board, 30, (0.4, 2.5), 45, rng),
                            0.15, rng, "water")
    air = synthetic_views(true.lens, air_board, random_board_poses(true.lens, air_board, 25, (0.25, 0.9), 45, rng),
                          0.15, rng, "air")
    return true, water_board, water, air_board, air


def test_flatport_with_in_air_lens_recovers_housing(scene) -> None:
    """Lens from in-air views, housing from water views: RMS ≤ 0.3 px, distance within 1 mm, tilt within 0.5°."""
    true, wb, water, ab, air = scene
    air_fit = fit_central(air, ab, "opencv", SIZE)
    assert air_fit.rms < 0.3
    housing = HousingSpec(THICK, 1.0, N_GLASS, N_WATER)
    f = fit_flatport(water, wb, SIZE, housing, lens=air_fit.camera)
    h = f.camera["housing"]
    assert f.rms <= 0.3
    # 0.15 px per axis: the RMS of the 2-vector is √2·0.15 ≈ 0.21; a fit cannot go far below it
    assert 0.18 < f.rms < 0.24
    assert abs(h["distance"] - true.housing.distance) < 1e-3
    assert _angle_deg(np.array(h["normal"]), true.housing.normal_array) < 0.5
    # the reported 1-sigma uncertainties are consistent with the actual errors (within 4 sigma)
    assert abs(h["distance"] - true.housing.distance) < 4 * f.std["distance"] + 1e-5
    a_true, b_true = angles_from_normal(true.housing.normal_array)
    assert abs(f.extra["alpha"] - a_true) < 4 * f.std["tilt_alpha"] + 1e-4
    # new boards (not used by the fit), their pose fitted with the calibrated camera: the same RMS.
    # (Raw camera-frame points are not comparable: a principal-point error is nearly a small
    # rotation of the camera, which the board poses absorb.)
    rng = np.random.default_rng(99)
    new = synthetic_views(true, wb, random_board_poses(true, wb, 6, (0.4, 2.5), 45, rng), 0.15, rng, "new")
    from vbm.calibrate.fit_central import rms_of
    from vbm.calibrate.fit_flatport import pose_flatport
    res = [pose_flatport(f.camera, wb.object_points()[v.ids], v.corners)[2] for v in new]
    assert rms_of(res)[0] < 0.3


def test_flatport_joint_with_air_views(scene) -> None:
    """Lens fitted from air and water views together (the default with --in-air)."""
    true, wb, water, ab, air = scene
    air_fit = fit_central(air, ab, "opencv", SIZE)
    f = fit_flatport(water, wb, SIZE, HousingSpec(THICK, 1.0, N_GLASS, N_WATER), air_views=air, air_fit=air_fit)
    h = f.camera["housing"]
    assert f.rms <= 0.3 and f.extra["joint_air_views"] == len(air)
    assert f.extra["air_rms"] < 0.3
    assert abs(h["distance"] - true.housing.distance) < 1e-3
    assert _angle_deg(np.array(h["normal"]), true.housing.normal_array) < 0.5
    assert abs(f.camera["fx"] - 900.0) < 1.0


def test_flatport_without_air_images(scene) -> None:
    """Lens and housing from the water views alone: the fit explains the data (RMS at the noise
    level) and the recovered error stays within the reported uncertainty."""
    true, wb, water, _, _ = scene
    f = fit_flatport(water, wb, SIZE, HousingSpec(THICK, 1.0, N_GLASS, N_WATER))
    central = fit_central(water, wb, "opencv", SIZE)
    assert f.rms <= 0.3
    assert f.rms < central.rms                      # refraction is not a radial distortion
    h = f.camera["housing"]
    assert abs(h["distance"] - true.housing.distance) < 4 * f.std["distance"]
    assert abs(f.camera["fx"] - 900.0) < 4 * f.std["fx"] + 0.5


def test_model_choice_picks_flatport_under_water(scene) -> None:
    """--model auto on water views: flat-port wins on held-out images, and the reason says so."""
    true, wb, water, ab, air = scene
    cfg = load_config("calibrate")
    air_fit = fit_central(air, ab, "opencv", SIZE)
    fitter = Fitter(wb, SIZE, cfg, housing=HousingSpec(THICK, 1.0, N_GLASS, N_WATER), lens_air=air_fit.camera,
                    n_views=12)
    fitter.air_mode = "fixed"
    choice, fits = choose_model(water[:12], ["opencv", "rational", "flatport"], fitter.fit, fitter.heldout,
                                folds=3, complexity=["opencv", "rational", "flatport"])
    scores = {s.model: s for s in choice.scores}
    assert choice.model == "flatport", choice.reason
    assert scores["flatport"].heldout_rms < scores["opencv"].heldout_rms
    assert "held-out" in choice.reason
    # held-out error is never below training error by much (they measure the same noise)
    for s in choice.scores:
        assert s.heldout_rms > 0.9 * s.train_rms


def test_model_choice_prefers_simple_model_in_air() -> None:
    """Views of an OpenCV lens in air: rational fits the training images at least as well, but the
    simpler opencv model wins on held-out error (or within the margin)."""
    rng = np.random.default_rng(11)
    lens = OpenCVCamera(*SIZE, 900.0, 900.0, 645.0, 355.0, -0.12, 0.03, 0.0, 0.0, 0.0)
    board = make_board("9x6", "25mm")
    views = synthetic_views(lens, board, random_board_poses(lens, board, 15, (0.25, 0.9), 45, rng), 0.2, rng)
    fitter = Fitter(board, SIZE, load_config("calibrate"))
    choice, _ = choose_model(views, ["pinhole", "opencv", "rational"], fitter.fit, fitter.heldout, folds=5,
                             complexity=["pinhole", "opencv", "rational"])
    s = {x.model: x for x in choice.scores}
    assert choice.model == "opencv", choice.reason
    assert s["rational"].train_rms <= s["opencv"].train_rms + 1e-9
    assert s["pinhole"].heldout_rms > 2 * s["opencv"].heldout_rms


@pytest.mark.parametrize("model", ["flatport", "fisheye"])
def test_stereo_rig_synthetic(model: str) -> None:
    """A known rig (8 cm baseline, 3° toe-in) is recovered from paired synthetic views, for a
    flat-port pair (least squares through the refraction) and a fisheye pair (cv2.fisheye)."""
    import cv2
    from vbm.calibrate.stereo import calibrate_stereo, pair_views
    from vbm.camera import FisheyeCamera
    from vbm.geometry.lie import so3_exp
    rng = np.random.default_rng(5)
    R = so3_exp(np.array([0.0, np.radians(-3.0), 0.0]))
    t = np.array([-0.08, 0.002, 0.001])
    if model == "flatport":
        left, right = _true_camera((1.0, 0.5), 0.02), _true_camera((-0.5, 1.0), 0.025)
        board = make_board("9x6", "60mm")
        dist = (0.6, 2.0)
    else:
        left = FisheyeCamera(*SIZE, 500.0, 500.0, 640.0, 360.0, 0.05, -0.01, 0.002, 0.0)
        right = FisheyeCamera(*SIZE, 505.0, 505.0, 635.0, 362.0, 0.04, -0.008, 0.001, 0.0)
        board = make_board("9x6", "25mm")
        dist = (0.25, 0.7)
    poses_l = random_board_poses(left, board, 40, dist, 35, rng)
    obj = board.object_points()
    keep_l, keep_r = [], []
    for rv, tv in poses_l:
        Rl = so3_exp(rv)
        Rr, tr = R @ Rl, R @ tv + t
        q, ok = right.project(obj @ Rr.T + tr)
        if ok.all() and right.in_image(q, 5).all():
            keep_l.append((rv, tv))
            keep_r.append((cv2.Rodrigues(Rr)[0].ravel(), tr))
        if len(keep_l) == 12:
            break
    assert len(keep_l) >= 8
    vl = synthetic_views(left, board, keep_l, 0.1, rng, "L")
    vr = synthetic_views(right, board, keep_r, 0.1, rng, "R")
    for i, (a, b) in enumerate(zip(vl, vr)):
        a.key = b.key = i
    pairs = pair_views(vl, vr, {v.name: v.key for v in vl}, {v.name: v.key for v in vr}, board)
    if model == "flatport":
        cams = (left.to_dict(), right.to_dict())
        # each camera's own board poses, perturbed (as a per-camera calibration would give them)
        pl = [(r + rng.normal(0, 1e-3, 3), tt + rng.normal(0, 1e-3, 3)) for r, tt in keep_l]
        pr = [(r + rng.normal(0, 1e-3, 3), tt + rng.normal(0, 1e-3, 3)) for r, tt in keep_r]
    else:
        fl = fit_central(vl, board, "fisheye", SIZE)
        fr = fit_central(vr, board, "fisheye", SIZE)
        cams = (fl.camera, fr.camera)
        pl, pr = list(zip(fl.rvecs, fl.tvecs)), list(zip(fr.rvecs, fr.tvecs))
    st = calibrate_stereo(pairs, board, cams[0], cams[1], pl, pr, SIZE)
    assert st.rms < 0.3
    assert st.baseline == pytest.approx(np.linalg.norm(t), rel=0.01)
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(st.R @ R.T)[0])) < 0.1
    assert np.linalg.norm(st.t - t) < 2e-3


def test_select_spread_drops_blur_and_spreads() -> None:
    """Video frame choice: blurred frames go, and a camera held still for 40 frames contributes
    one or two of them, not a dozen near-duplicates."""
    from vbm.calibrate.frames import select_spread
    rng = np.random.default_rng(2)
    lens = OpenCVCamera(*SIZE, 900.0, 900.0, 645.0, 355.0, -0.12, 0.03, 0.0, 0.0, 0.0)
    board = make_board("9x6", "25mm")
    diverse = random_board_poses(lens, board, 20, (0.25, 0.9), 40, rng)
    poses = [diverse[0]] * 40 + diverse[1:]
    views = synthetic_views(lens, board, poses, 0.1, rng)
    for i, v in enumerate(views):
        v.sharpness = 10.0 if i % 7 == 3 else 100.0 + i      # some frames blurred
        v.frame = i
    chosen, notes = select_spread(views, board, 12, {}, 0.5)
    assert len(chosen) == 12
    assert all(v.sharpness > 50 for v in chosen)
    assert any("blurred" in n for n in notes)
    assert [v.frame for v in chosen] == sorted(v.frame for v in chosen)
    assert sum(v.frame < 40 for v in chosen) <= 2
