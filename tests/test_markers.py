"""vbm markers: the real ChArUco photo, rendered frames with exact poses (OpenCV and flat-port
cameras), the lone-marker planar flip, layout validation and the CLI."""
from __future__ import annotations

from pathlib import Path

import cv2
import numba
import numpy as np
import pytest
import yaml

from vbm.camera.flatport import FlatPortCamera, FlatPortHousing
from vbm.camera.opencv import OpenCVCamera
from vbm.errors import ConfigError
from vbm.geometry.lie import pose_inverse, rotation_angle, so3_exp
from vbm.geometry.quaternion import quat_to_matrix
from vbm.markers import estimate_marker_poses
from vbm.markers.layout import parse_layout
from vbm.markers.pose import estimate_pose, initial_poses, refine_pose

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "opencv_charuco"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/opencv_charuco")

# World: z up, the seabed is z = 0; a camera looking straight down has R_wc = diag(1, -1, -1).
DOWN = np.diag([1.0, -1.0, -1.0])
BOARD_R = DOWN  # OpenCV's CharucoBoard frame on the seabed: x right, y down the board, z into it


def _pose(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c
    return T


def _marker_layout(ids_centres: list[tuple[int, tuple[float, float]]], size: float, dictionary: str = "DICT_4X4_50"):
    h = size / 2
    markers = []
    for mid, (x, y) in ids_centres:
        c = np.array([x, y, 0.0])
        corners = c + np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
        markers.append({"id": mid, "size": size, "T_world_marker": _pose(np.eye(3), c).tolist(),
                        "corners": corners.tolist()})
    return {"dictionary": dictionary, "markers": markers}


@numba.njit(cache=True)
def _cast(ow, dw, tl, ex, ey, tex, shapes, out):
    """For each ray, the texel of the nearest quad it hits (255 = white background)."""
    for r in range(ow.shape[0]):
        best = np.inf
        val = 255.0
        for q in range(tl.shape[0]):
            n0 = ex[q, 1] * ey[q, 2] - ex[q, 2] * ey[q, 1]
            n1 = ex[q, 2] * ey[q, 0] - ex[q, 0] * ey[q, 2]
            n2 = ex[q, 0] * ey[q, 1] - ex[q, 1] * ey[q, 0]
            den = dw[r, 0] * n0 + dw[r, 1] * n1 + dw[r, 2] * n2
            if den == 0.0:
                continue
            lam = ((tl[q, 0] - ow[r, 0]) * n0 + (tl[q, 1] - ow[r, 1]) * n1 + (tl[q, 2] - ow[r, 2]) * n2) / den
            if lam <= 0.0 or lam >= best:
                continue
            x0 = ow[r, 0] + lam * dw[r, 0] - tl[q, 0]
            x1 = ow[r, 1] + lam * dw[r, 1] - tl[q, 1]
            x2 = ow[r, 2] + lam * dw[r, 2] - tl[q, 2]
            a = (x0 * ex[q, 0] + x1 * ex[q, 1] + x2 * ex[q, 2]) / (ex[q, 0] ** 2 + ex[q, 1] ** 2 + ex[q, 2] ** 2)
            b = (x0 * ey[q, 0] + x1 * ey[q, 1] + x2 * ey[q, 2]) / (ey[q, 0] ** 2 + ey[q, 1] ** 2 + ey[q, 2] ** 2)
            if a < 0.0 or a >= 1.0 or b < 0.0 or b >= 1.0:
                continue
            best = lam
            th, tw = shapes[q, 0], shapes[q, 1]
            val = tex[q, min(int(b * th), th - 1), min(int(a * tw), tw - 1)]
        out[r] = val


def _render(camera, T_wc: np.ndarray, quads: list[tuple[np.ndarray, np.ndarray]], ss: int = 2) -> np.ndarray:
    """Ray-cast textured quads (world corners TL, TR, BR, BL; grey texture) through ``camera.unproject``.

    ``ss``×``ss`` supersampling per pixel gives the anti-aliased edges sub-pixel corner detection needs.
    """
    w, h = camera.width, camera.height
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    px = np.stack([(u[..., None, None] + offs[None, None, None, :]).repeat(ss, 2),
                   (v[..., None, None] + offs[None, None, :, None]).repeat(ss, 3)], axis=-1).reshape(-1, 2)
    o, d = camera.unproject(px)
    ow = np.ascontiguousarray(o @ T_wc[:3, :3].T + T_wc[:3, 3])
    dw = np.ascontiguousarray(d @ T_wc[:3, :3].T)
    C = np.array([c for c, _ in quads], dtype=float)
    shapes = np.array([t.shape for _, t in quads], dtype=np.int64)
    tex = np.full((len(quads), shapes[:, 0].max(), shapes[:, 1].max()), 255.0)
    for k, (_, t) in enumerate(quads):
        tex[k, :t.shape[0], :t.shape[1]] = t
    out = np.empty(len(px))
    _cast(ow, dw, C[:, 0], C[:, 1] - C[:, 0], C[:, 3] - C[:, 0], tex, shapes, out)
    # the textures are black and white, so 0..255 is linear light; average in linear light and
    # encode as sRGB, as a camera does (vbm markers linearises sRGB before its edge fit)
    lin = out.reshape(h, w, ss, ss).mean(axis=(2, 3)) / 255.0
    enc = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return np.clip(np.round(255.0 * enc), 0, 255).astype(np.uint8)


def _marker_quads(layout: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout["dictionary"]))
    out = []
    for m in layout["markers"]:
        tex = cv2.aruco.generateImageMarker(d, m["id"], 60, borderBits=1)
        out.append((np.array(m["corners"]), tex))
    return out


