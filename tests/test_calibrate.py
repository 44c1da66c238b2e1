"""`vbm calibrate` on real images (OpenCV's stereo chessboard set) and on bad input, via the CLI."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from cli.main import main
from vbm.calibrate import calibrate, make_board
from vbm.calibrate.board import board_from_dict, parse_board_size, parse_length
from vbm.errors import ConfigError, DataError, InputError
from vbm.io.camera_file import load_camera_with_calibration, load_rig_with_calibration


@pytest.fixture(scope="module")
def chess(shared_data: Path) -> Path:
    return shared_data / "opencv_stereo_chessboard"


def _opencv_reference(path: Path) -> dict[str, float]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    out = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
           "rms": fs.getNode("avg_reprojection_error").real(), "flags": int(fs.getNode("flags").real())}
    fs.release()
    return out


def test_reproduces_opencv_sample_calibration(chess: Path, tmp_path: Path) -> None:
    """Aspect ratio fixed and the classic detector + cornerSubPix, as OpenCV's calibration sample:
    fx within 0.5 % and RMS within 0.02 px of OpenCV's own left_intrinsics.yml."""
    ref = _opencv_reference(chess / "left_intrinsics.yml")
    assert ref["flags"] & cv2.CALIB_FIX_ASPECT_RATIO          # the reference was made with -a
    res = calibrate([str(chess / "left*.jpg")], make_board("9x6", "25mm"), "opencv", fix_aspect_ratio=True,
                    output=tmp_path / "camera.yaml",
                    config={"detection": {"detector": "classic"}, "screening": {"enabled": False}})
    cam = res.fit.camera
    assert len(res.fit.view_names) == 13 and not res.detections.not_found
    assert abs(cam["fx"] / ref["fx"] - 1) < 0.005
    assert cam["fx"] == pytest.approx(cam["fy"], rel=1e-12)
    assert abs(res.rms - ref["rms"]) < 0.02
    assert abs(cam["cx"] - ref["cx"]) < 1.0 and abs(cam["cy"] - ref["cy"]) < 1.0
    # uncertainties reported and plausible (OpenCV's standard deviations, px)
    assert 0 < res.fit.std["fx"] < 5 and 0 < res.fit.std["cx"] < 5
    # vbm's own default (SB + cornerSubPix with a window that stays inside a square, screening)
    # does better than the sample on the same images: its fixed 23-px window spoils left02.jpg.
    own = calibrate([str(chess / "left*.jpg")], make_board("9x6", "25mm"), "opencv", fix_aspect_ratio=True)
    assert own.rms < 0.25 < ref["rms"]
    assert abs(own.fit.camera["fx"] / ref["fx"] - 1) < 0.01
    camera, calib = load_camera_with_calibration(tmp_path / "camera.yaml")
    assert camera.model_name == "opencv" and camera.fx == pytest.approx(cam["fx"])
    assert calib["rms_px"] == pytest.approx(res.rms) and calib["images_used"] == 13
    assert calib["board"]["inner_corners"] == [9, 6] and calib["board"]["square"] == pytest.approx(0.025)
    assert calib["vbm_version"] and re.match(r"\d{4}-\d\d-\d\dT", calib["date"])


