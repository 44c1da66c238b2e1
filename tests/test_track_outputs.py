"""The run-folder writer shared by both trackers (vbm.io.run_outputs)."""
from __future__ import annotations

import json

import cv2

import numpy as np
import pandas as pd

from vbm.geometry.lie import se3_exp
from vbm.io.run_outputs import RunData, write_run_folder


def _data(n=6):
    T = np.array([se3_exp(np.array([0.1 * i, 0, 0, 0, 0.01 * i, 0])) for i in range(n)])
    T[2] = np.nan  # a frame without a pose
    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 1, (40, 3)) + [0, 0, 5]
    kf_T = T[[0, 4]]
    obs = {0: (np.arange(40), rng.uniform(0, 600, (40, 2))), 1: (np.arange(0, 40, 2), rng.uniform(0, 600, (20, 2)))}
    n_obs = np.where(np.arange(40) % 2 == 0, 3, 1)
    return RunData(frames=np.arange(n), timestamps=np.arange(n) / 30.0, T_wc=T,
                   states=["tracked", "tracked", "lost", "relocalized", "tracked", "tracked"],
                   keyframe=np.array([1, 0, 0, 0, 1, 0], bool), inliers=np.array([100, 90, np.nan, 40, 80, 70]),
                   kf_ids=np.array([0, 1]), kf_frames=np.array([0, 4]), kf_timestamps=np.array([0, 4 / 30]),
                   kf_T_wc=kf_T, points_xyz=xyz, points_rgb=np.zeros((40, 3), np.uint8), points_n_obs=n_obs,
                   points_error=np.full(40, 0.5), kf_observations=obs,
                   colmap_camera=("PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0]),
                   settings={"a": 1}, info={"timings_s": {"x": 1.0}, "nan": float("nan")})


def test_run_folder_files_and_contents(tmp_path):
    files = write_run_folder(tmp_path, _data(), sor_neighbors=5, sor_std_ratio=2.0, min_observations=3)
    assert set(files) == {"trajectory.csv", "trajectory.tum", "keyframes.csv", "map.ply", "map_filtered.ply",
                          "colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt", "run.json"}
    df = pd.read_csv(tmp_path / "trajectory.csv")
    assert len(df) == 6 and df.loc[2, ["x", "qw"]].isna().all() and df.loc[2, "state"] == "lost"
    tum = np.loadtxt(tmp_path / "trajectory.tum")
    assert tum.shape == (5, 8)
    info = json.loads((tmp_path / "run.json").read_text())
    assert info["counts"]["posed"] == 5 and info["counts"]["relocalized"] == 1
    assert info["counts"]["map_points_filtered"] <= 20 and info["nan"] is None
    assert "numpy" in info["versions"] and info["settings"] == {"a": 1}
    from vbm._pycolmap import pycolmap
    rec = pycolmap.Reconstruction()
    rec.read_text(str(tmp_path / "colmap"))
    assert rec.num_images() == 2 and rec.num_points3D() == 40
    # the COLMAP pose is world->camera of the keyframe
    im = rec.image(2)
    assert np.allclose(im.projection_center(), _data().kf_T_wc[1][:3, 3])


def _stage_inputs(seed, n):
    """A small distorted camera, ``n`` random frames and the decode pass that writes their images."""
    from vbm.camera.opencv import OpenCVCamera
    from vbm.io.colmap_images import keyframe_image_writer

    cam = OpenCVCamera(64, 48, 50.0, 50.0, 31.5, 23.5, k1=-0.1)
    rng = np.random.default_rng(seed)
    frames = [(i, rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)) for i in range(n)]
    return cam, frames, keyframe_image_writer(lambda: iter(frames), cam)


def test_keyframe_images_staged_while_tracking_equal_the_second_pass_and_leave_nothing_behind(tmp_path):
    """``KeyframeImageStage``: a keyframe seen while tracking is written then (moved into place at
    the end, the same pixels as the second decode pass would write); one it never saw is left to
    that pass; the hidden staging folder and a culled keyframe's image are gone after close."""
    from vbm.io.colmap_images import KeyframeImageStage

    cam, frames, second_pass = _stage_inputs(0, 5)
    asked = []

    def fallback(folder, kf_frames):
        asked.append(kf_frames.tolist())
        return second_pass(folder, kf_frames)

    run = tmp_path / "run"
    with KeyframeImageStage(run, cam) as stage:
        for i in (1, 3, 4):                # frame 4: a keyframe the map culls later
            stage.add(i, frames[i][1])
        # frame 1 twice: a keyframe of two maps (a map restarted from it) has one image
        names = stage.writer(fallback)(run / "images", np.array([0, 1, 3, 1]))
    assert sorted(names) == ["frame_000000.png", "frame_000001.png", "frame_000003.png"] and asked == [[0]]
    second_pass(tmp_path / "ref", np.array([0, 1, 3]))
    for name in names:
        assert np.array_equal(cv2.imread(str(run / "images" / name)), cv2.imread(str(tmp_path / "ref" / name)))
    assert sorted(p.name for p in run.iterdir()) == ["images"]   # no staging folder, no frame 4
    with KeyframeImageStage(tmp_path / "full", cam, max_queue=0) as stage:   # no room: all left to the pass
        stage.add(1, frames[1][1])
        assert sorted(stage.writer(fallback)(tmp_path / "full" / "images", np.array([0, 1]))) == sorted(names)[:2]
    assert asked[-1] == [0, 1]