def _charuco_quad(squares, square, marker, dictionary, T_wb):
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    board = cv2.aruco.CharucoBoard(squares, square, marker, d)
    ppm = 40 / square  # 40 texels per square
    tex = board.generateImage((int(squares[0] * 40), int(squares[1] * 40)), marginSize=0, borderBits=1)
    W, H = squares[0] * square, squares[1] * square
    local = np.array([[0, 0, 0], [W, 0, 0], [W, H, 0], [0, H, 0]], dtype=float)  # board image TL, TR, BR, BL
    del ppm
    return local @ T_wb[:3, :3].T + T_wb[:3, 3], tex


def _camera_poses(n: int, seed: int, height: float = 1.0, centre=(0.0, 0.0), tilt: float = 0.15) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = DOWN @ so3_exp(rng.normal(size=3) * np.array([tilt, tilt, 0.6]))
        c = np.array([centre[0] + rng.normal() * 0.08, centre[1] + rng.normal() * 0.08, height + rng.normal() * 0.05])
        out.append(_pose(R, c))
    return out


def _errors(df, truth: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    pos = df[["x", "y", "z"]].to_numpy()
    R = quat_to_matrix(df[["qx", "qy", "qz", "qw"]].to_numpy())
    dp = np.array([np.linalg.norm(p - T[:3, 3]) for p, T in zip(pos, truth)])
    da = np.degrees([rotation_angle(Ri.T @ T[:3, :3]) for Ri, T in zip(R, truth)])
    return dp, da


SIX_MARKERS = [(0, (-0.3, 0.2)), (1, (0.0, 0.2)), (2, (0.3, 0.2)), (3, (-0.3, -0.2)), (4, (0.0, -0.2)), (5, (0.3, -0.2))]
# a 5 × 4 field of 10 cm markers, 22 cm apart, on the seabed: fills the view from 1 m
GRID = [(5 * r + c, (-0.44 + 0.22 * c, 0.33 - 0.22 * r)) for r in range(4) for c in range(5)]


def _run(tmp_path, camera, layout: dict, truth: list[np.ndarray], quads, name="frames", ss: int = 2):
    folder = tmp_path / name
    folder.mkdir()
    for k, T in enumerate(truth):
        cv2.imwrite(str(folder / f"{k:04d}.png"), _render(camera, T, quads, ss))
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump(layout))
    return estimate_marker_poses(folder, camera, tmp_path / "layout.yaml")


def test_rendered_markers_opencv_camera_within_2mm_02deg(tmp_path):
    cam = OpenCVCamera(640, 480, 600.0, 600.0, 321.3, 238.7, k1=-0.12, k2=0.05, p1=0.001, p2=-0.0005)
    layout = _marker_layout(GRID, 0.10)
    truth = _camera_poses(3, seed=1, tilt=0.1)
    df = _run(tmp_path, cam, layout, truth, _marker_quads(layout))
    assert df["x"].notna().all() and (df["markers"] >= 4).all()
    dp, da = _errors(df, truth)
    assert dp.max() < 0.002 and da.max() < 0.2, (dp, da)
    assert df["reproj_rmse_px"].max() < 0.5


