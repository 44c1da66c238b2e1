"""FrameReader's other sources: chapter files as one dive, EXIF times of stills, ROS 1 / ROS 2 bags;
the decode-ahead thread; camera scaling to another image size."""
from __future__ import annotations

from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import pytest

from vbm.errors import ConfigError, InputError
from vbm.io.decode_ahead import DecodeAhead
from vbm.io.video import FrameReader, exif_time, mp4_creation_time


def lossless_video(path: Path, frames: list[np.ndarray], fps: float) -> Path:
    """FFV1 (lossless) so that decoded pixels equal the written ones."""
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h))
    assert wr.isOpened()
    for f in frames:
        wr.write(f)
    wr.release()
    return path


def random_frames(n: int, size=(64, 48), seed=0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8) for _ in range(n)]


# ---------------------------------------------------------------- chapters

def test_chapters_read_as_one_dive_with_continuous_time(tmp_path):
    frames = random_frames(25)
    a = lossless_video(tmp_path / "GX010123.mkv", frames[:10], 10.0)
    b = lossless_video(tmp_path / "GX020123.mkv", frames[10:], 10.0)
    r = FrameReader([a, b])
    assert r.kind == "videos" and r.frame_count == 25 and (r.width, r.height) == (64, 48)
    got = list(r)
    assert [f.index for f in got] == list(range(25))
    assert np.allclose([f.timestamp for f in got], np.arange(25) / 10.0)
    assert all(np.array_equal(f.image, frames[f.index]) for f in got)
    assert [(c["first_frame"], c["frames"]) for c in r.chapters] == [(0, 10), (10, 15)]
    # a glob of videos is the same dive, in natural order; selections run across the file boundary
    g = FrameReader(str(tmp_path / "GX0*.mkv"), start=0.75, end=1.65, stride=2)
    assert [f.index for f in g] == [8, 10, 12, 14, 16]
    assert [f.index for f in FrameReader([a, b], start_frame=12, end_frame=15)] == [12, 13, 14]


def test_chapters_of_another_size_or_rate_are_refused(tmp_path):
    a = lossless_video(tmp_path / "a.mkv", random_frames(3), 10.0)
    b = lossless_video(tmp_path / "b.mkv", random_frames(3, size=(80, 48)), 10.0)
    c = lossless_video(tmp_path / "c.mkv", random_frames(3), 12.0)
    with pytest.raises(InputError, match=r"a.mkv is 64×48 at 10 fps, b.mkv is 80×48 at 10 fps"):
        FrameReader([a, b])
    with pytest.raises(InputError, match=r"c.mkv is 64×48 at 12 fps"):
        FrameReader([a, c])
    with pytest.raises(InputError, match="a mix of videos and images"):
        cv2.imwrite(str(tmp_path / "x.png"), random_frames(1)[0])
        FrameReader([a, tmp_path / "x.png"])


def test_mp4_creation_time_from_the_movie_header(tmp_path):
    # mvhd version 0 inside moov, after an ftyp box: creation 2024-03-01 12:00:00 UTC
    secs = int((datetime(2024, 3, 1, 12) - datetime(1904, 1, 1)).total_seconds())
    mvhd = b"\x00\x00\x00\x00" + secs.to_bytes(4, "big") + secs.to_bytes(4, "big") + bytes(88)
    moov = (8 + 8 + len(mvhd)).to_bytes(4, "big") + b"moov" + (8 + len(mvhd)).to_bytes(4, "big") + b"mvhd" + mvhd
    p = tmp_path / "c.mp4"
    p.write_bytes(b"\x00\x00\x00\x10ftypisom\x00\x00\x00\x00" + moov)
    assert mp4_creation_time(p).isoformat() == "2024-03-01T12:00:00+00:00"
    assert mp4_creation_time(tmp_path / "missing.mp4") is None


# ---------------------------------------------------------------- stills with EXIF

