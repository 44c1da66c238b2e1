"""End-to-end tests of ``vbm track`` on short synthetic clips with exact ground truth."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from run_ate import run_ate
from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam import track_video
from vbm.slam.synthetic import PlanarClip, default_camera, rotation_then_translation, survey_path


def _ate(run: Path, T_gt: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(ATE RMSE after Sim(3) alignment, true path length, posed mask) from trajectory.csv."""
    return run_ate(run, T_gt)[:3]


@pytest.fixture(scope="module")
def survey_run(tmp_path_factory) -> tuple[Path, np.ndarray]:
    cam = default_camera()
    T = survey_path(150)
    out = tmp_path_factory.mktemp("survey") / "run"
    track_video(PlanarClip(cam, T), cam, {}, out)
    return out, T


def test_survey_clip_is_tracked_accurately(survey_run):
    out, T = survey_run
    ate, length, ok = _ate(out, T)
    assert ok.mean() >= 0.99
    assert ate <= 0.003 * length, f"ATE {ate:.4f} m on a {length:.2f} m path"
    info = json.loads((out / "run.json").read_text())
    assert info["counts"]["frames"] == 150
    assert info["counts"]["keyframes"] >= 3
    assert info["bundle_adjustment"]["local"] >= 1 and info["bundle_adjustment"]["global"] == 1
    for stage in ("klt", "pose", "orb", "local_ba", "global_ba"):
        assert stage in info["timings_s"]


def test_outputs_are_readable_by_evo_pycolmap_and_ply(survey_run):
    out, T = survey_run
    from evo.tools import file_interface

    traj = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    df = pd.read_csv(out / "trajectory.csv")
    assert traj.num_poses == int(df["x"].notna().sum())
    assert np.allclose(traj.positions_xyz, df[["x", "y", "z"]].dropna().to_numpy())
    assert list(df.columns) == ["frame", "timestamp", "x", "y", "z", "qx", "qy", "qz", "qw", "state",
                                "keyframe", "inliers", "segment"]
    assert (df["segment"].dropna() == 0).all() and df["segment"].notna().sum() == traj.num_poses
    from vbm._pycolmap import pycolmap

    rec = pycolmap.Reconstruction()
    rec.read_text(str(out / "colmap"))
    kfs = pd.read_csv(out / "keyframes.csv")
    assert rec.num_images() == len(kfs) and rec.num_points3D() > 100
    assert rec.compute_mean_reprojection_error() < 1.0   # px, after global BA
    from vbm.io.ply import read_point_cloud

    xyz, rgb, attrs = read_point_cloud(out / "map.ply")
    xyz_f, _, _ = read_point_cloud(out / "map_filtered.ply")
    assert len(xyz) == rec.num_points3D() and 0 < len(xyz_f) < len(xyz)
    assert set(attrs) >= {"n_observations", "reprojection_error"}
    # the map is the seabed plane: after aligning the camera path, points lie near z = 0
    ok = df["x"].notna().to_numpy()
    R, t, c = umeyama_alignment(df[["x", "y", "z"]].to_numpy()[ok], T[df["frame"].to_numpy()[ok], :3, 3])
    z = ((c * (R @ xyz_f.T)).T + t)[:, 2]
    assert np.median(np.abs(z)) < 0.01


def test_same_input_gives_the_same_output(survey_run, tmp_path):
    out, T = survey_run
    cam = default_camera()
    track_video(PlanarClip(cam, T), cam, {}, tmp_path / "again")
    assert (tmp_path / "again" / "trajectory.csv").read_bytes() == (out / "trajectory.csv").read_bytes()