def test_rendered_markers_flat_port_within_2mm_02deg(tmp_path):
    """Through the non-central refractive model: pose from `unproject` rays, refined through `project`."""
    lens = OpenCVCamera(640, 480, 600.0, 600.0, 320.0, 240.0, k1=-0.05)
    cam = FlatPortCamera(lens, FlatPortHousing((0.0, 0.0, 1.0), 0.02, 0.008, 1.0, 1.49, 1.333))
    layout = _marker_layout(GRID, 0.10)
    truth = _camera_poses(2, seed=2, tilt=0.1)
    df = _run(tmp_path, cam, layout, truth, _marker_quads(layout))
    assert df["x"].notna().all()
    dp, da = _errors(df, truth)
    assert dp.max() < 0.002 and da.max() < 0.2, (dp, da)
    # the same frames read as if the camera were central (lens only) are far off: refraction matters
    df_c = estimate_marker_poses(tmp_path / "frames", lens, tmp_path / "layout.yaml")
    dpc, _ = _errors(df_c, truth)
    assert np.nanmax(dpc) > 10 * dp.max()


def test_rendered_charuco_board(tmp_path):
    cam = OpenCVCamera(640, 480, 600.0, 600.0, 320.0, 240.0, k1=-0.1)
    squares, square, marker = (9, 7), 0.06, 0.045
    T_wb = _pose(BOARD_R, np.array([-0.27, 0.21, 0.0]))  # board centred under the camera path
    layout = {"dictionary": "DICT_4X4_50",
              "boards": [{"type": "charuco", "squares": list(squares), "square": square, "marker": marker,
                          "T_world_board": T_wb.tolist()}]}
    truth = _camera_poses(2, seed=3, tilt=0.05)
    # 3×3 supersampling: the chessboard's saddle corners need finer anti-aliasing than marker edges
    df = _run(tmp_path, cam, layout, truth, [_charuco_quad(squares, square, marker, "DICT_4X4_50", T_wb)], ss=3)
    assert df["x"].notna().all()
    dp, da = _errors(df, truth)
    assert dp.max() < 0.002 and da.max() < 0.2, (dp, da)


def test_frames_without_markers_have_no_pose(tmp_path):
    cam = OpenCVCamera(320, 240, 300.0, 300.0, 160.0, 120.0)
    layout = _marker_layout([(7, (0.0, 0.0))], 0.1)
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0000.png"), np.full((240, 320), 200, np.uint8))
    cv2.imwrite(str(folder / "0001.png"), _render(cam, _pose(DOWN, np.array([0.0, 0.0, 0.5])), _marker_quads(layout)))
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump(layout))
    df = estimate_marker_poses(folder, cam, tmp_path / "layout.yaml", out_path=tmp_path / "markers.csv")
    assert len(df) == 2 and np.isnan(df["x"][0]) and df["markers"][0] == 0 and df["x"].notna()[1]
    text = (tmp_path / "markers.csv").read_text().splitlines()
    assert text[0] == "frame,timestamp,x,y,z,qx,qy,qz,qw,markers,reproj_rmse_px"
    assert text[1].startswith("0,0.0,,,,,,,,0,")


def _lone_marker_points(T_wc, size=0.1, noise=0.0, seed=0):
    cam = OpenCVCamera(640, 480, 600.0, 600.0, 320.0, 240.0)
    h = size / 2
    world = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    px, _ = cam.project((world - T_wc[:3, 3]) @ T_wc[:3, :3])
    px += np.random.default_rng(seed).normal(size=px.shape) * noise
    return cam, world, px


def test_lone_marker_flip_rejected_by_reprojection_when_clear():
    T = _pose(DOWN @ so3_exp(np.array([0.5, 0.2, 0.3])), np.array([0.1, -0.05, 0.35]))
    cam, world, px = _lone_marker_points(T, noise=0.1)
    est = estimate_pose(cam, world, px)
    # either both IPPE starts refine to the same pose, or the flip fits far worse
    assert not est.ambiguous and (np.isnan(est.alternative_rms_px) or est.alternative_rms_px > 3 * est.rms_px)
    assert rotation_angle(est.T_wc[:3, :3].T @ T[:3, :3]) < np.radians(1.0)


