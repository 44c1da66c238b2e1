"""`vbm track` on other containers gives the mp4's trajectory: ROS 1 / ROS 2 bags (raw and compressed
images) and a dive split into two chapter files; other sizes through a scaled camera; bad inputs
as one line and exit 2."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from cli.main import main as vbm_main
from test_io_sources import lossless_video, write_bag
from vbm.io.video import FrameReader
from vbm.slam import track_video

REPO = Path(__file__).resolve().parent.parent
VIDEO = REPO / "sample_data" / "video.mp4"
CAMERA = REPO / "sample_data" / "camera_true.yaml"
N = 90   # frames of sample_data used: initialisation, a dozen keyframes and local BA happen in them


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """The first N decoded frames of sample_data/video.mp4, its fps, and the mp4's own run on them."""
    r = FrameReader(VIDEO, end_frame=N)
    frames = [f.image for f in r]
    root = tmp_path_factory.mktemp("inputs")
    ref = root / "mp4"
    track_video(VIDEO, CAMERA, {}, ref, end=N / r.fps)
    return frames, r.fps, root, pd.read_csv(ref / "trajectory.csv")


def same_trajectory(run: Path, ref: pd.DataFrame) -> pd.DataFrame:
    df = pd.read_csv(run / "trajectory.csv")
    assert len(df) == len(ref) == N
    assert np.array_equal(df["frame"], ref["frame"])
    assert np.allclose(df["timestamp"], ref["timestamp"], atol=1e-6)
    assert list(df["state"]) == list(ref["state"])
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    assert df["x"].notna().mean() > 0.9
    assert np.allclose(df[cols].to_numpy(), ref[cols].to_numpy(), atol=1e-9, equal_nan=True)
    return df


@pytest.mark.parametrize("ros,storage,topic", [(1, "sqlite3", "/cam/image_raw"),
                                               (2, "mcap", "/cam/image_raw/compressed")])
def test_bag_gives_the_mp4_trajectory(clip, ros, storage, topic):
    frames, fps, root, ref = clip
    bag = write_bag(root / f"dive{ros}{'.bag' if ros == 1 else ''}", frames, fps, ros, storage=storage)
    out = root / f"bag{ros}"
    track_video(bag, CAMERA, {}, out, topic=topic)
    same_trajectory(out, ref)
    info = json.loads((out / "run.json").read_text())
    assert info["input"]["kind"] == "bag" and info["input"]["topic"] == topic
    assert info["input"]["timestamps"] == "message header stamps"
    assert info["input"]["start_time"].startswith("2023-11-14T22:13:20")


def test_two_chapter_files_give_the_mp4_trajectory_with_continuous_times(clip):
    frames, fps, root, ref = clip
    a = lossless_video(root / "GX010001.mkv", frames[:40], fps)
    b = lossless_video(root / "GX020001.mkv", frames[40:], fps)
    out = root / "chapters"
    assert vbm_main(["-q", "track", str(a), str(b), "--camera", str(CAMERA), "-o", str(out)]) == 0
    df = same_trajectory(out, ref)
    assert np.allclose(df["timestamp"], np.arange(N) / fps, atol=1e-6)
    files = json.loads((out / "run.json").read_text())["input"]["files"]
    assert [(Path(f["file"]).name, f["first_frame"], f["frames"]) for f in files] == \
        [("GX010001.mkv", 0, 40), ("GX020001.mkv", 40, N - 40)]


