"""Bad input from the hardening probe (issue 18): each case gets one ``vbm: error:`` line and a
non-zero exit, never a traceback, a hang, a silent wrong result or a lost file."""
from __future__ import annotations

from pathlib import Path

import pytest

from cli import main as cli_main

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"


def vbm(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    """Run ``vbm ARGS`` in this process; (exit code, stderr)."""
    rc = cli_main.main([str(a) for a in args])
    return rc, capsys.readouterr().err


def one_error_line(err: str) -> str:
    """The single ``vbm: error:`` line of ``err`` (asserting there is exactly one and no traceback)."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("vbm: error:")]
    assert len(lines) == 1, err
    assert "np.float" not in lines[0] and "np.int" not in lines[0], lines[0]   # numbers as a user writes them
    return lines[0]


def alias_bomb(depth: int = 8, width: int = 9) -> str:
    """A ~1 KB YAML whose aliases expand to width**depth values."""
    lines = [f"a0: &a0 [{', '.join(['x'] * width)}]"]
    for i in range(1, depth + 1):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]")
    return "\n".join(lines) + f"\ntracking: {{bomb: *a{depth}}}\n"


# ------------------------------------------------------------------ 1. config alias bomb, unknown keys

def test_track_refuses_an_alias_bomb_config(tmp_path, capsys):
    cfg = tmp_path / "bomb.yaml"
    cfg.write_text(alias_bomb())
    rc, err = vbm(capsys, "track", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml",
                  "--config", cfg, "-o", tmp_path / "run")
    assert rc == 2
    assert "expands to more than" in one_error_line(err)
    assert not (tmp_path / "run").exists()


def test_batch_refuses_an_alias_bomb_in_overrides(tmp_path, capsys):
    camp = tmp_path / "campaign.yaml"
    camp.write_text(alias_bomb().replace("tracking:", "x:") + "dives:\n  - {name: d1, video: v.mp4, "
                    "camera: c.yaml, overrides: {tracking: *a8}}\n")
    rc, err = vbm(capsys, "batch", camp, "-o", tmp_path / "out")
    assert rc == 2 and "expands to more than" in one_error_line(err)


@pytest.mark.parametrize("override, expected", [
    ("trackng: {min_inliers: 3}", "field 'trackng': unknown setting"),
    ("tracking: {min_inlier: 3}", "field 'tracking.min_inlier': unknown setting"),
    ("tracking: {min_inliers: abc}", "field 'tracking.min_inliers': expected a number (default 25), got 'abc'"),
    ("tracking: 3", "field 'tracking': expected a mapping"),
    # a negative count or threshold reached Ceres' / OpenCV's own checks (a C++ message and a traceback)
    ("refinement: {ba_iterations: -3}", "field 'refinement.ba_iterations': expected a number >= 0 (default 3), got -3"),
    ("refinement: {huber_px: -1.0}", "field 'refinement.huber_px': expected a number >= 0"),
    ("refinement: {fast_klt_levels: -2}", "field 'refinement.fast_klt_levels': expected a number >= -1"),
    # a Huber scale of 0 made every residual cost nothing: exit 0 and a map the BA never moved
    ("mapping: {huber_px: 0}", "field 'mapping.huber_px': expected a number > 0 (default 2.0), got 0"),
    ("klt: {window: 0}", "field 'klt.window': expected a number > 0"),
])
def test_track_config_and_batch_overrides_refuse_unknown_or_mistyped_settings(tmp_path, capsys, override,
                                                                             expected):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(override + "\n")
    rc, err = vbm(capsys, "track", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml",
                  "--config", cfg, "-o", tmp_path / "run")
    assert rc == 2 and expected in one_error_line(err)
    camp = tmp_path / "campaign.yaml"
    camp.write_text(f"dives:\n  - name: d1\n    video: {SAMPLE / 'video.mp4'}\n"
                    f"    camera: {SAMPLE / 'camera_true.yaml'}\n    overrides: {{{override}}}\n")
    rc, err = vbm(capsys, "batch", camp, "-o", tmp_path / "out")
    line = one_error_line(err)
    assert rc == 2 and "dives[0].overrides" in line and expected.split(": ", 1)[1] in line
    assert not (tmp_path / "out" / "d1").exists()


@pytest.mark.parametrize("override, expected", [
    # vbm map read --config unchecked: a misspelt key built the whole map with the default, a 0 or a
    # negative size failed minutes later as a ZeroDivisionError or inside OpenCV
    ("depth: {scael: 0.25}", "field 'depth.scael': unknown setting"),
    ("depth: {scale: 0}", "field 'depth.scale': expected a number > 0 (default 0.5), got 0"),
    ("depth: {window_px: -3}", "field 'depth.window_px': expected a number >= 0"),
    ("coverage: {max_cells: -5}", "field 'coverage.max_cells': expected a number >= 0"),
    ("fusion: {voxel_gsd: fine}", "field 'fusion.voxel_gsd': expected a number"),
])
def test_map_config_refuses_unknown_mistyped_or_nonpositive_settings(tmp_path, capsys, override, expected):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(override + "\n")
    run = tmp_path / "run"
    run.mkdir()
    rc, err = vbm(capsys, "map", run, "--config", cfg, "-o", tmp_path / "map")
    assert rc == 2 and expected in one_error_line(err)
    assert not (tmp_path / "map").exists()


@pytest.mark.parametrize("command, text, expected", [
    ("markers", "detecton: {}", "field 'detecton': unknown setting"),
    ("calibrate", "detecton: {}", "field 'detecton': unknown setting"),
    # negative sizes reached OpenCV's own checks
    ("markers", "detection: {corner_refinement_win_size: -5}",
     "field 'detection.corner_refinement_win_size': expected a number >= 0"),
    ("calibrate", "detection: {subpix_window: -11}", "field 'detection.subpix_window': expected a number >= 0"),
])
def test_markers_and_calibrate_configs_refuse_unknown_sections(tmp_path, capsys, command, text, expected):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(text + "\n")
    if command == "markers":
        args = ["markers", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml",
                "--layout", SAMPLE / "markers_layout.yaml", "-o", tmp_path / "m.csv"]
    else:
        args = ["calibrate", SAMPLE / "calib" / "water", "--board-file", SAMPLE / "calib" / "board.yaml",
                "-o", tmp_path / "cam.yaml"]
    rc, err = vbm(capsys, *args, "--config", cfg)
    assert rc == 2 and expected in one_error_line(err)


# ------------------------------------------------------------------ 5. deeply nested YAML, 11. duplicate keys

def _yaml_inputs(tmp_path: Path, text: str) -> list[list]:
    """One command line per YAML reader, each reading ``text`` as that file."""
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    return [
        ["track", SAMPLE / "video.mp4", "--camera", f, "-o", tmp_path / "r1"],                      # camera
        ["track", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml", "--config", f,
         "-o", tmp_path / "r2"],                                                                  # config
        ["markers", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml", "--layout", f,
         "-o", tmp_path / "m.csv"],                                                               # layout
        ["simulate", f, "-o", tmp_path / "sim"],                                    # scenario
        ["batch", f, "-o", tmp_path / "b"],                                                       # campaign
        ["calibrate", SAMPLE / "calib" / "water", "--board-file", f, "-o", tmp_path / "c.yaml"],  # board
    ]


@pytest.mark.parametrize("reader", range(6))
def test_every_yaml_reader_refuses_deep_nesting(tmp_path, capsys, reader):
    args = _yaml_inputs(tmp_path, "a: " + "[" * 3000 + "]" * 3000 + "\n")[reader]
    rc, err = vbm(capsys, *args)
    assert rc == 2 and "nested deeper than" in one_error_line(err)


@pytest.mark.parametrize("reader", range(6))
def test_every_yaml_reader_refuses_duplicate_keys(tmp_path, capsys, reader):
    args = _yaml_inputs(tmp_path, "fx: 500\nfx: 600\n")[reader]
    rc, err = vbm(capsys, *args)
    assert rc == 2 and "line 2: duplicate key 'fx' (also on line 1)" in one_error_line(err)


# ------------------------------------------------------------------ 2. mixed frame sizes in a folder

@pytest.fixture
def mixed_folder(tmp_path: Path) -> Path:
    """Six sample_data frames, the fourth shrunk to 320×240."""
    import cv2

    folder = tmp_path / "mixed"
    folder.mkdir()
    cap = cv2.VideoCapture(str(SAMPLE / "video.mp4"))
    for i in range(6):
        ok, img = cap.read()
        assert ok
        cv2.imwrite(str(folder / f"f{i:03d}.png"), cv2.resize(img, (320, 240)) if i == 3 else img)
    cap.release()
    return folder


@pytest.mark.parametrize("command", ["markers", "track"])
def test_a_frame_of_another_size_is_refused(tmp_path, capsys, mixed_folder, command):
    out = tmp_path / ("m.csv" if command == "markers" else "run")
    extra = ["--layout", SAMPLE / "markers_layout.yaml"] if command == "markers" else []
    rc, err = vbm(capsys, command, mixed_folder, "--camera", SAMPLE / "camera_true.yaml", *extra, "-o", out)
    assert rc == 2
    assert "f003.png: image is 320×240 px but f000.png is 640×480 px" in one_error_line(err)


# ------------------------------------------------------------------ 3. degenerate ground truth

@pytest.mark.parametrize("constant", ["ground truth", "estimate"])
def test_evaluate_refuses_a_trajectory_whose_positions_are_all_equal(tmp_path, capsys, constant):
    lines = (SAMPLE / "ground_truth.csv").read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]
    for r in rows:
        r[2:5] = ["1.0", "2.0", "3.0"]
    flat = tmp_path / "flat.csv"
    flat.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    est, gt = (SAMPLE / "ground_truth.csv", flat) if constant == "ground truth" else (flat, SAMPLE / "ground_truth.csv")
    rc, err = vbm(capsys, "evaluate", est, "-g", gt, "-o", tmp_path / "report")
    side = "ground-truth" if constant == "ground truth" else "estimated"
    assert rc == 2 and f"the {side} positions are all equal" in one_error_line(err)


# ------------------------------------------------------------------ 4. an output that is an input

def test_markers_refuses_to_write_over_its_video_or_layout(tmp_path, capsys):
    import shutil

    video = tmp_path / "dive.mp4"
    layout = tmp_path / "layout.yaml"
    shutil.copy(SAMPLE / "video.mp4", video)
    shutil.copy(SAMPLE / "markers_layout.yaml", layout)
    before = video.stat().st_size, layout.read_bytes()
    for target, name in ((video, "VIDEO"), (layout, "--layout")):
        rc, err = vbm(capsys, "markers", video, "--camera", SAMPLE / "camera_true.yaml", "--layout", layout,
                      "-o", target)
        assert rc == 2 and f"the output is the {name} input" in one_error_line(err)
    assert (video.stat().st_size, layout.read_bytes()) == before


def test_calibrate_refuses_to_write_over_a_board_image(tmp_path, capsys):
    import shutil

    images = tmp_path / "water"
    shutil.copytree(SAMPLE / "calib" / "water", images)
    first = sorted(images.iterdir())[0]
    data = first.read_bytes()
    rc, err = vbm(capsys, "calibrate", images, "--board-file", SAMPLE / "calib" / "board.yaml", "-o", first)
    assert rc == 2 and "the output is the board image input" in one_error_line(err)
    assert first.read_bytes() == data


def test_evaluate_refuses_a_report_folder_holding_the_ground_truth(tmp_path, capsys):
    report = tmp_path / "report"
    report.mkdir()
    gt = report / "summary.csv"   # the name of a report file
    gt.write_bytes((SAMPLE / "ground_truth.csv").read_bytes())
    rc, err = vbm(capsys, "evaluate", SAMPLE / "ground_truth.csv", "-g", gt, "-o", report, "--no-plots")
    assert rc == 2 and "holds the --ground-truth input" in one_error_line(err)
    assert gt.read_bytes() == (SAMPLE / "ground_truth.csv").read_bytes()


@pytest.mark.parametrize("command", ["track", "simulate"])
def test_track_and_simulate_refuse_an_output_folder_holding_an_input(tmp_path, capsys, command):
    import shutil

    shutil.copy(SAMPLE / "camera_true.yaml", tmp_path / "camera.yaml")
    (tmp_path / "scenario.yaml").write_text("frames: 3\n")
    if command == "track":
        args = ["track", SAMPLE / "video.mp4", "--camera", tmp_path / "camera.yaml", "-o", tmp_path]
    else:
        args = ["simulate", tmp_path / "scenario.yaml", "-o", tmp_path]
    rc, err = vbm(capsys, *args)
    assert rc == 2 and "the output folder holds the" in one_error_line(err)


# ------------------------------------------------------------------ 8. PLY reference surfaces, 11. stale map table

def _mesh_and_points(tmp_path: Path) -> tuple[Path, Path]:
    import numpy as np
    import open3d as o3d

    from vbm.io.ply import write_point_cloud

    mesh = tmp_path / "mesh.ply"
    o3d.io.write_triangle_mesh(str(mesh), o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.1))
    pts = tmp_path / "map.ply"
    write_point_cloud(pts, np.random.default_rng(0).uniform(0.0, 1.0, (50, 3)))
    return mesh, pts


@pytest.mark.parametrize("cut", ["header only", "half the vertices", "last face"])
def test_evaluate_refuses_a_truncated_reference_surface(tmp_path, capsys, cut):
    mesh, pts = _mesh_and_points(tmp_path)
    data = mesh.read_bytes()
    body = data.index(b"end_header\n") + len(b"end_header\n")
    end = {"header only": body, "half the vertices": body + 100, "last face": len(data) - 20}[cut]
    mesh.write_bytes(data[:end])
    rc, err = vbm(capsys, "evaluate", SAMPLE / "ground_truth.csv", "-g", SAMPLE / "ground_truth.csv",
                  "--map", pts, "--reference-surface", mesh, "--no-plots", "-o", tmp_path / "report")
    assert rc == 2 and "PLY file is truncated" in one_error_line(err)


def test_a_reused_report_folder_drops_the_earlier_map_table(tmp_path, capsys):
    mesh, pts = _mesh_and_points(tmp_path)
    common = ["evaluate", SAMPLE / "ground_truth.csv", "-g", SAMPLE / "ground_truth.csv", "--no-plots",
              "-o", tmp_path / "report"]
    assert vbm(capsys, *common, "--map", pts, "--reference-surface", mesh)[0] == 0
    assert (tmp_path / "report" / "map_accuracy.csv").is_file()
    assert vbm(capsys, *common)[0] == 0
    assert not (tmp_path / "report" / "map_accuracy.csv").exists()


# ------------------------------------------------------------------ 8. other tracebacks, 11. NaN in a scenario

@pytest.mark.parametrize("setting, expected", [
    ("fps: abc", "field 'fps': expected a number > 0, got 'abc'"),
    ("duration_s: 0", "field 'duration_s': expected a number > 0, got 0"),
    ("water_depth: .nan", "field 'water_depth': expected a finite number, got nan"),
    ("motion: {waypoints: abc}", "a setting has the wrong type or value"),
])
def test_simulate_refuses_bad_scenario_numbers(tmp_path, capsys, setting, expected):
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(f"extends: basin\n{setting}\n")
    rc, err = vbm(capsys, "simulate", scenario, "-o", tmp_path / "sim", "--frames", "2")
    assert rc == 2 and expected in one_error_line(err)
    assert not (tmp_path / "sim" / "dataset.json").exists()


@pytest.mark.parametrize("board", ["--board 2x2", "inner_corners: [1, 0]", "squares: [3, 2]"])
def test_calibrate_refuses_a_board_too_small_to_detect(tmp_path, capsys, board):
    if board.startswith("--"):
        args = ["--board", "2x2", "--square", "25mm"]
    else:
        f = tmp_path / "board.yaml"
        f.write_text(f"type: chessboard\n{board}\nsquare: 0.02\n")
        args = ["--board-file", f]
    rc, err = vbm(capsys, "calibrate", SAMPLE / "calib" / "water", *args, "-o", tmp_path / "cam.yaml")
    assert rc == 2 and "a board needs at least 3x3 inner corners" in one_error_line(err)


def test_a_filestorage_matrix_with_the_wrong_number_of_values_is_refused(tmp_path, capsys):
    cam = tmp_path / "cam.yml"
    cam.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
                   "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
                   "   data: [ 500., 0., 320., 500., 240. ]\n"
                   "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
                   "   data: [ 0., 0., 0., 0., 0. ]\n")
    rc, err = vbm(capsys, "track", SAMPLE / "video.mp4", "--camera", cam, "-o", tmp_path / "run")
    assert rc == 2 and "field 'camera_matrix': an !!opencv-matrix whose data" in one_error_line(err)


# ------------------------------------------------------------------ 6. disk full, 7. read-only output folder

def _fail_writes_under(monkeypatch, folder: Path, err: int) -> None:
    """Make fsync (every atomic write) and mkstemp fail with ``err`` for files under ``folder``."""
    import errno as _errno
    import os
    import tempfile

    real_fsync, real_mkstemp = os.fsync, tempfile.mkstemp

    def fsync(fd: int) -> None:
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(folder)):
            raise OSError(err, os.strerror(err))
        real_fsync(fd)

    def mkstemp(*args, dir=None, **kwargs):
        if err != _errno.ENOSPC and dir is not None and str(Path(dir).resolve()).startswith(str(folder)):
            raise OSError(err, os.strerror(err), str(dir))
        return real_mkstemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


def test_disk_full_is_one_line_and_keeps_the_earlier_report(tmp_path, capsys, monkeypatch):
    import errno

    report = tmp_path / "report"
    args = ["evaluate", SAMPLE / "ground_truth.csv", "-g", SAMPLE / "ground_truth.csv", "--no-plots", "-o", report]
    assert vbm(capsys, *args)[0] == 0
    before = {p.name: p.read_bytes() for p in report.iterdir()}
    _fail_writes_under(monkeypatch, report.resolve(), errno.ENOSPC)
    rc, err = vbm(capsys, *args, "--align", "se3")
    assert rc == 2 and f"disk full at {report.resolve()}" in one_error_line(err)
    assert {p.name: p.read_bytes() for p in report.iterdir()} == before   # no temp files left either


@pytest.mark.parametrize("command", ["track", "markers", "evaluate"])
def test_a_read_only_output_folder_fails_before_any_work(tmp_path, capsys, monkeypatch, command):
    import errno

    out = tmp_path / "ro"
    out.mkdir()
    _fail_writes_under(monkeypatch, out.resolve(), errno.EROFS)
    import vbm.io.video as video

    def no_reading(*a, **k):
        raise AssertionError("the input was read before the output folder was checked")
    monkeypatch.setattr(video.FrameReader, "__iter__", no_reading)
    args = {"track": ["track", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml", "-o", out / "run"],
            "markers": ["markers", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml",
                        "--layout", SAMPLE / "markers_layout.yaml", "-o", out / "m.csv"],
            "evaluate": ["evaluate", SAMPLE / "ground_truth.csv", "-g", SAMPLE / "ground_truth.csv",
                         "-o", out / "report"]}[command]
    rc, err = vbm(capsys, *args)
    assert rc == 2 and "cannot write in the output folder: Read-only file system" in one_error_line(err)


# ------------------------------------------------------------------ 9. interrupts

def test_sigterm_stops_track_like_ctrl_c_and_keeps_the_partial_run(tmp_path):
    import fcntl
    import json
    import os
    import pty
    import select
    import signal
    import struct
    import subprocess
    import sys
    import termios

    out = tmp_path / "run"
    exe = Path(sys.executable).parent / "vbm"
    # stderr on a terminal, as a user's: the progress bar says when frames are being tracked (the
    # set-up before the loop keeps nothing to save)
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))   # no bar on 0 columns
    proc = subprocess.Popen([str(exe), "track", str(SAMPLE / "video.mp4"), "--camera",
                             str(SAMPLE / "camera_true.yaml"), "-o", str(out)],
                            stderr=slave, stdout=subprocess.DEVNULL, cwd=REPO)
    os.close(slave)
    seen, sent = b"", False
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                chunk = os.read(master, 4096)
            except OSError:           # the child closed the terminal: it has ended
                break
            if not chunk:
                break
            seen += chunk
        if not sent and b" tracked map " in seen:     # the bar's note every 10 frames: tracking under way
            proc.send_signal(signal.SIGTERM)
            sent = True
        if proc.poll() is not None and not ready:
            break
    os.close(master)
    proc.wait(timeout=600)
    err = seen.decode(errors="replace").replace("\r", "\n")
    assert sent, err
    assert proc.returncode == 130, err
    assert "vbm: interrupted" in err and "Traceback" not in err and "SIGTERM" not in err.replace(
        "signal SIGTERM", ""), err
    run = json.loads((out / "run.json").read_text())
    assert run["interrupted"] is True
    assert (out / "trajectory.csv").is_file()


def test_a_second_interrupt_during_the_partial_save_still_writes_run_json(tmp_path, monkeypatch):
    import cv2

    from second_interrupt import interrupt_again_while_saving
    from vbm.slam import track_video

    cap = cv2.VideoCapture(str(SAMPLE / "video.mp4"))

    def frames():
        from types import SimpleNamespace
        for i in range(5):
            ok, img = cap.read()
            yield SimpleNamespace(index=i, timestamp=i / 30.0, image=img)
        raise KeyboardInterrupt   # the first Ctrl-C

    interrupt_again_while_saving(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        track_video(frames(), SAMPLE / "camera_true.yaml", {"frontend": {"auto_mask": {"enabled": False}}},
                    tmp_path / "run")
    assert (tmp_path / "run" / "run.json").is_file()
    assert (tmp_path / "run" / "trajectory.csv").read_text().count("\n") == 6


def _sample_frames(n: int, interrupt: bool = False):
    """The first ``n`` sample_data frames as a frame source; then a Ctrl-C if ``interrupt``."""
    from types import SimpleNamespace

    import cv2

    cap = cv2.VideoCapture(str(SAMPLE / "video.mp4"))
    for i in range(n):
        ok, img = cap.read()
        yield SimpleNamespace(index=i, timestamp=i / 30.0, image=img)
    cap.release()
    if interrupt:
        raise KeyboardInterrupt


NO_AUTO_MASK = {"frontend": {"auto_mask": {"enabled": False}}}


def test_an_interrupted_or_failed_rerun_keeps_the_earlier_complete_run(tmp_path, monkeypatch):
    import errno
    import json

    from vbm.errors import InputError
    from vbm.slam import track_video

    run = tmp_path / "run"
    track_video(_sample_frames(6), SAMPLE / "camera_true.yaml", NO_AUTO_MASK, run)
    complete = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(KeyboardInterrupt):   # Ctrl-C on the re-run
        track_video(_sample_frames(3, interrupt=True), SAMPLE / "camera_true.yaml", NO_AUTO_MASK, run)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == complete
    assert json.loads((run / "interrupted" / "run.json").read_text())["interrupted"] is True
    assert (run / "interrupted" / "trajectory.csv").read_text().count("\n") == 4
    _fail_writes_under(monkeypatch, run.resolve(), errno.ENOSPC)   # the disk fills on the next re-run
    with pytest.raises(InputError, match="disk full at"):
        track_video(_sample_frames(4), SAMPLE / "camera_true.yaml", NO_AUTO_MASK, run)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == complete
    assert sorted(p.name for p in run.iterdir() if p.is_dir()) == ["colmap", "interrupted"]  # no staging left
    monkeypatch.undo()
    track_video(_sample_frames(4), SAMPLE / "camera_true.yaml", NO_AUTO_MASK, run)   # a complete re-run
    assert (run / "trajectory.csv").read_text().count("\n") == 5
    assert not (run / "interrupted").exists()




# ------------------------------------------------------------------ 10. empty results, 12. one-line usage errors

@pytest.fixture
def blank_video(tmp_path: Path) -> Path:
    """Twelve frames of flat grey at the sample camera's size: nothing to track, no marker."""
    import cv2
    import numpy as np

    path = tmp_path / "blank.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (640, 480))
    for _ in range(12):
        w.write(np.full((480, 640, 3), 90, np.uint8))
    w.release()
    return path


def test_track_with_no_frame_in_the_selected_range_fails_and_writes_nothing(tmp_path, capsys):
    rc, err = vbm(capsys, "track", SAMPLE / "video.mp4", "--camera", SAMPLE / "camera_true.yaml",
                  "--start", "100", "-o", tmp_path / "run")
    assert rc == 2 and "no frame to track" in one_error_line(err)
    assert not (tmp_path / "run").exists()


def test_track_with_no_pose_fails_but_keeps_the_run_for_inspection(tmp_path, capsys, blank_video):
    rc, err = vbm(capsys, "track", blank_video, "--camera", SAMPLE / "camera_true.yaml", "-o", tmp_path / "run")
    assert rc == 2 and "no frame could be given a pose" in one_error_line(err)
    assert (tmp_path / "run" / "run.json").is_file()


def test_markers_that_see_no_marker_fail(tmp_path, capsys, blank_video):
    rc, err = vbm(capsys, "markers", blank_video, "--camera", SAMPLE / "camera_true.yaml",
                  "--layout", SAMPLE / "markers_layout.yaml", "-o", tmp_path / "gt.csv")
    assert rc == 2 and "no marker of the layout was seen" in one_error_line(err)


def test_a_dive_with_no_pose_is_failed_in_the_campaign(tmp_path, blank_video):
    import pandas as pd

    from vbm.batch.campaign import load_campaign
    from vbm.batch.dive import run_dive

    (tmp_path / "c.yaml").write_text(f"defaults: {{camera: {SAMPLE / 'camera_true.yaml'}}}\n"
                                     f"dives:\n  - {{name: grey, video: {blank_video}}}\n")
    dive = load_campaign(tmp_path / "c.yaml").dives[0]
    outcome = run_dive(dive, tmp_path / "out")
    assert outcome.status == "failed" and "no frame could be given a pose" in outcome.error
    assert isinstance(pd.read_csv(tmp_path / "out" / "grey" / "trajectory.csv"), pd.DataFrame)


@pytest.mark.parametrize("args", [["track", "x.mp4", "-c", "cam.yaml"], ["trak"], ["track"],
                                  ["calibrate", "--board"]])
def test_usage_errors_are_one_line(capsys, args):
    rc, err = vbm(capsys, *args)
    assert rc == 2 and one_error_line(err) and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ 11. conflicting poses at one timestamp

@pytest.mark.parametrize("jump, refused", [(0.015, False), (2.0, True)])
def test_a_timestamp_with_two_far_apart_poses_is_refused(tmp_path, capsys, jump, refused):
    import numpy as np

    def row(i: int, dx: float = 0.0) -> str:   # a wavy path, ~1 cm between poses
        return f"{0.1 * i:.3f} {0.01 * i + dx:.5f} {0.05 * np.sin(i / 8):.5f} {0.02 * np.cos(i / 6):.5f} 0 0 0 1"

    rows = [row(i) for i in range(50)]
    rows.insert(21, row(20, jump))   # timestamp 2.0 s twice
    (tmp_path / "gt.tum").write_text("\n".join(rows) + "\n")
    rc, err = vbm(capsys, "evaluate", tmp_path / "gt.tum", "-g", tmp_path / "gt.tum", "--no-plots",
                  "-o", tmp_path / "report")
    if refused:
        assert rc == 2 and "two different poses at timestamp 2.0" in one_error_line(err)
    else:   # real ground truth (TUM fr2_desk) has such near-duplicates from timestamp rounding
        assert rc == 0, err


# ------------------------------------------------------------------ 12. messages that name the right thing

def test_messages_name_the_field_and_the_real_problem(tmp_path, capsys):
    from vbm.camera import camera_from_dict
    from vbm.errors import ConfigError
    from vbm.markers.layout import load_layout

    with pytest.raises(ConfigError, match="housing needs 'model: flatport'"):
        camera_from_dict({"model": "opencv", "width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320,
                          "cy": 240, "housing": {"distance": 0.01}})
    with pytest.raises(ConfigError, match="flat-port camera .*lens_model 'opencv'"):
        camera_from_dict({"model": "flatport", "lens_model": "opencv", "width": 640, "height": 480, "fx": 500,
                          "fy": 500, "cx": 320, "cy": 240, "foo": 1, "housing": {"distance": 0.01}})
    text = (SAMPLE / "markers_layout.yaml").read_text().replace("  - [0.11, 0.056, 0.0008]",
                                                                 "  - [.nan, 0.056, 0.0008]", 1)
    (tmp_path / "layout.yaml").write_text(text)
    with pytest.raises(ConfigError, match="1 NaN or infinite"):
        load_layout(tmp_path / "layout.yaml")
    (tmp_path / "s.yaml").write_text("extends: basin\ncamera:\n  lens:\n    hfov_deg: 200\nduration_s: 1\n")
    rc, err = vbm(capsys, "simulate", tmp_path / "s.yaml", "-o", tmp_path / "out")
    assert rc == 2 and "camera.lens.hfov_deg" in one_error_line(err)


def test_track_names_a_camera_file_given_as_a_video(tmp_path, capsys):
    """``vbm track video.mp4 camera.yaml`` (the camera as a second input) says to pass it as --camera."""
    rc, err = vbm(capsys, "track", SAMPLE / "video.mp4", SAMPLE / "camera_true.yaml", "-o", tmp_path / "run")
    assert rc == 2
    line = one_error_line(err)
    assert f"pass it as --camera {SAMPLE / 'camera_true.yaml'}" in line, line
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ an error no check foresaw

@pytest.mark.parametrize("verbose", [False, True])
def test_an_unforeseen_error_is_one_line_and_its_traceback_is_kept(tmp_path, capsys, monkeypatch, verbose):
    """A bug (or input no check knew) deep in a command: one ``vbm: internal error:`` line and exit 1;
    the traceback goes to a file the line names (``-v``: to the terminal) so a bug report has it."""
    import vbm.io.camera_file as camera_file

    def broken(*_a, **_k):
        raise ValueError("operands could not be broadcast together with shapes (3,) (4,)")

    monkeypatch.setattr(camera_file, "save_camera", broken)
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    args = ["rescale-camera", SAMPLE / "camera_true.yaml", "--size", "320x240", "-o", tmp_path / "c.yaml"]
    rc, err = vbm(capsys, *(["-v"] if verbose else []), *args)
    assert rc == 1
    lines = [ln for ln in err.splitlines() if ln.startswith("vbm: internal error:")]
    assert len(lines) == 1, err
    assert "ValueError: operands could not be broadcast" in lines[0]
    if verbose:
        assert "Traceback" in err and "broken" in err
    else:
        assert "Traceback" not in err
        logs = list(tmp_path.glob("vbm-error-*.txt"))
        assert len(logs) == 1 and str(logs[0]) in lines[0]
        text = logs[0].read_text()
        assert "Traceback" in text and "in broken" in text and "rescale-camera" in text


def test_every_positive_setting_names_a_number_of_the_track_config():
    """SETTING_POSITIVE's names are real keys (a misspelt one would silently check nothing)."""
    from vbm.config import SETTING_POSITIVE, load_config

    cfg = load_config("track")

    def numbers(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from numbers(v, f"{prefix}{k}.")
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                yield f"{prefix}{k}"

    names = set(numbers(cfg))
    for entry in SETTING_POSITIVE["track"]:
        if entry.startswith("*."):
            assert any(n.rsplit(".", 1)[-1] == entry[2:] for n in names), entry
        else:
            assert entry in names, entry