def test_lone_marker_flip_resolved_by_previous_pose():
    """Small, far and nearly fronto-parallel: the two IPPE solutions fit equally; history decides."""
    T = _pose(DOWN @ so3_exp(np.array([0.12, 0.0, 0.0])), np.array([0.0, 0.0, 2.5]))
    cam, world, px = _lone_marker_points(T, size=0.05, noise=0.3, seed=4)
    sols = [pose_inverse(refine_pose(cam, S, world, px)[0]) for S in initial_poses(cam, world, px)]
    assert len(sols) == 2
    ang = [np.degrees(rotation_angle(S[:3, :3].T @ T[:3, :3])) for S in sols]
    good, flip = (sols[0], sols[1]) if ang[0] < ang[1] else (sols[1], sols[0])
    assert max(ang) > 5.0  # a real flip
    no_history = estimate_pose(cam, world, px, {"ambiguity_ratio": 3.0})
    assert no_history.ambiguous
    with_truth = estimate_pose(cam, world, px, {"ambiguity_ratio": 3.0}, previous_T_wc=T)
    assert not with_truth.ambiguous
    assert np.degrees(rotation_angle(with_truth.T_wc[:3, :3].T @ good[:3, :3])) < 1e-4
    with_flip = estimate_pose(cam, world, px, {"ambiguity_ratio": 3.0}, previous_T_wc=flip)
    assert np.degrees(rotation_angle(with_flip.T_wc[:3, :3].T @ flip[:3, :3])) < 1e-4
    assert estimate_pose(cam, world, px, {"ambiguity_ratio": 3.0, "keep_ambiguous": False}) is None


CHARUCO_LAYOUT = {"dictionary": "DICT_6X6_250",
                  "boards": [{"type": "charuco", "squares": [5, 7], "square": 0.04, "marker": 0.02,
                              "T_world_board": np.eye(4).tolist()}]}