def test_flush_writes_a_deferring_stage_s_frames_out_of_memory(tmp_path):
    """``KeyframeImageStage.flush`` (before the stills mode): the frames a deferring stage keeps are
    written by its thread and leave memory; the end's writer moves them in without a decode pass,
    the same pixels, and still leaves a frame it never saw to that pass."""
    from vbm.io.colmap_images import KeyframeImageStage

    cam, frames, second_pass = _stage_inputs(2, 4)
    asked = []

    def fallback(folder, kf_frames):
        asked.append(kf_frames.tolist())
        return second_pass(folder, kf_frames)

    run = tmp_path / "run"
    with KeyframeImageStage(run, cam, defer_bytes=1 << 30) as stage:
        for i in (1, 2):
            stage.add(i, frames[i][1])
        assert sorted(stage._images) == [1, 2] and not stage._jobs     # kept, not written
        stage.flush()
        for i in (1, 2):
            stage._jobs[i].result()
        assert not stage._images
        assert sorted(p.name for p in stage.folder.iterdir()) == ["frame_000001.png", "frame_000002.png"]
        names = stage.writer(fallback)(run / "images", np.array([0, 1, 2]))
    assert sorted(names) == ["frame_000000.png", "frame_000001.png", "frame_000002.png"] and asked == [[0]]
    second_pass(tmp_path / "ref", np.array([0, 1, 2]))
    for name in names:
        assert np.array_equal(cv2.imread(str(run / "images" / name)), cv2.imread(str(tmp_path / "ref" / name)))


def test_keyframe_images_catch_up_before_the_end_in_another_thread(tmp_path):
    """``KeyframeImageStage.catch_up``: once the keyframes are final, the ones the stage never saw
    are written by the decode pass in another thread while the caller goes on (the refinement);
    the queued frames stay with the low-priority thread (the core the refinement's BA leaves idle);
    the end's writer only moves them in (no decode pass then), the same pixels; a keyframe not
    named then is still left to the end's pass."""
    import threading

    from vbm.io.colmap_images import KeyframeImageStage

    cam, frames, second_pass = _stage_inputs(1, 6)
    asked = []

    def fallback(folder, kf_frames):
        asked.append((kf_frames.tolist(), threading.get_ident()))
        return second_pass(folder, kf_frames)

    run = tmp_path / "run"
    with KeyframeImageStage(run, cam) as stage:
        gate = threading.Event()
        stage._pool.submit(gate.wait)           # the low-priority thread busy: frames 2 and 3 stay queued
        for i in (2, 3):
            stage.add(i, frames[i][1])
        stage.catch_up(fallback, np.array([0, 2, 3]))
        stage._catch_up.result()
        assert asked == [([0], asked[0][1])] and asked[0][1] != threading.get_ident()
        assert sorted(p.name for p in stage.folder.iterdir()) == ["frame_000000.png"]   # 2, 3: still queued
        gate.set()
        stage._jobs[3].result()
        assert sorted(p.name for p in stage.folder.iterdir()) == ["frame_000000.png", "frame_000002.png",
                                                                "frame_000003.png"]
        names = stage.writer(fallback)(run / "images", np.array([0, 2, 3, 5]))
    assert sorted(names) == ["frame_000000.png", "frame_000002.png", "frame_000003.png", "frame_000005.png"]
    assert [a for a, _ in asked] == [[0], [5]]
    second_pass(tmp_path / "ref", np.array([0, 2, 3, 5]))
    for name in names:
        assert np.array_equal(cv2.imread(str(run / "images" / name)), cv2.imread(str(tmp_path / "ref" / name)))
    assert sorted(p.name for p in run.iterdir()) == ["images"]