def test_image_folder_times_from_exif_else_index_over_fps(tmp_path):
    from PIL import Image

    frames = random_frames(4)
    stamps = [("2025:06:01 10:00:00", "100"), ("2025:06:01 10:00:00", "600"), ("2025:06:01 10:00:01", "350"),
              ("2025:06:01 10:00:02", "0")]
    folder = tmp_path / "stills"
    folder.mkdir()
    for i, (f, (dt, ss)) in enumerate(zip(frames, stamps)):
        im = Image.fromarray(f[:, :, ::-1])
        exif = Image.Exif()
        exif.get_ifd(0x8769).update({36867: dt, 37521: ss})
        im.save(folder / f"img{i}.jpg", exif=exif, quality=95)
    assert exif_time(folder / "img1.jpg") == datetime(2025, 6, 1, 10, 0, 0, 600000)
    r = FrameReader(folder)
    assert r.timestamps_from.startswith("EXIF") and r.start_time == datetime(2025, 6, 1, 10, 0, 0, 100000)
    assert np.allclose([f.timestamp for f in r], [0.0, 0.5, 1.25, 1.9])
    # PNGs carry no EXIF: index / fps
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"p{i}.png"), f)
    p = FrameReader(sorted(tmp_path.glob("p*.png")), fps=5.0)
    assert p.timestamps_from == "index / fps" and [f.timestamp for f in p] == [0.0, 0.2, 0.4, 0.6]


# ---------------------------------------------------------------- ROS bags