def test_stereo_rig_cli(chess: Path, tmp_path: Path, capsys) -> None:
    """The stereo pair calibrates to a rig whose baseline and RMS are printed and written."""
    out = tmp_path / "rig.yaml"
    rc = main(["-q", "calibrate", str(chess / "left*.jpg"), "--right", str(chess / "right*.jpg"),
               "--board", "9x6", "--square", "25mm", "--model", "opencv", "-o", str(out),
               "--report", str(tmp_path / "rep")])
    assert rc == 0
    text = capsys.readouterr().out
    print(text)
    m = re.search(r"stereo: (\d+) pairs, baseline ([0-9.]+) mm, RMS ([0-9.]+) px", text)
    assert m, text
    pairs, baseline_mm, rms = int(m.group(1)), float(m.group(2)), float(m.group(3))
    rig, calib = load_rig_with_calibration(out)
    assert pairs == 13
    assert rig.baseline * 1e3 == pytest.approx(baseline_mm, abs=0.01)
    assert calib["stereo_rms_px"] == pytest.approx(rms, abs=1e-4)
    assert rms < 0.5
    # OpenCV's stereo sample pair is a side-by-side rig: the right camera sits along −x of the left's
    # frame (t = −R C_right), about 8 cm away; both views of each corner must agree with it.
    assert 0.06 < rig.baseline < 0.11 and abs(rig.t[0]) > 0.9 * rig.baseline and rig.t[0] < 0
    # independent check: triangulating the first pair's corners with the rig gives a 25 mm grid
    from vbm.calibrate.frames import detect_inputs
    from vbm.config import load_config
    brd = make_board("9x6", "25mm")
    cfg = load_config("calibrate")
    L = detect_inputs([str(chess / "left01.jpg")], brd, cfg).views[0]
    R = detect_inputs([str(chess / "right01.jpg")], brd, cfg).views[0]
    from vbm.calibrate.stereo import pair_views
    (L, R), = pair_views([L], [R], {L.name: 0}, {R.name: 0}, brd)
    K1, d1 = rig.left.K, rig.left.dist_coeffs
    K2, d2 = rig.right.K, rig.right.dist_coeffs
    P1 = K1 @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K2 @ np.hstack([rig.R, rig.t[:, None]])
    u1 = cv2.undistortPoints(L.corners.reshape(-1, 1, 2), K1, d1, P=K1).reshape(-1, 2)
    u2 = cv2.undistortPoints(R.corners.reshape(-1, 1, 2), K2, d2, P=K2).reshape(-1, 2)
    X = cv2.triangulatePoints(P1, P2, u1.T, u2.T)
    X = (X[:3] / X[3]).T.reshape(6, 9, 3)
    step = np.linalg.norm(np.diff(X, axis=1), axis=2)
    assert np.median(step) == pytest.approx(0.025, rel=0.01)
    per = pd.read_csv(tmp_path / "rep" / "per_image.csv")
    assert len(per) == 13 and (per["rms_px"] > 0).all()