def test_uniformly_larger_video_uses_the_scaled_camera_and_reports_both_sizes(clip, capsys):
    frames, fps, root, _ = clip
    big = lossless_video(root / "big.mkv", [cv2.resize(f, (1280, 960), interpolation=cv2.INTER_CUBIC)
                                            for f in frames[:40]], fps)
    out = root / "big"
    assert vbm_main(["track", str(big), "--camera", str(CAMERA), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "camera 640×480 scaled ×2 to the images' 1280×960" in err
    assert "tracking at 960×720" in err
    info = json.loads((out / "run.json").read_text())
    assert info["processing"]["input_size"] == [1280, 960] and info["processing"]["processing_size"] == [960, 720]
    assert info["processing"]["pixel_settings_scale"] == 1.5
    cams = (out / "colmap" / "cameras.txt").read_text().split("\n")
    line = [c for c in cams if c and not c.startswith("#")][0].split()
    assert line[1:4] == ["PINHOLE", "1280", "960"]   # COLMAP sees the input's camera


def test_bad_inputs_are_one_line_and_exit_2(clip, capsys, tmp_path):
    frames, fps, root, _ = clip
    bag = write_bag(tmp_path / "d.bag", frames[:2], fps, 1)
    wide = lossless_video(tmp_path / "wide.mkv", [cv2.resize(f, (640, 360)) for f in frames[:2]], fps)
    other_rate = lossless_video(tmp_path / "b.mkv", frames[:2], fps / 2)
    a = lossless_video(tmp_path / "a.mkv", frames[:2], fps)
    cases = [
        (["track", str(bag), "--topic", "/camera/left"], "no topic /camera/left; its image topics: "
                                                          "/cam/image_raw, /cam/image_raw/compressed"),
        (["track", str(a), str(wide)], "chapters differ: a.mkv is 640×480 at"),
        (["track", str(a), str(other_rate)], "b.mkv is 640×480 at"),
        (["track", str(wide)], "the images are 640×360 px but the camera is 640×480: a different aspect ratio"),
    ]
    for args, msg in cases:
        assert vbm_main([*args, "--camera", str(CAMERA), "-o", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("vbm: error: ") and msg in err and "\n" not in err, err


def test_vbm_map_decodes_the_keyframes_from_chapter_files_and_from_a_bag(clip):
    """`vbm map` re-reads the input run.json records: the chapter files of input.files (run.json
    has no single source) and a bag's image topic (the bag has two). Same frames, same dense cloud."""
    import shutil

    from vbm.io.ply import read_point_cloud

    frames, fps, root, _ = clip
    a = lossless_video(root / "map_GX010001.mkv", frames[:40], fps)
    b = lossless_video(root / "map_GX020001.mkv", frames[40:], fps)
    run = root / "map_chapters"
    assert vbm_main(["-q", "track", str(a), str(b), "--camera", str(CAMERA), "-o", str(run)]) == 0
    small = root / "map_small.yaml"   # a few coarse depth maps: this test is about reading the input
    small.write_text("depth:\n  scale: 0.25\n  max_keyframes: 4\n")
    opts = ["--products", "dense", "--config", str(small)]
    assert vbm_main(["-q", "map", str(run), "-o", str(root / "map_of_chapters"), *opts]) == 0
    # the same run as if tracked from a bag (same frames, same poses): only the input record differs
    bag = write_bag(root / "map_dive.bag", frames, fps, 1)
    bag_run = root / "map_bag"
    shutil.copytree(run, bag_run)
    info = json.loads((bag_run / "run.json").read_text())
    info["source"] = str(bag)
    info["input"] = {**info["input"], "kind": "bag", "topic": "/cam/image_raw/compressed"}
    info["input"].pop("files")
    (bag_run / "run.json").write_text(json.dumps(info))
    assert vbm_main(["-q", "map", str(bag_run), "-o", str(root / "map_of_bag"), *opts]) == 0
    ch = read_point_cloud(root / "map_of_chapters" / "dense.ply")[0]
    bg = read_point_cloud(root / "map_of_bag" / "dense.ply")[0]
    assert len(ch) > 500 and len(bg) == len(ch)
    key = lambda p: p[np.lexsort(np.round(p, 6).T)]   # noqa: E731 (the fused cloud's order is not fixed)
    assert np.allclose(key(bg), key(ch), atol=1e-6)
    # a reference orthophoto is in the markers' frame: refused for a map in the run's own frame
    assert vbm_main(["map", str(run), "-o", str(root / "map_ref"), "--reference-ortho",
                     str(REPO / "sample_data" / "orthophoto.tif")]) == 2
    names = json.loads((root / "map_of_chapters" / "map.json").read_text())["video"]
    assert "map_GX010001.mkv + " in names and names.endswith("map_GX020001.mkv")


def test_image_folder_timed_by_fps_gives_the_mp4_trajectory(clip, capsys):
    # stills carry no container times: --fps gives them their real rate, which the tracker's keyframe
    # and relocalisation timing follow (a 1 Hz still sequence timed at the default 30 fps lost its map
    # 5 times, 3.8 % ATE, against 1 map and 0.09 % timed at 1 fps)
    frames, fps, root, ref = clip
    folder = root / "stills"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"IMG_{i:04d}.png"), f)
    out = root / "stills_run"
    assert vbm_main(["track", str(folder), "--fps", f"{fps!r}", "--camera", str(CAMERA), "-o", str(out)]) == 0
    assert "EXIF" not in capsys.readouterr().err
    same_trajectory(out, ref)
    assert json.loads((out / "run.json").read_text())["input"]["fps"] == pytest.approx(fps)
    # without --fps: the guess is said in one line
    out30 = root / "stills_run30"
    assert vbm_main(["track", str(folder), "--camera", str(CAMERA), "-o", str(out30), "--no-refine"]) == 0
    assert "the images carry no EXIF times: frames timed at 30 per second (give --fps" in capsys.readouterr().err
    assert np.allclose(pd.read_csv(out30 / "trajectory.csv")["timestamp"], np.arange(N) / 30.0)
    # a video times its own frames: --fps is not used, and said so
    assert vbm_main(["track", str(VIDEO), "--end", "1", "--fps", "2", "--camera", str(CAMERA),
                     "-o", str(root / "video_fps"), "--no-refine"]) == 0
    assert "--fps 2 not used: the frames are timed by their container frame times" in capsys.readouterr().err
    # vbm markers times the same frames the same way, so the tables associate
    layout = REPO / "sample_data" / "markers_layout.yaml"
    assert vbm_main(["-q", "markers", str(folder / "IMG_006*.png"), "--camera", str(CAMERA), "--layout", str(layout),
                     "--fps", "2.5", "-o", str(root / "m.csv")]) == 0   # frames 60-69 see fiducials
    m = pd.read_csv(root / "m.csv")
    assert len(m) == 10 and m["x"].notna().all() and np.allclose(m["timestamp"], m["frame"] / 2.5)