def test_pure_rotation_fails_cleanly_then_initialises_on_translation(tmp_path):
    cam = default_camera()
    n_rot = 50
    T = rotation_then_translation(n_rot, 90)
    track_video(PlanarClip(cam, T), cam, {}, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    inits = [e for e in info["events"] if e["event"] == "initialized"]
    assert len(inits) == 1 and inits[0]["frame"] > n_rot       # never initialised on the rotation alone
    assert info["initialization"]["failures"]                    # and said why it refused
    ate, length, ok = _ate(tmp_path / "run", T)
    assert ok.mean() >= 0.95
    assert ate < 0.01 * length


def test_dark_stretch_gives_lost_then_relocalized(tmp_path):
    cam = default_camera()
    T = survey_path(160)
    clip = PlanarClip(cam, T, dark=lambda i: 0.02 if 80 <= i < 92 else 1.0)
    track_video(clip, cam, {}, tmp_path / "run")
    df = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    lost = df[df["state"] == "lost"]
    assert len(lost) >= 5 and lost["x"].isna().all()            # no made-up poses
    assert (df["state"] == "relocalized").any()
    assert df["x"].notna().iloc[-20:].all()
    ate, length, ok = _ate(tmp_path / "run", T)
    assert ate < 0.005 * length


class _Interrupting:
    """A frame source whose user presses Ctrl-C at frame ``at``."""

    def __init__(self, clip, at):
        self.clip, self.at, self.failed = clip, at, []

    def __iter__(self):
        for f in self.clip:
            if f.index == self.at:
                raise KeyboardInterrupt
            yield f


def test_ctrl_c_writes_what_it_has(tmp_path):
    cam = default_camera()
    T = survey_path(120)
    with pytest.raises(KeyboardInterrupt):
        track_video(_Interrupting(PlanarClip(cam, T), 60), cam, {}, tmp_path / "run")
    df = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    assert len(df) == 60 and df["x"].notna().mean() > 0.9
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["interrupted"] is True and info["stopped_at_frame"] == 59


def test_cli_runs_on_an_image_folder_with_a_corrupt_frame(tmp_path):
    import cv2

    from cli.main import main
    from vbm.io.camera_file import save_camera

    cam = default_camera()
    T = survey_path(60)
    folder = tmp_path / "frames"
    folder.mkdir()
    for f in PlanarClip(cam, T):
        cv2.imwrite(str(folder / f"f{f.index:04d}.png"), f.image)
    (folder / "f0030.png").write_bytes(b"not a png")
    save_camera(tmp_path / "camera.yaml", cam)
    rc = main(["--quiet", "track", str(folder), "--camera", str(tmp_path / "camera.yaml"), "-o", str(tmp_path / "run")])
    assert rc == 0
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["failed_frames"]["count"] == 1 and info["counts"]["frames"] == 60
    df = pd.read_csv(tmp_path / "run" / "trajectory.csv")   # one row per input frame (DESIGN.md)
    assert df["frame"].tolist() == list(range(60))
    bad = df[df["frame"] == 30].iloc[0]
    t = df.set_index("frame")["timestamp"]
    assert bad["state"] == "lost" and np.isnan(bad["x"]) and t[29] < bad["timestamp"] < t[31]
    assert len(info["camera"]["sha256"]) == 64


def test_cli_bad_inputs_give_one_line_errors(tmp_path, capsys):
    from cli.main import main
    from vbm.io.camera_file import save_camera

    cam = default_camera()
    save_camera(tmp_path / "camera.yaml", cam)
    rc = main(["track", str(tmp_path / "missing.mp4"), "--camera", str(tmp_path / "camera.yaml"), "-o",
               str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "missing.mp4" in err[0]
    (tmp_path / "bad.yaml").write_text("model: pinhole\nwidth: 640\n")
    rc = main(["track", str(tmp_path / "missing.mp4"), "--camera", str(tmp_path / "bad.yaml"), "-o",
               str(tmp_path / "run")])
    assert rc == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.slow
def test_loop_closure_corrects_drift(tmp_path):
    from vbm.slam.synthetic import loop_path
    cam = default_camera()
    T = loop_path(500)
    runs = {}
    for name, cfg in (("loop", {}), ("open", {"loop_closing": {"enabled": False}})):
        track_video(PlanarClip(cam, T, metres_per_texel=0.0015), cam, cfg, tmp_path / name)
        runs[name] = _ate(tmp_path / name, T)
    info = json.loads((tmp_path / "loop" / "run.json").read_text())
    assert any(e["event"] == "loop_closed" for e in info["events"])
    assert runs["loop"][0] < 0.9 * runs["open"][0]        # measured: 3.1 mm vs 3.7 mm open-loop
    assert runs["loop"][0] < 0.003 * runs["loop"][1]


@pytest.mark.slow
def test_long_loss_starts_a_new_segment_that_merges_back(tmp_path):
    cam = default_camera()
    T = survey_path(260, speed=0.006)
    clip = PlanarClip(cam, T, dark=lambda i: 0.02 if 80 <= i < 150 else 1.0)
    track_video(clip, cam, {}, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    kinds = [e["event"] for e in info["events"]]
    # a new map starts at once; the frames after the loss rejoin the old map's world frame, by
    # relocalisation into it (what the defaults do here: frame 151 relocalises into map 0 while the new
    # map has no frame of its own yet) or by merging the new map into it (test_slam_atlas's case)
    assert "new_segment" in kinds and ("segment_merged" in kinds or "relocalized" in kinds)
    assert [s["segment"] for s in info["segments"]] == [0]
    ate, length, ok = _ate(tmp_path / "run", T)
    df = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    assert df["x"].notna().iloc[-30:].all() and (df["segment"].dropna() == 0).all()
    assert df["x"].notna().sum() >= 185              # all but the 70 black frames (2026-12-18: 190 of 260)
    assert ate < 0.005 * length                      # 2026-12-18: 0.15 mm over 1.75 m


def test_windowed_global_ba_keeps_the_accuracy_of_the_full_one(survey_run, tmp_path):
    """A map larger than ``global_ba.max_keyframes`` is adjusted in overlapping windows (bounded
    memory on hour-long dives); on the survey clip that must stay as accurate as one full BA."""
    out, T = survey_run
    full, length, _ = _ate(out, T)
    cam = default_camera()
    track_video(PlanarClip(cam, T), cam, {"global_ba": {"max_keyframes": 4}}, tmp_path / "win")
    win, _, ok = _ate(tmp_path / "win", T)
    info = json.loads((tmp_path / "win" / "run.json").read_text())
    n_kf = info["counts"]["keyframes"]
    assert n_kf > 4 and info["bundle_adjustment"]["global"] >= (n_kf - 4) // 2 + 1   # several windows ran
    assert ok.mean() >= 0.99 and win <= 1.25 * full + 1e-4 and win <= 0.003 * length


def test_colmap_export_writes_its_keyframe_images_undistorted(tmp_path):
    """colmap/images/ holds every image images.txt names, undistorted to cameras.txt's PINHOLE
    camera: a patch around each points2D entry matches the original frame at the lens pixel."""
    import cv2

    from cli.main import main
    from vbm.io.camera_file import load_camera

    sample = Path(__file__).resolve().parent.parent / "sample_data"
    args = ["--quiet", "track", str(sample / "video.mp4"), "--camera", str(sample / "camera_true.yaml"), "--end", "2"]
    assert main(args + ["-o", str(tmp_path / "run")]) == 0
    lines = [ln for ln in (tmp_path / "run" / "colmap" / "images.txt").read_text().splitlines()
             if not ln.startswith("#")]
    names = [ln.split()[-1] for ln in lines[0::2]]
    assert names and sorted(names) == sorted(p.name for p in (tmp_path / "run" / "colmap" / "images").iterdir())
    fx, fy, cx, cy = (float(v) for v in (tmp_path / "run" / "colmap" / "cameras.txt").read_text()
                      .splitlines()[-1].split()[4:8])
    # the tracking camera: the flat port's central model over run.json's depth range
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    lens = load_camera(sample / "camera_true.yaml").central_approximation_range(*run["camera"]["depth_range_m"]).camera
    np.testing.assert_allclose([fx, fy, cx, cy], [lens.fx, lens.fy, lens.cx, lens.cy], rtol=1e-6)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    dist = np.array([lens.k1, lens.k2, lens.p1, lens.p2, lens.k3])
    frame = int(names[-1][6:12])
    cap = cv2.VideoCapture(str(sample / "video.mp4"))
    for _ in range(frame + 1):
        ok, original = cap.read()
    expected = cv2.undistort(original, K, dist, None, K)   # OpenCV's own undistortion of that camera
    mine = cv2.imread(str(tmp_path / "run" / "colmap" / "images" / names[-1]))
    inside = (expected.sum(axis=2) > 0) & (mine.sum(axis=2) > 0)
    inside = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    diff = np.abs(expected.astype(float) - mine.astype(float))[inside]
    assert inside.mean() > 0.7 and np.median(diff) <= 2.0 and np.percentile(diff, 99) < 25, \
        (inside.mean(), np.median(diff), np.percentile(diff, 99))
    assert main(args + ["--no-colmap-images", "-o", str(tmp_path / "plain")]) == 0
    assert not (tmp_path / "plain" / "colmap" / "images").exists()


def test_keyframe_orb_in_its_thread_gives_the_keypoints_of_extracting_in_place():
    """``SlamSystem._orb_ahead`` starts a keyframe's ORB in a thread beside local mapping; ``_orb``
    then returns exactly what ``Frontend.detect`` gives in place (only when it is computed changes)."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.run import default_config
    from vbm.slam.system import SlamSystem
    cam = default_camera()
    cfg = default_config()
    fe = Frontend(cam, cfg["frontend"])
    clip = PlanarClip(cam, survey_path(3))
    grays = [fe.preprocess(clip.render(i)) for i in range(2)]
    slam = SlamSystem(fe, cfg)
    for i, g in enumerate(grays):
        slam._orb_ahead(i, g)
        px, desc = slam._orb(i, g)
        px0, desc0 = fe.detect(g)
        assert len(px) > 100
        np.testing.assert_array_equal(px, px0)
        np.testing.assert_array_equal(desc, desc0)
        assert slam._orb(i, g)[0] is px          # extracted once per frame
    assert slam.timer.count["orb"] == 2 and slam.timer.total["orb"] > 0
    slam.finish(global_ba=False)
    assert slam._orb_pool is None


def test_keyframe_words_found_in_the_orb_thread_are_those_of_quantizing_in_place():
    """Once the vocabulary is ready, ``_orb_ahead`` also finds the keyframe descriptors' words in its
    thread (with its own matcher); the keyframe's place-recognition vector is the one made in place."""
    from vbm.slam.bow import Vocabulary
    from vbm.slam.frontend import Frontend
    from vbm.slam.run import default_config
    from vbm.slam.system import SlamSystem
    cam = default_camera()
    cfg = default_config()
    fe = Frontend(cam, cfg["frontend"])
    clip = PlanarClip(cam, survey_path(40))
    grays = [fe.preprocess(clip.render(i)) for i in (0, 39)]
    slam = SlamSystem(fe, cfg)
    for i in range(0, 40, 4):   # the first keyframes' descriptors train it, as in a run
        slam.voc.train(fe.detect(fe.preprocess(clip.render(i)), wide=True)[1])
    assert slam.voc.ready
    slam._orb_ahead(1, grays[1])
    px, desc = slam._orb(1, grays[1])
    idx, words = slam._orb_words
    assert idx == 1 and words is not None and len(words) == len(desc)
    np.testing.assert_array_equal(words, slam.voc.quantize(desc))
    ref = Vocabulary(cfg["place_recognition"])
    ref.words = slam.voc.words
    v0, v1 = ref.add(0, desc), slam.voc.add(0, desc, words)
    np.testing.assert_array_equal(v0.words, v1.words)
    np.testing.assert_array_equal(v0.weights, v1.weights)
    slam.finish(global_ba=False)


def test_a_new_maps_reference_frame_gets_its_denser_orb_set_from_the_orb_thread():
    """The reference frame's two ORB sets (KLT's and the denser descriptor set) are extracted at once:
    the denser one in the ORB thread, with exactly the keypoints of extracting it in place."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.run import default_config
    from vbm.slam.system import SlamSystem
    cam = default_camera()
    cfg = default_config()
    fe = Frontend(cam, cfg["frontend"])
    clip = PlanarClip(cam, survey_path(3))
    img = clip.render(0)
    gray = fe.preprocess(img)
    slam = SlamSystem(fe, cfg)
    slam.process(0, 0.0, img, gray, False)
    assert slam._orb_pool is not None and slam.timer.count["orb"] == 1
    idx, px, desc, wide = slam._frame_features
    wpx, wdesc = fe.detect(gray, wide=True)
    assert idx == 0 and wide and len(px) > 1000
    np.testing.assert_array_equal(px, wpx)
    np.testing.assert_array_equal(desc, wdesc)
    slam.finish(global_ba=False)