def test_auto_model_and_report(chess: Path, tmp_path: Path, capsys) -> None:
    """--model auto chooses by held-out error and says why; the report has its tables and plots."""
    rc = main(["calibrate", str(chess / "left*.jpg"), "--board", "9x6", "--square", "2.5cm",
               "-o", str(tmp_path / "camera.yaml"), "--report", str(tmp_path / "rep")])
    assert rc == 0
    cap = capsys.readouterr()
    assert "held-out" in cap.out and "model: " in cap.out and "RMS reprojection error" in cap.out
    choice = pd.read_csv(tmp_path / "rep" / "model_choice.csv")
    assert set(choice["model"]) == {"pinhole", "opencv", "rational", "fisheye"}
    chosen = re.search(r"model: (\w+)", cap.out).group(1)
    best = choice.loc[choice["heldout_rms_px"].idxmin()]
    # the chosen model is within the 3 % margin of the best held-out error (simplest such model)
    assert choice.set_index("model").loc[chosen, "heldout_rms_px"] <= best["heldout_rms_px"] * 1.03 + 1e-12
    # pinhole cannot explain this lens's barrel distortion
    assert choice.set_index("model").loc["pinhole", "heldout_rms_px"] > 1.0
    for name in ("report.md", "per_image.csv", "parameters.csv", "residuals.png", "coverage.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 0
    params = pd.read_csv(tmp_path / "rep" / "parameters.csv")
    assert {"fx", "fy", "cx", "cy", "k1"} <= set(params["name"]) and params["std"].notna().sum() >= 4
    # warnings go to stderr: these 13 views leave the image corners empty
    assert "poor coverage" in cap.err


@pytest.mark.parametrize("case", ["no_board", "wrong_size", "unreadable", "missing", "bad_square"])
def test_bad_input_one_line(case: str, chess: Path, tmp_path: Path, capsys) -> None:
    """Bad input: one clear line on stderr naming the problem, exit code 2, no output file."""
    args = ["--board", "9x6", "--square", "25mm"]
    if case == "no_board":
        for i in range(3):
            cv2.imwrite(str(tmp_path / f"blank{i}.png"), np.full((480, 640), 128, np.uint8))
        inputs = [str(tmp_path / "blank*.png")]
        expect = "was not found in 3 images"
    elif case == "wrong_size":
        for n in ("left01.jpg", "left02.jpg", "left03.jpg"):
            shutil.copy(chess / n, tmp_path / n)
        inputs = [str(tmp_path)]
        args = ["--board", "8x6", "--square", "25mm"]
        expect = "wrong board size"
    elif case == "unreadable":
        for i in range(2):
            (tmp_path / f"broken{i}.png").write_bytes(b"not a png at all")
        inputs = [str(tmp_path / "broken0.png"), str(tmp_path / "broken1.png")]
        expect = "could be read"
    elif case == "missing":
        inputs = [str(tmp_path / "nothing_here.png")]
        expect = "file not found"
    else:
        inputs = [str(chess / "left01.jpg")]
        args = ["--board", "9x6", "--square", "25 furlongs"]
        expect = "field 'square'"
    out = tmp_path / "camera.yaml"
    rc = main(["-q", "calibrate", *inputs, *args, "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("vbm: error:"), err
    assert expect in err, err
    assert not out.exists()


def test_some_images_without_board_are_listed(chess: Path, tmp_path: Path, capsys) -> None:
    for n in ("left01.jpg", "left02.jpg", "left03.jpg", "left04.jpg", "left05.jpg"):
        shutil.copy(chess / n, tmp_path / n)
    cv2.imwrite(str(tmp_path / "left99_blank.png"), np.full((480, 640), 90, np.uint8))
    rc = main(["-q", "calibrate", str(tmp_path), "--board", "9x6", "--square", "25mm", "--model", "opencv",
               "-o", str(tmp_path / "c.yaml")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "board not found in 1 image(s)" in out and "left99_blank.png" in out
    assert "5 views used of 6 searched" in out


def test_video_input_chooses_spread_frames(chess: Path, tmp_path: Path, capsys) -> None:
    """A video of the board: frames are chosen automatically and the frames used are listed."""
    path = tmp_path / "board.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    assert w.isOpened()
    files = sorted(chess.glob("left*.jpg"))
    for f in files:
        img = cv2.imread(str(f))
        for _ in range(3):                     # each view held for 3 frames: near-duplicates to skip
            w.write(img)
    w.release()
    rc = main(["-q", "calibrate", str(path), "--board", "9x6", "--square", "25mm", "--model", "opencv",
               "--detector", "classic", "-o", str(tmp_path / "c.yaml"), "--config", str(_cfg(tmp_path, 10))])
    out = capsys.readouterr().out
    assert rc == 0, out
    m = re.search(r"video frames used: ([0-9, ]+)", out)
    assert m, out
    frames = [int(x) for x in m.group(1).split(",")]
    # 10 chosen; the classic detector's fixed window may spoil one (left02), which the robust fit drops
    key = "dropped by the robust fit"
    rejected = len(re.findall(r"board\.avi#\d+", out.split(key)[1].splitlines()[0])) if key in out else 0
    assert len(frames) + rejected == 10 and rejected <= 1
    # spread: the frames come from different board views (no near-duplicate pair)
    assert len({f // 3 for f in frames}) == len(frames)


def _cfg(tmp_path: Path, max_frames: int) -> Path:
    p = tmp_path / "cal.yaml"
    p.write_text(f"video:\n  max_frames: {max_frames}\n  candidate_frames: 100\n")
    return p


def test_board_parsing() -> None:
    assert parse_length("25mm") == pytest.approx(0.025)
    assert parse_length("2.5cm") == pytest.approx(0.025)
    assert parse_length("0.025") == pytest.approx(0.025)
    assert parse_board_size("9x6") == (9, 6)
    with pytest.raises(ConfigError, match="inner corners"):
        parse_board_size("nine by six")
    with pytest.raises(ConfigError):
        parse_length("-3mm")
    b = board_from_dict({"type": "chessboard", "squares": [11, 7], "inner_corners": [10, 6], "square": 0.0198})
    assert (b.cols, b.rows) == (10, 6) and b.object_points().shape == (60, 3)
    b2 = board_from_dict({"type": "chessboard", "squares": [11, 7], "square": "19.8mm"})
    assert (b2.cols, b2.rows) == (10, 6)
    with pytest.raises(InputError, match="square"):
        board_from_dict({"type": "chessboard", "squares": [11, 7]})
    ch = make_board("6x4", "40mm", "charuco", "30mm", "DICT_4X4_50")
    assert ch.object_points().shape == (24, 3)


def test_charuco_synthetic_images(tmp_path: Path) -> None:
    """ChArUco boards: rendered by homographies of OpenCV's board image, detected and calibrated."""
    board = make_board("6x4", "40mm", "charuco", "30mm", "DICT_4X4_50")
    cb = board.charuco_board()
    px_per_m = 2000.0
    img = cb.generateImage((int(7 * 0.04 * px_per_m), int(5 * 0.04 * px_per_m)), marginSize=0)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    rng = np.random.default_rng(3)
    n = 0
    for i in range(12):
        rv = rng.normal(0, 0.35, 3)
        t = np.array([rng.uniform(-0.12, 0.0), rng.uniform(-0.08, -0.02), rng.uniform(0.55, 0.8)])
        R = cv2.Rodrigues(rv)[0]
        # board pixel (u, v) -> board metres (u, v) / px_per_m -> image by K [r1 r2 t]
        H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ np.diag([1 / px_per_m, 1 / px_per_m, 1])
        warped = cv2.warpPerspective(img, H, (640, 480), flags=cv2.INTER_AREA, borderValue=255)
        cv2.imwrite(str(tmp_path / f"ch{i:02d}.png"), cv2.GaussianBlur(warped, (3, 3), 0.6))
        n += 1
    res = calibrate([str(tmp_path / "ch*.png")], board, "pinhole")
    assert len(res.fit.view_names) >= 8
    assert res.fit.camera["fx"] == pytest.approx(700, rel=0.01)
    assert res.fit.camera["cx"] == pytest.approx(320, abs=4) and res.fit.camera["cy"] == pytest.approx(240, abs=4)
    assert res.rms < 0.5
    with pytest.raises(DataError):
        calibrate([str(tmp_path / "ch*.png")], make_board("6x4", "40mm", "charuco", "30mm", "DICT_5X5_100"),
                  "pinhole")


def test_stereo_from_two_videos(chess: Path, tmp_path: Path, capsys) -> None:
    """Left and right videos: frames pair by index, a spread subset of pairs is used, rig as from images."""
    for side in ("left", "right"):
        w = cv2.VideoWriter(str(tmp_path / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
        assert w.isOpened()
        for f in sorted(chess.glob(f"{side}*.jpg")):
            img = cv2.imread(str(f))
            for _ in range(2):
                w.write(img)
        w.release()
    cfg = tmp_path / "cal.yaml"
    cfg.write_text("video:\n  max_frames: 10\n")
    rc = main(["-q", "calibrate", str(tmp_path / "left.avi"), "--right", str(tmp_path / "right.avi"),
               "--board", "9x6", "--square", "25mm", "--model", "opencv", "--config", str(cfg),
               "-o", str(tmp_path / "rig.yaml")])
    out = capsys.readouterr().out
    assert rc == 0, out
    m = re.search(r"stereo: (\d+) pairs, baseline ([0-9.]+) mm, RMS ([0-9.]+) px", out)
    assert m, out
    assert int(m.group(1)) == 10
    assert 75 < float(m.group(2)) < 92 and float(m.group(3)) < 0.5


def test_gopro_wide_angle_2_7k_boards(shared_data: Path) -> None:
    """A real GoPro 2.7K wide-angle set (20 frames, 2704×1520; OpenCV's detectors find the board in 17):
    every board found, a wide-angle model chosen by held-out error, and the focal length of OpenCV's own
    fit on the same images (shared/data README: calibrateCamera fx 1216, fisheye.calibrate fx 1228,
    RMS 0.53 / 0.55 px). 2026-12-18: 20 of 20 views, fisheye, RMS 0.532 px, fx 1230.1."""
    res = calibrate([str(shared_data / "gopro_chessboard_air")], make_board("9x6", "9.35mm"), "auto")
    assert len(res.fit.view_names) >= 17
    assert res.fit.camera["model"] in ("fisheye", "rational")     # the lens is far beyond k1..k3 + p
    assert res.rms < 0.6
    assert 1205 < res.fit.camera["fx"] < 1245
    assert abs(res.fit.camera["cx"] - 2704 / 2) < 30 and abs(res.fit.camera["cy"] - 1520 / 2) < 30