def test_real_charuco_photo_board_pose(tmp_path):
    img = DATA / "choriginal.jpg"
    if not img.is_file():
        pytest.skip(f"{img} not present")
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump(CHARUCO_LAYOUT))
    df = estimate_marker_poses(img, DATA / "tutorial_camera_charuco.yml", tmp_path / "layout.yaml")
    assert len(df) == 1 and df["x"].notna()[0]
    assert df["reproj_rmse_px"][0] < 0.5 and df["markers"][0] >= 10
    R = quat_to_matrix(df[["qx", "qy", "qz", "qw"]].to_numpy()[0])
    origin_cam = -R.T @ df[["x", "y", "z"]].to_numpy()[0]
    assert origin_cam[2] > 0.1 and 0.2 < np.linalg.norm(origin_cam) < 1.5  # board in front, 20 cm .. 1.5 m
    # the board's normal (its z axis, into the board) points away from the camera
    assert (R.T @ np.array([0, 0, 1.0]))[2] > 0.5
    # OpenCV's own solvePnP on the same corners agrees to within 1 mm / 0.05°
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, d)
    cc, ci, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(cv2.imread(str(img)))
    fs = cv2.FileStorage(str(DATA / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    ok, rv, tv = cv2.solvePnP(board.getChessboardCorners()[ci.ravel()], cc, fs.getNode("camera_matrix").mat(),
                              fs.getNode("distortion_coefficients").mat())
    assert np.linalg.norm(tv.ravel() - origin_cam) < 1e-3
    assert np.degrees(rotation_angle(cv2.Rodrigues(rv)[0].T @ R.T)) < 0.05


def test_cli_prints_the_board_pose(tmp_path, capsys):
    from cli.main import main

    img = DATA / "choriginal.jpg"
    if not img.is_file():
        pytest.skip(f"{img} not present")
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump(CHARUCO_LAYOUT))
    rc = main(["-q", "markers", str(img), "--camera", str(DATA / "tutorial_camera_charuco.yml"),
               "--layout", str(tmp_path / "layout.yaml"), "-o", str(tmp_path / "markers.csv")])
    out = capsys.readouterr().out
    assert rc == 0 and "1 of 1 frames got a pose" in out and "reprojection RMS" in out and "m away" in out
    assert (tmp_path / "markers.csv").is_file()
    rc = main(["-q", "markers", str(img), "--camera", str(DATA / "tutorial_camera_charuco.yml"),
               "--layout", str(tmp_path / "missing.yaml"), "-o", str(tmp_path / "m2.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing.yaml" in err[0]


@pytest.mark.parametrize("layout,field", [
    ({"dictionary": "DICT_NOPE", "markers": [{"id": 1, "size": 0.1, "corners": [[0, 0, 0]] * 4}]}, "dictionary"),
    ({"markers": [{"id": 1, "size": 0.1}]}, "markers[0]"),
    ({"markers": [{"id": 99, "size": 0.1, "T_world_marker": np.eye(4).tolist()}]}, "markers[0].id"),
    ({"markers": [{"id": 1, "size": -1, "T_world_marker": np.eye(4).tolist()}]}, "markers[0].size"),
    ({"markers": [{"id": 1, "size": 0.1, "T_world_marker": np.eye(4).tolist()},
                  {"id": 1, "size": 0.1, "T_world_marker": np.eye(4).tolist()}]}, "markers[1].id"),
    ({"markers": [{"id": 1, "size": 0.1, "T_world_marker": (2 * np.eye(4)).tolist()}]}, "markers[0].T_world_marker"),
    ({"boards": [{"type": "charuco", "squares": [5], "square": 0.04, "marker": 0.02}]}, "boards[0].squares"),
    ({"boards": [{"type": "charuco", "squares": [5, 7], "square": 0.04, "marker": 0.05}]}, "boards[0].marker"),
    ({"markers": [{"id": 0, "size": 0.1, "T_world_marker": np.eye(4).tolist()}],
      "boards": [{"type": "charuco", "squares": [5, 7], "square": 0.04, "marker": 0.02}]}, "boards[0]"),
    ({}, "markers"),
])
def test_layout_validation(layout, field):
    with pytest.raises(ConfigError) as err:
        parse_layout(layout, "lay.yaml")
    assert err.value.field == field and err.value.path == "lay.yaml"


def test_layout_corners_from_pose():
    lay = parse_layout({"markers": [{"id": 3, "size": 0.2, "T_world_marker": _pose(np.eye(3), np.array([1, 2, 0])).tolist()}]})
    np.testing.assert_allclose(lay.markers[("DICT_4X4_50", 3)],
                               [[0.9, 2.1, 0], [1.1, 2.1, 0], [1.1, 1.9, 0], [0.9, 1.9, 0]])


def test_apriltag_dictionary(tmp_path):
    cam = OpenCVCamera(640, 480, 600.0, 600.0, 320.0, 240.0)
    layout = _marker_layout(GRID[:12], 0.10, dictionary="DICT_APRILTAG_36h11")
    truth = _camera_poses(1, seed=7, tilt=0.05, centre=(0.0, 0.11))
    df = _run(tmp_path, cam, layout, truth, _marker_quads(layout))
    assert df["x"].notna().all() and df["markers"][0] >= 6
    dp, da = _errors(df, truth)
    assert dp.max() < 0.002 and da.max() < 0.2, (dp, da)


def test_interrupted_run_keeps_frames_done(tmp_path):
    cam = OpenCVCamera(320, 240, 300.0, 300.0, 160.0, 120.0)
    layout = _marker_layout([(7, (0.0, 0.0))], 0.1)
    folder = tmp_path / "frames"
    folder.mkdir()
    img = _render(cam, _pose(DOWN, np.array([0.0, 0.0, 0.5])), _marker_quads(layout))
    for k in range(4):
        cv2.imwrite(str(folder / f"{k:04d}.png"), img)
    (tmp_path / "layout.yaml").write_text(yaml.safe_dump(layout))

    def stop_after_two(done, posed, index):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        estimate_marker_poses(folder, cam, tmp_path / "layout.yaml", progress=stop_after_two,
                              out_path=tmp_path / "markers.csv")
    rows = (tmp_path / "markers.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[1].startswith("0,") and rows[2].startswith("1,")


@pytest.mark.parametrize("flat_port", [False, True])
def test_non_planar_markers_sqpnp_then_lm(flat_port):
    """Markers on two planes (a floor and a 30° slope): SQPnP start, LM through the model; with
    0.05 px corner noise the pose is within 1 mm / 0.05° at 1 m, and exact without noise."""
    lens = OpenCVCamera(640, 480, 600.0, 600.0, 320.0, 240.0, k1=-0.08)
    cam = FlatPortCamera(lens, FlatPortHousing((0.0, 0.0, 1.0), 0.01, 0.005, 1.0, 1.49, 1.333)) if flat_port else lens
    h = 0.05
    sq = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    slope = so3_exp(np.array([np.radians(30), 0, 0]))
    world = np.vstack([sq + [-0.2, 0.1, 0], sq + [0.2, 0.1, 0], sq @ slope.T + [0.0, -0.15, 0.05],
                       sq @ slope.T + [0.25, -0.2, 0.05]])
    from vbm.markers.pose import is_planar
    assert not is_planar(world)
    T = _pose(DOWN @ so3_exp(np.array([0.1, -0.05, 0.4])), np.array([0.02, -0.03, 1.0]))
    px, ok = cam.project((world - T[:3, 3]) @ T[:3, :3])
    assert ok.all()
    exact = estimate_pose(cam, world, px)
    assert np.linalg.norm(exact.T_wc[:3, 3] - T[:3, 3]) < 1e-7 and exact.rms_px < 1e-6
    noisy = estimate_pose(cam, world, px + np.random.default_rng(0).normal(size=px.shape) * 0.05)
    assert np.linalg.norm(noisy.T_wc[:3, 3] - T[:3, 3]) < 0.001
    assert np.degrees(rotation_angle(noisy.T_wc[:3, :3].T @ T[:3, :3])) < 0.05