def test_closing_the_stage_ends_its_catch_up_decode_pass(tmp_path):
    """An early end (Ctrl-C during the refinement): ``close()`` stops the catch-up's decode pass at
    the next frame instead of waiting for it to reach the last keyframe."""
    import threading

    from vbm.camera.opencv import OpenCVCamera
    from vbm.io.colmap_images import KeyframeImageStage, keyframe_image_writer

    cam = OpenCVCamera(64, 48, 50.0, 50.0, 31.5, 23.5, k1=-0.1)
    img = np.zeros((48, 64, 3), np.uint8)
    started, release = threading.Event(), threading.Event()
    read = []

    def frames():
        for i in range(1000):
            read.append(i)
            if i == 1:
                started.set()
                release.wait()          # the pass is under way when the stage closes
            yield i, img

    stage = KeyframeImageStage(tmp_path / "run", cam)
    stage.catch_up(keyframe_image_writer(frames, cam, stage.stopping), np.array([0, 999]))
    started.wait()
    closer = threading.Thread(target=stage.close)
    closer.start()
    stage.stopping.wait()
    release.set()
    closer.join()
    assert len(read) < 10, len(read)
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_undistortion_map_in_row_blocks_equals_the_whole_image_at_once_and_is_shared_within_a_run():
    from vbm.camera.opencv import OpenCVCamera
    from vbm.io import colmap_images as ci
    # a strongly distorted lens, a height that the row blocks do not divide
    cam = OpenCVCamera(203, 131, 180.0, 178.0, 101.3, 64.8, -0.3, 0.12, 0.001, -0.002, 0.0)
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    xn = np.column_stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy])
    ref = np.asarray(cam.distort(xn), np.float32).reshape(cam.height, cam.width, 2)
    ci._forget_map()
    rows = ci._MAP_ROWS
    try:
        ci._MAP_ROWS = 16
        a = ci._undistortion_map(cam)
    finally:
        ci._MAP_ROWS = rows
    assert a.dtype == np.float32 and np.array_equal(a, ref, equal_nan=True)
    assert ci._undistortion_map(OpenCVCamera(203, 131, 180.0, 178.0, 101.3, 64.8, -0.3, 0.12, 0.001, -0.002, 0.0)) is a
    other = ci._undistortion_map(OpenCVCamera(203, 131, 181.0, 178.0, 101.3, 64.8, -0.3, 0.12, 0.001, -0.002, 0.0))
    assert other is not a and not np.array_equal(other, a)
    ci._forget_map()
    assert ci._undistortion_map(cam) is not a
    ci._forget_map()


def _sample_frame():
    from pathlib import Path
    cap = cv2.VideoCapture(str(Path(__file__).resolve().parent.parent / "sample_data" / "video.mp4"))
    for _ in range(5):
        ok, img = cap.read()
    cap.release()
    assert ok
    return img


def test_keyframe_image_is_the_remapped_frame_losslessly_and_smaller_than_opencvs_default_png(tmp_path):
    """``_write_undistorted``: the file holds exactly the bilinear remap of the frame by the lens's
    undistortion map (given to OpenCV as one two-channel map), in a PNG smaller than OpenCV's
    default settings make of the same image (run-length on the "up" filter: less to deflate)."""
    from vbm.camera.opencv import OpenCVCamera
    from vbm.io import colmap_images as ci

    img = _sample_frame()
    h, w = img.shape[:2]
    cam = OpenCVCamera(w, h, 520.0, 520.0, w / 2 - 0.5, h / 2 - 0.5, k1=-0.2, k2=0.05)
    ci._forget_map()
    try:
        src = ci._undistortion_map(cam)
        name = ci._write_undistorted(tmp_path, 7, img, src)
    finally:
        ci._forget_map()
    ref = cv2.remap(img, np.ascontiguousarray(src[..., 0]), np.ascontiguousarray(src[..., 1]), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT)
    assert name == "frame_000007.png"
    assert np.array_equal(cv2.imread(str(tmp_path / name)), ref)
    default = len(cv2.imencode(".png", ref)[1])
    assert (tmp_path / name).stat().st_size < 0.95 * default


