"""vbm simulate: rendered geometry matches the camera model, OpenCV finds the targets,
the image formation follows its formula, and the same seed gives the same bytes."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from vbm.errors import ConfigError, InputError
from vbm.simulate import generate_dataset, load_scenario
from vbm.simulate import scene as S
from vbm.simulate import textures as TX
from vbm.simulate.dataset import scenarios_dir
from vbm.simulate.render import Renderer
from vbm.simulate.scenarios import build
from vbm.simulate.trajectory import LOOK_DOWN, rot_x, rot_y, rot_z
from vbm.simulate.water import Medium, Sensor, load_water_presets


# A lighter basin for the end-to-end tests: coarser floor mesh and texture, few calibration views.
LIGHT_BASIN = {"extends": "basin", "duration_s": 1.0,
               "basin": {"floor_resolution": 0.004, "floor_texture": {"texel_m": 0.0005}},
               "calib": {"water": {"count": 3}, "air": {"count": 2}}}


@pytest.fixture(scope="module")
def basin():
    cfg, _ = load_scenario("basin")
    presets = load_water_presets(scenarios_dir() / "water.yaml")
    built = build(cfg, np.random.default_rng(0), presets, np.random.default_rng(1))
    renderer = Renderer(built.scene, built.camera, built.medium, Sensor.from_config(cfg["sensor"]))
    return cfg, built, renderer


def look_down(x: float, y: float, z: float, yaw=0.0, tilt_x=0.0, tilt_y=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_z(math.radians(yaw)) @ LOOK_DOWN @ rot_x(math.radians(tilt_x)) @ rot_y(math.radians(tilt_y))
    T[:3, 3] = [x, y, z]
    return T


def project_world(camera, T_wc: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return camera.project((P - T_wc[:3, 3]) @ T_wc[:3, :3])


def find_corners(grey: np.ndarray, pattern=(10, 6)) -> np.ndarray | None:
    """findChessboardCornersSB to find the board, cornerSubPix (OpenCV's calibration sample) to refine.

    SB alone occasionally leaves one corner ~0.6 px off on an oblique view; the saddle-point
    refinement is the standard last step and brings every corner to < 0.1 px here.
    """
    ok, c = cv2.findChessboardCornersSB(grey, pattern, flags=cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    return cv2.cornerSubPix(grey, c.astype(np.float32), (5, 5), (-1, -1), crit).reshape(-1, 2)


@pytest.mark.parametrize("pose", [(0.134, 0.150, 0.33, 0, 0, 0), (0.120, 0.130, 0.30, 10, 12, 6),
                                  (0.134, 0.150, 0.34, -25, -8, 6)])
def test_checkerboard_corners_land_where_the_flatport_model_projects_them(basin, pose):
    _, built, r = basin
    T = look_down(*pose)
    img = r.render(T[None], noise_key=7)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    board = built.boards[0]
    found = find_corners(grey)
    assert found is not None, "OpenCV did not find the rendered checkerboard"
    px, valid = project_world(built.camera, T, board.corners)
    assert valid.all()
    d = np.linalg.norm(found[:, None] - px[None], axis=2)
    err = d.min(axis=1)
    assert len(set(d.argmin(axis=1))) == len(px)          # one-to-one
    assert err.max() < 0.5, f"corner error max {err.max():.3f} px"
    assert err.mean() < 0.1


def test_markers_are_detected_at_their_projected_corners(basin):
    """Every marker in view is found with its id; corners within 1 px and centres within 0.25 px.

    ArUco's corner refinement (cornerSubPix on a convex corner) is biased inwards by the image
    blur, ~0.4 px here for every corner alike, so the symmetric centre is the sharp check;
    the exact-corner check is the ChArUco/checkerboard saddle points.
    """
    _, built, r = basin
    by_id = {m.id: m for m in built.markers}
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    checked = 0
    for pose in [(0.30, 0.06, 0.165, 15, 5, 0), (0.42, 0.15, 0.17, 0, 0, 0), (0.58, 0.10, 0.20, 5, 3, 3),
                 (0.42, 0.22, 0.17, -20, 4, 0)]:
        T = look_down(*pose)
        img = r.render(T[None], noise_key=3)
        corners, ids, _ = det.detectMarkers(img)
        found = {} if ids is None else {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}
        for m in built.markers:
            px, valid = project_world(built.camera, T, m.corners)
            if not (valid.all() and built.camera.in_image(px, 10).all()):
                continue
            assert m.id in found, f"marker {m.id} in view but not detected"
            err = np.linalg.norm(found[m.id] - px, axis=1)
            assert err.max() < 1.0, f"marker {m.id}: corner error {err.max():.3f} px"
            centre_err = np.linalg.norm(found[m.id].mean(axis=0) - px.mean(axis=0))
            assert centre_err < 0.25, f"marker {m.id}: centre error {centre_err:.3f} px"
            checked += 1
        assert set(found) <= set(by_id)
    assert checked >= 3


def test_charuco_corners_land_where_the_model_projects_them():
    from vbm.camera import OpenCVCamera
    from vbm.camera.flatport import FlatPortCamera, FlatPortHousing
    from vbm.simulate.scenarios import add_charuco, board_frame_on_floor
    lens = OpenCVCamera(640, 480, 420.0, 420.0, 319.5, 239.5, -0.1, 0.02)
    cam = FlatPortCamera(lens, FlatPortHousing(normal=(0.02, 0.0, 0.9998), distance=0.01, thickness=0.005))
    sc = S.Scene()
    floor = sc.add_texture(TX.make_texture({"kind": "sand", "texel_m": 0.001}, (1.0, 1.0), np.random.default_rng(0)))
    sc.add(S.quad(np.array([-0.5, 0.5, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), floor))
    T_wb = board_frame_on_floor(np.array([0.0, 0.0, 0.001]), 7, 5, 0.04, 20.0, origin="outer")
    board = add_charuco(sc, T_wb, {"squares": [7, 5], "square": 0.04, "marker": 0.03}, "DICT_4X4_50")
    med = Medium.from_config(load_water_presets(scenarios_dir() / "water.yaml")["coastal"],
                             {"E0": [1, 1, 1], "ambient": 0.5}, np.array([0, 0, 1.0]), np.array([0, 0, 2.0]))
    r = Renderer(sc, cam, med, Sensor(4000, 6, None, 0.8, 99.5, 0.6, 0.55))
    T = look_down(0.02, -0.01, 0.45, yaw=5, tilt_x=10, tilt_y=-6)
    img = r.render(T[None], noise_key=11)
    cb = cv2.aruco.CharucoBoard((7, 5), 0.04, 0.03, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    ch_corners, ch_ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(img)
    assert ch_ids is not None and len(ch_ids) >= 18            # of the (7-1)×(5-1) corners
    px, valid = project_world(cam, T, board.corners[ch_ids.ravel()])
    err = np.linalg.norm(ch_corners.reshape(-1, 2) - px, axis=1)
    assert valid.all()
    assert err.max() < 0.5, f"ChArUco corner error max {err.max():.3f} px"


def test_same_seed_same_pixels_different_seed_different():
    cfg, _ = load_scenario(LIGHT_BASIN)
    presets = load_water_presets(scenarios_dir() / "water.yaml")
    imgs = []
    for seed in (5, 5, 6):
        b = build(cfg, np.random.default_rng(seed), presets, np.random.default_rng(seed + 1))
        r = Renderer(b.scene, b.camera, b.medium, Sensor.from_config(cfg["sensor"]))
        imgs.append(r.render(look_down(0.40, 0.14, 0.17)[None], noise_key=seed))
    assert np.array_equal(imgs[0], imgs[1])
    assert not np.array_equal(imgs[0], imgs[2])


def _plane_scene(albedo: float, z_plane: float) -> S.Scene:
    sc = S.Scene()
    img = np.full((8, 8, 3), albedo, np.float32)
    m = sc.add_texture(TX.Texture.from_linear(img, texel_m=1.0, wrap=True))
    sc.add(S.quad(np.array([-50.0, 50.0, z_plane]), np.array([100.0, 0, 0]), np.array([0, -100.0, 0]), m,
                  (100.0, 100.0)))
    return sc


def test_radiance_follows_the_revised_image_formation_model():
    from vbm.camera import PinholeCamera
    cam = PinholeCamera(64, 48, 50.0, 50.0, 32.0, 24.0)   # pixel (32, 24) looks straight down
    beta_D, beta_B = np.array([0.8, 0.3, 0.2]), np.array([0.6, 0.25, 0.3])
    B_inf, K_d, E0 = np.array([0.05, 0.3, 0.25]), np.array([0.5, 0.2, 0.3]), np.array([1.0, 0.9, 0.8])
    surface_z, cam_z, plane_z, rho = 5.0, 4.0, 1.0, 0.4   # z up; camera 3 m above a plane 4 m deep
    med = Medium(beta_D, beta_B, B_inf, K_d, E0, 0.3, np.array([0, 0, 1.0]), np.array([0, 0, surface_z]),
                 np.zeros(3))
    sensor = Sensor(1000, 0, 1.0, 0.8, 99, 0.0, 0.0)
    r = Renderer(_plane_scene(rho, plane_z), cam, med, sensor)
    lin, rng_img = r.radiance(look_down(0.0, 0.0, cam_z))
    z = rng_img[24, 32]                                      # the ray through the principal point
    assert z == pytest.approx(cam_z - plane_z, abs=1e-5)
    E = E0 * np.exp(-K_d * (surface_z - plane_z))            # plane faces up: full sky term
    B_cam = B_inf * E0 * np.exp(-K_d * (surface_z - cam_z))
    expected = rho * E * np.exp(-beta_D * z) + B_cam * (1 - np.exp(-beta_B * z))
    np.testing.assert_allclose(lin[24, 32], expected, rtol=2e-3)
    # Oblique rays travel farther: less direct signal, more backscatter (red channel).
    assert rng_img[0, 0] > z
    assert lin[0, 0, 0] < lin[24, 32, 0]


def test_texture_lookup_is_anti_aliased_at_a_distance():
    """A fine checker seen from far averages to its mean albedo (mip-mapping), not to a moiré."""
    from vbm.camera import PinholeCamera
    cam = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    sc = S.Scene()
    yy, xx = np.mgrid[0:256, 0:256]
    chk = np.where((xx + yy) % 2 == 0, 0.1, 0.7).astype(np.float32)[..., None].repeat(3, 2)
    m = sc.add_texture(TX.Texture.from_linear(chk, texel_m=0.001, wrap=True))
    sc.add(S.quad(np.array([-5.0, 5.0, 0.0]), np.array([10.0, 0, 0]), np.array([0, -10.0, 0]), m,
                  (10 / 0.256, 10 / 0.256)))
    med = Medium.air({"E0": [1, 1, 1], "ambient": 1.0}, np.array([0, 0, 1.0]), [0, 0, 0])
    r = Renderer(sc, cam, med, Sensor(1000, 0, 1.0, 0.8, 99, 0.0, 0.0))
    lin, _ = r.radiance(look_down(0.0, 0.0, 3.0))
    centre = lin[10:38, 14:50, 0]
    assert abs(centre.mean() - 0.4) < 0.01
    assert centre.std() < 0.02


def test_generate_dataset_writes_everything_and_is_reproducible(tmp_path):
    scen = LIGHT_BASIN
    a = generate_dataset(scen, tmp_path / "a", seed=3, frames=4)
    b = generate_dataset(scen, tmp_path / "b", seed=3, frames=4)
    for name in ("video.mp4", "ground_truth.csv", "camera_true.yaml", "markers_layout.yaml", "scene.ply",
                 "dataset.json", "calib/board.yaml", "calib/water/0000.jpg", "calib/air/0001.jpg"):
        assert (a / name).is_file(), name
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    meta = json.loads((a / "dataset.json").read_text())
    assert meta["frames"] == 4 and meta["seed"] == 3 and meta["fps"] == 30
    # The decoded video frames match too.
    ca, cb = cv2.VideoCapture(str(a / "video.mp4")), cv2.VideoCapture(str(b / "video.mp4"))
    n = 0
    while True:
        oka, fa = ca.read()
        okb, fb = cb.read()
        assert oka == okb
        if not oka:
            break
        assert np.array_equal(fa, fb)
        n += 1
    assert n == 4
    from vbm.io.trajectory import read_trajectory
    gt = read_trajectory(a / "ground_truth.csv")
    assert len(gt) == 4
    np.testing.assert_allclose(gt.timestamps, np.arange(4) / 30.0)
    from vbm.io.camera_file import load_camera
    cam = load_camera(a / "camera_true.yaml")
    assert cam.model_name == "flatport" and cam.width == 640


def test_calibration_images_show_the_board_where_the_true_pose_puts_it(tmp_path):
    scen = {**LIGHT_BASIN, "duration_s": 0.1,
            "calib": {"water": {"count": 2}, "air": {"count": 2}, "image_format": "png"}}
    out = generate_dataset(scen, tmp_path / "c", seed=1, frames=1)
    from vbm.io.camera_file import load_camera
    from vbm.io.trajectory import read_trajectory
    from vbm.simulate.calib import CalibBoard
    cam = load_camera(out / "camera_true.yaml")
    board = CalibBoard((11, 7), 0.0198)
    for where, camera in (("water", cam), ("air", cam.lens)):
        poses = read_trajectory(out / "calib" / f"{where}_poses.csv").poses()
        for i, T in enumerate(poses):
            img = cv2.imread(str(out / "calib" / where / f"{i:04d}.png"), cv2.IMREAD_GRAYSCALE)
            c = find_corners(img)
            assert c is not None, f"{where} {i}: board not found"
            px, valid = project_world(camera, T, board.object_points())
            err = np.linalg.norm(c[:, None] - px[None], axis=2).min(axis=1)
            assert err.max() < 0.5, f"{where} {i}: {err.max():.3f} px"
            dist = np.linalg.norm(np.linalg.inv(T)[:3, 3] + np.linalg.inv(T)[:3, :3] @ board.centre())
            assert 0.2 <= dist <= 1.5


def test_bad_scenarios_name_the_file_and_field(tmp_path):
    with pytest.raises(InputError, match="no scenario named"):
        load_scenario("no_such_scenario")
    with pytest.raises(InputError, match="file not found"):
        load_scenario(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("extends: basin\nwater: muddy\n")
    with pytest.raises(ConfigError, match="water"):
        generate_dataset(bad, tmp_path / "o", frames=1)
    with pytest.raises(ConfigError, match="frames"):
        generate_dataset({**LIGHT_BASIN, "duration_s": 0.1}, tmp_path / "o2", frames=50)
    with pytest.raises(ConfigError, match="stills"):
        generate_dataset({**LIGHT_BASIN, "stills": "yes"}, tmp_path / "o3", frames=1)
    with pytest.raises(ConfigError, match="caustics"):     # the basin has no flat floor to lay them on
        generate_dataset({**LIGHT_BASIN, "render": {"caustics": True}}, tmp_path / "o4", frames=1)


def test_cli_missing_scenario_is_one_line_and_nonzero(tmp_path):
    from cli.main import main
    assert main(["simulate", str(tmp_path / "nope.yaml"), "-o", str(tmp_path / "x")]) == 2


def test_seafloor_rig_matches_the_paper_and_moves_as_background_a(tmp_path):
    scen = {"extends": "seafloor", "cloth": {"resolution_m": 0.02},
            "backgrounds": {"A": {"texture": {"texel_m": 0.003}}},
            "calib": {"water": {"count": 1}, "air": {"count": 1}}}
    out = generate_dataset(scen, tmp_path / "sf", seed=0, frames=2)
    from vbm.io.camera_file import load_rig
    from vbm.io.trajectory import read_trajectory
    rig = load_rig(out / "rig_true.yaml")
    assert rig.baseline == pytest.approx(0.3234, abs=1e-9)
    axis_angle = math.degrees(math.acos(np.clip(rig.R[2, 2], -1, 1)))
    assert axis_angle == pytest.approx(28.0, abs=1e-6)                # 14° toe-in each
    assert rig.left.lens.fx == pytest.approx(4.2 / 5.365e-3)
    assert (out / "right.mp4").is_file() and (out / "calib/water/right/0000.png").is_file()
    # The rig centre follows the paper's path (background A) in Σ_W = the start rig frame.
    from vbm.simulate.scenarios import build
    cfg, _ = load_scenario(scen)
    b = build(cfg, np.random.default_rng(0), load_water_presets(scenarios_dir() / "water.yaml"),
              np.random.default_rng(1))
    t_end = [1 + 5, 1 + 5 + 1 + 3, 1 + 5 + 1 + 3 + 1 + 5, b.duration]
    P = b.body_motion.body_poses(np.array(t_end))[:, :3, 3]
    np.testing.assert_allclose(P, [[0.25, 0, 0], [0.25, 0.15, 0], [0, 0.15, 0], [0, 0, 0]], atol=1e-12)
    gt = read_trajectory(out / "ground_truth.csv").poses()
    np.testing.assert_allclose(gt[0][:3, 3], [-0.3234 / 2, 0, 0], atol=1e-12)   # the left camera
    # The cloth is 0.8 m in front of the rig.
    from vbm.io.ply import read_triangle_mesh
    mesh = read_triangle_mesh(out / "scene.ply")
    z = np.asarray(mesh.vertices)[:, 2]
    assert np.median(z) == pytest.approx(0.8, abs=0.01)


def test_seafloor_background_b_turns_about_z_without_moving():
    cfg, _ = load_scenario("seafloor_b")
    mo = cfg["backgrounds"]["B"]["motion"]
    from vbm.simulate.trajectory import SegmentMotion
    m = SegmentMotion(np.eye(4), mo["segments"], None, mo["start_dwell"])
    T = m.body_poses(np.array([1 + 4, m.duration]))
    np.testing.assert_allclose(T[:, :3, 3], 0, atol=1e-12)
    yaw = np.degrees(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    np.testing.assert_allclose(yaw, [-20, 20], atol=1e-9)


def test_survey_is_long_and_crosses_its_own_track():
    cfg, _ = load_scenario("survey")
    from vbm.simulate.trajectory import LawnmowerMotion
    mo = cfg["motion"]
    lines = mo["lines"]
    wp = []
    for i in range(lines["count"]):
        y = lines["y0"] + i * lines["spacing"]
        wp += [[lines["x_range"][0], y], [lines["x_range"][1], y]][:: 1 if i % 2 == 0 else -1]
    wp += mo["then"]
    m = LawnmowerMotion(np.asarray(wp, float), mo["speed"], lambda x, y: 0.3 * np.sin(x) * np.cos(y),
                        tuple(mo["altitude_m"]), mo["altitude_period_s"], np.random.default_rng(0),
                        mo["turn_radius_m"], mo["tilt_deg"], tuple(mo["band_hz"]), mo["follow_window_m"])
    assert m.duration >= 180
    t = np.arange(0, m.duration, 1.0)
    P = m.poses(t)[:, :3, 3]
    alt = P[:, 2] - 0.3 * np.sin(P[:, 0]) * np.cos(P[:, 1])
    assert alt.min() >= 0.9 and alt.max() <= 3.0
    # Revisits: a point at least 60 s later within 0.5 m (horizontally) of an earlier one.
    d = np.linalg.norm(P[:, None, :2] - P[None, :, :2], axis=2)
    later = (t[None, :] - t[:, None]) > 60
    assert np.sum((d < 0.5) & later) >= 3


def test_survey_dataset_has_markers_and_a_charuco_board(tmp_path):
    scen = {"extends": "survey", "terrain": {"size_m": [26.0, 12.0], "resolution_m": 0.2,
                                              "coral_heads": {"count": 5}},
            "texture": {"texel_m": 0.03}, "calib": {"water": {"count": 1}, "air": {"count": 1}},
            "orthophoto": {"gsd_m": 0.05}}   # the true orthophoto at the survey's own GSD takes minutes
    out = generate_dataset(scen, tmp_path / "sv", seed=0, frames=2)
    import yaml
    layout = yaml.safe_load((out / "markers_layout.yaml").read_text())
    assert [m["id"] for m in layout["markers"]] == [10, 11, 12, 13]
    assert layout["boards"][0]["type"] == "charuco" and layout["boards"][0]["squares"] == [5, 4]
    for m in layout["markers"]:
        c = np.asarray(m["corners"])
        assert np.linalg.norm(c[0] - c[1]) == pytest.approx(0.20, abs=1e-9)


def test_motion_blur_smears_along_the_motion_only():
    from vbm.camera import PinholeCamera
    cam = PinholeCamera(96, 72, 80.0, 80.0, 47.5, 35.5)
    sc = S.Scene()
    yy, xx = np.mgrid[0:64, 0:64]
    chk = np.where(((xx // 8) + (yy // 8)) % 2 == 0, 0.1, 0.7).astype(np.float32)[..., None].repeat(3, 2)
    m = sc.add_texture(TX.Texture.from_linear(chk, texel_m=0.005, wrap=True))
    sc.add(S.quad(np.array([-5.0, 5.0, 0.0]), np.array([10.0, 0, 0]), np.array([0, -10.0, 0]), m,
                  (10 / 0.32, 10 / 0.32)))
    med = Medium.air({"E0": [1, 1, 1], "ambient": 1.0}, np.array([0, 0, 1.0]), [0, 0, 0])
    r = Renderer(sc, cam, med, Sensor(1e9, 0, 1.0, 0.8, 99, 0.0, 0.0))
    still = np.stack([look_down(0.0, 0.0, 0.3)] * 5)           # 4 cm squares: 10.7 px
    moving = np.stack([look_down(x, 0.0, 0.3) for x in np.linspace(-0.006, 0.006, 5)])   # 3.2 px of travel
    sharp, same, blurred = (r.render(P, noise_key=0).astype(float) for P in (still[:1], still, moving))
    assert np.abs(sharp - same).max() <= 1                 # averaging identical poses changes nothing
    gx = lambda im: (np.diff(im[..., 1], axis=1) ** 2).mean()    # gradient energy (not total variation,
    gy = lambda im: (np.diff(im[..., 1], axis=0) ** 2).mean()    # which blur preserves)
    assert gx(blurred) < 0.8 * gx(sharp)                   # edges across the motion are smeared
    assert gy(blurred) / gy(sharp) > gx(blurred) / gx(sharp) + 0.2   # far less across it


def test_timestamp_overlay_and_marine_snow_are_drawn(tmp_path):
    scen = {**LIGHT_BASIN, "water": "coastal", "calib": None,        # no calibration images needed here
            "render": {"timestamp_overlay": True,
                       "marine_snow": {"density": 3000, "max_range": 0.15, "min_range": 0.01, "size": 0.001}}}
    a = generate_dataset(scen, tmp_path / "a", seed=0, frames=2)
    b = generate_dataset({**scen, "render": {}}, tmp_path / "b", seed=0, frames=2)
    fa = cv2.VideoCapture(str(a / "video.mp4")).read()[1].astype(float)
    fb = cv2.VideoCapture(str(b / "video.mp4")).read()[1].astype(float)
    diff = np.abs(fa - fb).sum(axis=2)
    h = fa.shape[0]
    assert diff[h - 30:, :250].mean() > 10                # the clock in the bottom-left corner
    assert (diff[: h - 40] > 30).sum() > 50               # bright particles elsewhere


def test_marine_snow_behind_a_flat_port_is_as_large_as_through_the_same_view_without_one():
    """A particle at range r spans size * f_water / r pixels: behind a flat port the lens (fx) sees
    the water's angles magnified by n_water / n_air, so a port and a bare lens of fx * n_water (the
    same field of view) draw the same spots. With the bare fx the port's spots were 1/1.34 as wide
    (the housings bench compared port videos with 44 % less snow area than its no-port controls)."""
    from vbm.camera import PinholeCamera
    from vbm.camera.flatport import FlatPortCamera, FlatPortHousing
    f, n = 120.0, 1.34
    port = FlatPortCamera(PinholeCamera(160, 120, f, f, 79.5, 59.5),
                          FlatPortHousing(distance=0.002, thickness=0.001, n_glass=1.5, n_water=n))
    bare = PinholeCamera(160, 120, f * n, f * n, 79.5, 59.5)
    beta = np.array([0.1, 0.05, 0.05])
    med = Medium(beta, beta, np.array([0.3, 0.3, 0.3]), beta, np.ones(3), 0.3, np.array([0, 0, 1.0]),
                 np.array([0, 0, 10.0]), np.zeros(3))
    snow = {"density": 1000, "cell": 0.1, "size": 0.004, "brightness": 2.5, "defocus": 0.4, "min_range": 0.05,
            "max_range": 0.5, "sink_speed": 0.0, "seed": 3}
    T = look_down(0.0, 0.0, 5.0)
    area = {}
    for name, cam in (("port", port), ("bare", bare)):
        r = Renderer(_plane_scene(0.3, 0.0), cam, med, Sensor(1e9, 0, 1.0, 0.8, 99, 0.0, 0.0))
        lin = np.zeros((120, 160, 3), np.float32)
        r.add_snow(lin, np.full((120, 160), 100.0, np.float32), T, snow, 0.0)
        area[name] = float((lin[30:90, 40:120, 1] > 0.02).sum())   # the centre: the port's rim sees less
    assert area["bare"] > 150
    assert area["port"] == pytest.approx(area["bare"], rel=0.08)


def test_corner_vignetting_and_grey_level_noise_are_what_the_sensor_says():
    """``vignetting_corner`` loses that fraction of light at the darkest corner; ``noise_dn`` adds σ grey levels."""
    from vbm.camera import PinholeCamera
    cam = PinholeCamera(160, 120, 115.0, 115.0, 79.5, 59.5)
    med = Medium.air({"E0": [1, 1, 1], "ambient": 1.0}, np.array([0, 0, 1.0]), [0, 0, 0])
    sc = _plane_scene(0.3, 0.0)
    base = dict(full_well=1e9, read_noise=0.0, exposure=1.0, ae_target=0.8, ae_percentile=99, vignetting=0.0,
                blur_sigma_px=0.0)
    r = Renderer(sc, cam, med, Sensor(**base, vignetting_corner=0.35))
    assert r.vignette.min() == pytest.approx(0.65, abs=1e-4) and r.vignette.max() > 0.999
    flat = np.full((120, 160, 3), 0.2, np.float32)
    clean = Renderer(sc, cam, med, Sensor(**base)).expose(flat, 7).astype(float)
    noisy = Renderer(sc, cam, med, Sensor(**base, noise_dn=3.0)).expose(flat, 7).astype(float)
    assert clean.std() == 0.0
    assert abs(float((noisy - clean).std()) - 3.0) < 0.15
    assert abs(float((noisy - clean).mean())) < 0.1


def test_caustics_focus_sunlight_into_a_net_that_moves():
    from vbm.simulate.caustics import Caustics
    spec = {"tile_m": 1.0, "grid": 96, "wavelength_m": [0.08, 0.5], "rms_slope": 0.03}
    c = Caustics.from_config(spec, 2.0, 1.333, 0)
    E0, E_soon, E1 = c.irradiance(0.0).copy(), c.irradiance(0.004).copy(), c.irradiance(1.0).copy()
    assert E0.shape == (96, 96) and abs(float(E0.mean()) - 1.0) < 1e-4      # the light is moved, not made
    p5, p95 = np.percentile(E0, [5, 95])
    assert p95 / p5 > 2.5                       # bright lines and dark cells
    corr = lambda a, b: float(np.corrcoef(a.ravel(), b.ravel())[0, 1])
    assert corr(E0, E_soon) > 0.9               # a smooth motion at video rate ...
    assert abs(corr(E0, E1)) < 0.3              # ... but stills 1 s apart see another net
    flat = Caustics.from_config({**spec, "rms_slope": 0.0}, 2.0, 1.333, 0).irradiance(0.0)
    np.testing.assert_allclose(flat, 1.0, atol=1e-4)   # a calm surface: uniform sunlight
    shallow = Caustics.from_config(spec, 0.3, 1.333, 0).irradiance(0.0)
    assert np.std(shallow) < 0.5 * np.std(E0)   # rays have not converged yet in shallow water
    with pytest.raises(ConfigError, match="wavelength_m"):
        Caustics.from_config({**spec, "wavelength_m": [0.5, 0.1]}, 2.0, 1.333, 0)


# A small pool for the default test run: 2 × 1 m floor, coarse texture, two stills, no motion blur.
SMALL_POOL = {"extends": "pool", "duration_s": 3,
              "pool": {"size_m": [2.0, 1.0], "floor_texture": {"texel_m": 0.004, "lanes": []}},
              "render": {"motion_blur_subframes": 1, "caustics": {"tile_m": 1.0, "grid": 96}},
              "motion": {"waypoints": [[0.8, 0.5, 0.6], [1.2, 0.5, 0.6]]}}


def test_pool_stills_carry_caustics_on_the_tiles_and_no_exif(tmp_path):
    cfg, _ = load_scenario(SMALL_POOL)
    presets = load_water_presets(scenarios_dir() / "water.yaml")
    b = build(cfg, np.random.default_rng(0), presets, np.random.default_rng(1))
    r = Renderer(b.scene, b.camera, b.medium, Sensor.from_config(cfg["sensor"]))
    T = look_down(1.0, 0.5, 0.6)
    plain = r.radiance(T, 0.0)[0]
    from vbm.simulate.caustics import Caustics
    r.caustics = Caustics.from_config(cfg["render"]["caustics"], 2.0, 1.333, 0)
    a, b1 = r.radiance(T, 0.0)[0], r.radiance(T, 1.0)[0]
    ratio_a = (a / plain).mean(axis=2)
    # the floor's light is ambient (0.4) + sunlight (0.6) × the caustic map
    assert ratio_a.min() > 0.4 - 1e-3 and np.std(ratio_a) > 0.15
    assert np.std(ratio_a - (b1 / plain).mean(axis=2)) > 0.15     # and the net moves between stills
    # the tiles: grout lines (dark) every 12.5 cm = 97 px at 0.6 m (fx 349 px × n 1.333 in water)
    g = plain.mean(axis=2)
    prof = g[150:210].mean(axis=0)
    spec = np.abs(np.fft.rfft(prof - prof.mean()))
    period = len(prof) / (np.argmax(spec[2:]) + 2)
    assert 85 < period < 110
    # a still camera meters every shot (sensor.ae_lock: false): twice the light, half the exposure
    r.expose(a, 1)
    e1 = r.exposure
    r.expose(2 * a, 2)
    assert r.exposure == pytest.approx(e1 / 2, rel=1e-3)
    out = generate_dataset(SMALL_POOL, tmp_path / "pool", seed=0, frames=2)
    names = sorted(p.name for p in (out / "stills").iterdir())
    assert names == ["IMG_0000.jpg", "IMG_0001.jpg"]
    data = (out / "stills" / "IMG_0001.jpg").read_bytes()
    assert data[:2] == b"\xff\xd8" and b"Exif" not in data[:4096]     # vbm times such a folder by --fps
    im0, im1 = (cv2.imread(str(out / "stills" / n)) for n in names)
    assert im0.shape == (360, 640, 3) and not np.array_equal(im0, im1)