def write_bag(path: Path, frames: list[np.ndarray], fps: float, ros: int, topics=("raw", "compressed"),
              storage: str = "sqlite3") -> Path:
    """A ROS 1 or ROS 2 bag with /cam/image_raw (bgr8) and /cam/image_raw/compressed (PNG)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    Image, Compressed = ts.types["sensor_msgs/msg/Image"], ts.types["sensor_msgs/msg/CompressedImage"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    t0 = 1_700_000_000_000_000_000
    if ros == 1:
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        writer = Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
        ser = ts.serialize_cdr
    with writer:
        conns = {}
        if "raw" in topics:
            conns["raw"] = writer.add_connection("/cam/image_raw", Image.__msgtype__, typestore=ts)
        if "compressed" in topics:
            conns["compressed"] = writer.add_connection("/cam/image_raw/compressed", Compressed.__msgtype__,
                                                        typestore=ts)
        writer.add_connection("/imu", ts.types["sensor_msgs/msg/Imu"].__msgtype__, typestore=ts)
        for i, f in enumerate(frames):
            ns = t0 + int(round(i / fps * 1e9))
            hdr = Header(**({"seq": i} if ros == 1 else {}), stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9),
                         frame_id="cam")
            rec = ns + 3_000_000   # recorded a little after capture: the header time must win
            if "raw" in conns:
                h, w = f.shape[:2]
                msg = Image(header=hdr, height=h, width=w, encoding="bgr8", is_bigendian=0, step=3 * w,
                            data=np.ascontiguousarray(f).reshape(-1))
                writer.write(conns["raw"], rec, ser(msg, Image.__msgtype__))
            if "compressed" in conns:
                msg = Compressed(header=hdr, format="bgr8; png compressed bgr8",
                                 data=np.frombuffer(cv2.imencode(".png", f)[1].tobytes(), np.uint8))
                writer.write(conns["compressed"], rec, ser(msg, Compressed.__msgtype__))
    return path


@pytest.mark.parametrize("ros,storage,name", [(1, None, "dive.bag"), (2, "sqlite3", "dive2"),
                                              (2, "mcap", "dive_mcap")])
def test_bag_raw_and_compressed_frames_and_header_times(tmp_path, ros, storage, name):
    frames = random_frames(6)
    bag = write_bag(tmp_path / name, frames, 20.0, ros, storage=storage or "sqlite3")
    for topic in ("/cam/image_raw", "/cam/image_raw/compressed"):
        r = FrameReader(bag, topic=topic, start_frame=1)
        assert r.kind == "bag" and r.frame_count == 6 and (r.width, r.height) == (64, 48)
        got = list(r)
        assert [f.index for f in got] == [1, 2, 3, 4, 5]
        assert np.allclose([f.timestamp for f in got], np.arange(1, 6) / 20.0, atol=1e-9)
        assert all(np.array_equal(f.image, frames[f.index]) for f in got)
        assert r.start_time.timestamp() == pytest.approx(1_700_000_000.0)
    if ros == 2:   # a ROS 2 storage file opens on its own too
        store = next(bag.glob("*.db3"), None) or next(bag.glob("*.mcap"))
        assert len(list(FrameReader(store, topic="/cam/image_raw"))) == 6


def test_bag_without_the_topic_lists_its_image_topics(tmp_path):
    bag = write_bag(tmp_path / "d.bag", random_frames(2), 10.0, 1)
    with pytest.raises(InputError, match=r"no topic /camera/left; its image topics: /cam/image_raw, "
                                         r"/cam/image_raw/compressed"):
        FrameReader(bag, topic="/camera/left")
    with pytest.raises(InputError, match="several image topics; choose one with --topic"):
        FrameReader(bag)
    with pytest.raises(InputError, match="holds sensor_msgs/msg/Imu, not images"):
        FrameReader(bag, topic="/imu")
    one = write_bag(tmp_path / "one.bag", random_frames(2), 10.0, 1, topics=("raw",))
    assert FrameReader(one).frame_count == 2   # a single image topic needs no --topic
    with pytest.raises(ConfigError, match="--topic is for ROS bags"):
        FrameReader(lossless_video(tmp_path / "v.mkv", random_frames(2), 10.0), topic="/x")


# ---------------------------------------------------------------- decode ahead

def test_decode_ahead_gives_the_same_frames_and_raises_in_the_consumer(tmp_path):
    frames = random_frames(12)
    v = lossless_video(tmp_path / "v.mkv", frames, 10.0)
    r = FrameReader(v)
    ahead = DecodeAhead(r, transform=lambda f: f._replace(image=f.image[::2, ::2]), depth=2)
    got = list(ahead)
    assert [f.index for f in got] == list(range(12)) and ahead.failed == [] and ahead.fps == 10.0
    assert all(np.array_equal(f.image, frames[f.index][::2, ::2]) for f in got)
    for i, f in enumerate(ahead):   # leaving early stops the thread; a new pass starts over
        if i == 2:
            break
    assert next(iter(ahead)).index == 0

    def broken():
        yield from got[:3]
        raise InputError("boom", path="x")
    with pytest.raises(InputError, match="boom"):
        list(DecodeAhead(broken()))


def test_decode_ahead_started_before_the_loop_hands_the_same_frames_to_the_next_pass():
    """``DecodeAhead.start`` (track_video: the first frames decoded during its set-up): the
    producer runs before any ``next``, up to the queue's depth; the next pass takes those frames,
    the same as a pass begun by iterating; an iterator never advanced starts nothing; ``close``
    ends a started pass that is never iterated."""
    import threading
    import time

    seen = []
    src = list(range(10))

    def transform(i):
        seen.append(i)
        return i * 10
    ahead = DecodeAhead(src, transform=transform, depth=3)
    iter(ahead)
    time.sleep(0.2)
    assert seen == []                                  # lazy: no pass without a next
    ahead.start()
    for _ in range(200):                               # the producer fills the queue on its own
        if len(seen) >= 4:
            break
        time.sleep(0.01)
    assert seen[:4] == [0, 1, 2, 3] and len(seen) <= 5  # depth 3 queued, one more waiting to be put
    assert list(ahead) == [10 * i for i in src]
    assert list(ahead) == [10 * i for i in src]        # and a later pass starts over as before
    ahead.start()
    names = {t.name for t in threading.enumerate()}
    assert "vbm-decode-ahead" in names
    ahead.close()
    assert all(t.name != "vbm-decode-ahead" or not t.is_alive() for t in threading.enumerate())


def test_an_interrupt_that_leaves_the_queue_locked_does_not_hang_the_consumer(monkeypatch):
    """A Ctrl-C / SIGTERM can raise inside ``Queue.get`` after it took the queue's lock (a
    with-statement is not signal-safe); leaving the loop must not take that lock again (it drained
    the queue before: the interrupted ``vbm track`` hung there in CI instead of saving). Simulated:
    the second ``get`` takes the lock and raises KeyboardInterrupt holding it."""
    import queue
    import threading

    import vbm.io.decode_ahead as da

    class Leaky(queue.Queue):
        calls = 0

        def get(self, block=True, timeout=None):
            Leaky.calls += 1
            if Leaky.calls == 2:
                self.mutex.acquire()          # never released: the interrupted with-statement
                raise KeyboardInterrupt("signal SIGTERM")
            return super().get(block, timeout)

    monkeypatch.setattr(da.queue, "Queue", Leaky)
    frames = [np.zeros((4, 4), np.uint8)] * 50
    outcome: list[str] = []

    def consume() -> None:
        try:
            for _ in DecodeAhead(frames, depth=2):
                pass
        except KeyboardInterrupt:
            outcome.append("interrupted")

    t = threading.Thread(target=consume, daemon=True)
    t.start()
    t.join(60.0)                  # a deadlock detector, not a speed limit (it returns in ~2 s)
    assert outcome == ["interrupted"] and not t.is_alive()


# ---------------------------------------------------------------- camera at another size

def test_camera_resized_is_the_camera_of_the_resampled_image():
    from vbm.camera import FlatPortCamera, FlatPortHousing, OpenCVCamera

    lens = OpenCVCamera(640, 480, 500.0, 502.0, 321.0, 238.5, -0.1, 0.02, 0.001, -0.0005, 0.0)
    fp = FlatPortCamera(lens, FlatPortHousing((0.0, 0.0, 1.0), 0.02, 0.005, 1.0, 1.49, 1.333))
    P = np.random.default_rng(1).uniform([-0.3, -0.2, 0.5], [0.3, 0.2, 1.5], (200, 3))
    for cam in (lens, fp):
        big = cam.scaled(3.0)
        assert big.image_size == (1920, 1440) and type(big) is type(cam)
        px, ok = cam.project(P)
        px3, ok3 = big.project(P)
        # pixel centres: u' = (u + 0.5) s - 0.5
        assert np.array_equal(ok, ok3) and np.allclose(px3[ok], (px[ok] + 0.5) * 3.0 - 0.5, atol=1e-6)
    assert fp.scaled(0.5).housing == fp.housing
    same, note = lens.fitted_to(1280, 960, 0.01)
    assert same.image_size == (1280, 960) and "scaled ×2" in note
    assert lens.fitted_to(640, 480, 0.01) == (lens, None)
    with pytest.raises(ConfigError, match=r"1920×1080 px but the camera is 640×480: a different aspect ratio"):
        lens.fitted_to(1920, 1080, 0.01)


def test_markers_and_calibrate_read_bags_like_videos(tmp_path):
    """`vbm markers` and `vbm calibrate` take a bag (and --topic) wherever they take a video."""
    from vbm.calibrate.frames import _video_frames, expand_inputs
    from vbm.markers.core import estimate_marker_poses

    frames = random_frames(5)
    bag = write_bag(tmp_path / "b.bag", frames, 10.0, 1)
    assert expand_inputs([bag]) == [("video", bag)]
    got = list(_video_frames(bag, 150, "/cam/image_raw/compressed"))
    assert [i for i, _ in got] == [0, 1, 2, 3, 4] and np.array_equal(got[3][1], frames[3])
    with pytest.raises(InputError, match="no topic /x"):
        sd = Path(__file__).resolve().parent.parent / "sample_data"
        estimate_marker_poses(bag, sd / "camera_true.yaml", sd / "markers_layout.yaml", topic="/x")


def test_rescale_camera_command_writes_the_scaled_camera(tmp_path, capsys):
    from cli.main import main as vbm_main
    from vbm.io.camera_file import load_camera

    sd = Path(__file__).resolve().parent.parent / "sample_data"
    out = tmp_path / "cam2x.yaml"
    assert vbm_main(["rescale-camera", str(sd / "camera_true.yaml"), "--size", "1280x960", "-o", str(out)]) == 0
    a, b = load_camera(sd / "camera_true.yaml"), load_camera(out)
    assert b.image_size == (1280, 960) and b.fx == pytest.approx(2 * a.fx) and b.housing == a.housing
    assert vbm_main(["rescale-camera", str(sd / "camera_true.yaml"), "--size", "1920x1080", "-o", str(out)]) == 2
    assert "a different aspect ratio" in capsys.readouterr().err