def test_png_encoder_is_lossless_for_grey_and_bgr_of_any_shape_and_declines_other_kinds():
    """``encode_png`` (ISA-L's deflate on the "up" filter): what OpenCV and PIL read back is the image
    (BGR as RGB for PIL) at every size, odd ones and single rows or columns included; 16-bit or
    4-channel images are left to OpenCV (None)."""
    import io

    import pytest
    from PIL import Image

    from vbm.io import colmap_images as ci

    if ci._isal_zlib is None:
        pytest.skip("isal not installed: OpenCV writes the PNGs")
    rng = np.random.default_rng(3)
    frame = _sample_frame()
    cases = [frame, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), frame[5:200:3, 7:301:2],
             rng.integers(0, 256, (1, 1, 3), dtype=np.uint8), rng.integers(0, 256, (9, 1), dtype=np.uint8),
             rng.integers(0, 256, (1, 17, 3), dtype=np.uint8)]
    for img in cases:
        data = ci.encode_png(img)
        assert data is not None and data[:8] == b"\x89PNG\r\n\x1a\n"
        assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), img)
        pil = Image.open(io.BytesIO(data))
        pil.load()      # PIL checks the chunks' CRCs
        assert np.array_equal(np.asarray(pil), img[..., ::-1] if img.ndim == 3 else img)
    assert ci.encode_png(np.zeros((4, 4), np.uint16)) is None
    assert ci.encode_png(np.zeros((4, 4, 4), np.uint8)) is None


def test_an_undistorted_lens_writes_its_keyframes_as_they_are(tmp_path):
    """A lens without distortion (its PINHOLE camera is itself): no undistortion map is made or
    kept, and the image written is the frame, which is what the remap by the identity would give."""
    from vbm.camera.opencv import OpenCVCamera
    from vbm.camera.pinhole import PinholeCamera
    from vbm.io import colmap_images as ci

    img = _sample_frame()
    h, w = img.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    by_remap = cv2.remap(img, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    for cam in (PinholeCamera(w, h, 500.0, 498.0, 319.5, 241.25), OpenCVCamera(w, h, 500.0, 498.0, 319.5, 241.25)):
        ci._forget_map()
        try:
            assert ci._undistortion_map(cam) is None
            writer = ci.keyframe_image_writer(lambda: iter([(0, img), (1, img)]), cam)
            assert writer(tmp_path, np.array([1])) == ["frame_000001.png"]
        finally:
            ci._forget_map()
        out = cv2.imread(str(tmp_path / "frame_000001.png"))
        assert np.array_equal(out, img) and np.array_equal(out, by_remap)
    # a slight distortion is not the identity
    ci._forget_map()
    try:
        assert ci._undistortion_map(OpenCVCamera(w, h, 500.0, 498.0, 319.5, 241.25, k1=1e-3)) is not None
    finally:
        ci._forget_map()


def test_deferring_keyframe_image_stage_writes_only_at_catch_up(tmp_path):
    """``KeyframeImageStage(defer_bytes=...)`` (a run with the offline refinement): ``add`` keeps
    the frames the budget holds and writes nothing of them during the frame loop; a frame over the
    budget is written by the low-priority thread as without deferral (never left to a second
    decode pass, which a long dive's keyframes would otherwise all need); ``catch_up`` queues the
    kept ones for the low-priority thread (beside the refinement's one-core BA, not against its
    re-matching threads) and writes the unseen ones (decode pass), the same pixels; without
    catch_up the end's writer writes them itself."""
    from vbm.io.colmap_images import KeyframeImageStage

    cam, frames, second_pass = _stage_inputs(1, 6)
    asked = []

    def fallback(folder, kf_frames):
        asked.append(kf_frames.tolist())
        return second_pass(folder, kf_frames)

    second_pass(tmp_path / "ref", np.array([0, 2, 3, 5]))
    for catch in (True, False):
        run = tmp_path / f"run_{catch}"
        with KeyframeImageStage(run, cam, max_queue=2, defer_bytes=2 * frames[0][1].nbytes) as stage:
            for i in (2, 3):
                stage.add(i, frames[i][1])
            assert list(stage.folder.iterdir()) == [] and stage.cpu_s == 0.0 and not stage._jobs
            stage.add(5, frames[5][1])          # over the budget: written while tracking
            assert list(stage._jobs) == [5]
            stage._jobs[5].result()
            assert [p.name for p in stage.folder.iterdir()] == ["frame_000005.png"]
            if catch:
                stage.catch_up(fallback, np.array([0, 2, 3, 5]))
                assert sorted(stage._jobs) == [2, 3, 5]      # the kept frames: on the low-priority thread
                stage._catch_up.result()
            names = stage.writer(fallback)(run / "images", np.array([0, 2, 3, 5]))
        assert sorted(names) == ["frame_000000.png", "frame_000002.png", "frame_000003.png", "frame_000005.png"]
        for name in names:
            assert np.array_equal(cv2.imread(str(run / "images" / name)), cv2.imread(str(tmp_path / "ref" / name)))
    assert asked == [[0], [0]]
