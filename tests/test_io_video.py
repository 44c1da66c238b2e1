"""FrameReader over videos, folders, globs and lists; failed frames counted and skipped; VideoWriter."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from vbm.errors import ConfigError, InputError
from vbm.io.video import DEFAULT_FPS, FrameReader, VideoWriter, natural_key


def grey_level(img):
    return float(img.mean())


def write_video(path, n, fps=10.0, fourcc="mp4v", size=(64, 48)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), (10 * i) % 250, np.uint8))
    w.release()
    return path


# ---------------------------------------------------------------- videos

def test_video_frames_indices_timestamps_content(tiny_video):
    r = FrameReader(tiny_video)
    assert r.is_video and r.fps == 10.0 and r.frame_count == 20 and r.expected_frames == 20
    frames = list(r)
    assert [f.index for f in frames] == list(range(20))
    assert [f.timestamp for f in frames] == [i / 10.0 for i in range(20)]
    for f in frames:
        assert f.image.dtype == np.uint8 and f.image.shape == (48, 64, 3)
        assert abs(grey_level(f.image) - 10 * f.index) < 4  # lossy codec, flat frames
    assert r.failed == []
    # a second pass reads the same frames again
    assert [f.index for f in r] == list(range(20))


def test_video_start_end_stride(tiny_video):
    r = FrameReader(tiny_video, start=0.55, end=1.5, stride=3)
    frames = list(r)
    assert [f.index for f in frames] == [6, 9, 12]
    assert r.expected_frames == 3
    assert [abs(grey_level(f.image) - 10 * f.index) < 4 for f in frames] == [True] * 3


def test_video_frame_index_range(tiny_video):
    r = FrameReader(tiny_video, start_frame=5, end_frame=11, stride=2)
    assert [f.index for f in r] == [5, 7, 9] and r.expected_frames == 3
    # seconds and indices combine: the tighter bound wins
    assert [f.index for f in FrameReader(tiny_video, start=0.8, start_frame=5, end_frame=10)] == [8, 9]
    with pytest.raises(ConfigError, match="end_frame"):
        FrameReader(tiny_video, start_frame=5, end_frame=5)
    with pytest.raises(ConfigError, match="start_frame"):
        FrameReader(tiny_video, start_frame=1.5)


def test_video_seek_matches_decoding_forward(tmp_path, monkeypatch):
    import vbm.io.video as video

    path = write_video(tmp_path / "long.mp4", 420, fps=10.0)
    seek = [(f.index, f.timestamp, round(grey_level(f.image))) for f in FrameReader(path, start=36.0, end=37.0)]
    monkeypatch.setattr(video, "SEEK_MIN_FRAMES", 10**9)  # force decoding from the first frame
    forward = [(f.index, f.timestamp, round(grey_level(f.image))) for f in FrameReader(path, start=36.0, end=37.0)]
    assert [i for i, _, _ in seek] == list(range(360, 370))
    assert seek == forward
    monkeypatch.setattr(video, "SEEK_MIN_FRAMES", 300)
    by_index = [(f.index, f.timestamp, round(grey_level(f.image))) for f in FrameReader(path, start_frame=360, end_frame=370)]
    assert by_index == forward


def test_corrupt_frame_in_mp4_is_skipped_and_counted(tiny_video, tmp_path):
    data = bytearray(tiny_video.read_bytes())
    mdat = data.find(b"mdat")
    assert mdat > 0
    moov = data.find(b"moov")
    # wipe a stretch in the middle of the coded frames (mp4v writes the index after them)
    a = mdat + (moov - mdat) // 3
    data[a:a + 400] = bytes(400)
    bad = tmp_path / "corrupt.mp4"
    bad.write_bytes(bytes(data))
    r = FrameReader(bad)
    frames = list(r)
    got = [f.index for f in frames]
    assert len(r.failed) >= 1
    assert sorted(got + r.failed) == list(range(20)) and not set(got) & set(r.failed)
    assert got == sorted(got)
    # frames are labelled with their own index, not shifted by the lost ones
    assert all(f.timestamp == f.index / 10.0 for f in frames)
    assert abs(grey_level(frames[-1].image) - 10 * frames[-1].index) < 8


def test_truncated_avi_reports_the_lost_tail(tmp_path):
    full = write_video(tmp_path / "v.avi", 20, fourcc="MJPG")
    data = full.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = FrameReader(cut)
    frames = list(r)
    assert r.frame_count == 20 and 0 < len(frames) < 20
    assert [f.index for f in frames] == list(range(len(frames)))
    assert r.failed == list(range(len(frames), 20))


def test_truncated_mp4_without_index_cannot_be_opened(tiny_video, tmp_path):
    cut = tmp_path / "cut.mp4"
    data = tiny_video.read_bytes()
    cut.write_bytes(data[:data.find(b"moov") - 4])  # mp4v puts the moov index after the frames
    with pytest.raises(InputError, match=r"cut\.mp4: cannot open the video"):
        FrameReader(cut)


def test_missing_and_junk_sources(tmp_path):
    with pytest.raises(InputError, match=r"nope\.mp4: not found"):
        FrameReader(tmp_path / "nope.mp4")
    (tmp_path / "junk.mp4").write_bytes(b"not a video" * 100)
    with pytest.raises(InputError, match="cannot open"):
        FrameReader(tmp_path / "junk.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="folder has no images"):
        FrameReader(tmp_path / "empty")
    with pytest.raises(InputError, match="pattern matches no images"):
        FrameReader(str(tmp_path / "*.png"))


def test_bad_options(tiny_video):
    with pytest.raises(ConfigError, match="stride"):
        FrameReader(tiny_video, stride=0)
    with pytest.raises(ConfigError, match="end"):
        FrameReader(tiny_video, start=2.0, end=1.0)
    with pytest.raises(ConfigError, match="start"):
        FrameReader(tiny_video, start=-1.0)


# ---------------------------------------------------------------- images

def make_folder(tmp_path, n=12, corrupt=(4,)):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(n):
        p = folder / f"img{i}.png"
        if i in corrupt:
            p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
        else:
            cv2.imwrite(str(p), np.full((20, 30, 3), 10 * i, np.uint8))
    (folder / "notes.txt").write_text("not an image")
    return folder


def test_natural_key_sorts_numbers():
    assert sorted(["img10.png", "img2.png", "IMG1.png"], key=natural_key) == ["IMG1.png", "img2.png", "img10.png"]


def test_folder_natural_order_and_corrupt_png(tmp_path):
    folder = make_folder(tmp_path)
    r = FrameReader(folder)
    assert not r.is_video and r.fps == DEFAULT_FPS and r.frame_count == 12
    frames = list(r)
    assert [f.index for f in frames] == [i for i in range(12) if i != 4]
    assert r.failed == [4]
    for f in frames:
        assert f.timestamp == f.index / DEFAULT_FPS
        assert grey_level(f.image) == 10 * f.index  # PNG is lossless: order is natural, not lexical
    assert (r.width, r.height) == (30, 20)


def test_folder_fps_start_end_stride(tmp_path):
    folder = make_folder(tmp_path, corrupt=())
    r = FrameReader(folder, start=0.4, end=2.0, stride=2, fps=5.0)
    frames = list(r)
    assert [f.index for f in frames] == [2, 4, 6, 8]
    assert [f.timestamp for f in frames] == [0.4, 0.8, 1.2, 1.6]
    assert r.expected_frames == 4
    assert [f.index for f in FrameReader(folder, start_frame=9)] == [9, 10, 11]


def test_glob_and_list_sources(tmp_path):
    folder = make_folder(tmp_path, corrupt=())
    r = FrameReader(str(folder / "img1*.png"))  # img1, img10, img11
    assert [grey_level(f.image) for f in r] == [10, 100, 110]
    paths = [folder / "img3.png", folder / "img0.png"]
    assert [(f.index, grey_level(f.image)) for f in FrameReader(paths)] == [(0, 30), (1, 0)]
    with pytest.raises(InputError, match="image not found"):
        FrameReader([folder / "missing.png"])


def test_grey_and_16bit_images_become_bgr8(tmp_path):
    folder = tmp_path / "g"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.full((5, 6), 77, np.uint8))
    cv2.imwrite(str(folder / "b.png"), np.full((5, 6), 0x4D00, np.uint16))
    imgs = [f.image for f in FrameReader(folder)]
    assert all(im.shape == (5, 6, 3) and im.dtype == np.uint8 for im in imgs)
    assert imgs[0][0, 0].tolist() == [77, 77, 77] and imgs[1][0, 0].tolist() == [0x4D] * 3


# ---------------------------------------------------------------- writer

def test_video_writer_atomic(tmp_path):
    out = tmp_path / "out" / "preview.mp4"
    with VideoWriter(out, 25.0, (64, 48)) as w:
        for i in range(15):
            w.write(np.full((48, 64, 3), 15 * i, np.uint8))
        assert not out.exists()  # only the temporary file exists while writing
    assert w.frames_written == 15
    r = FrameReader(out)
    assert r.fps == 25.0 and len(list(r)) == 15 and r.failed == []
    assert [p.name for p in out.parent.iterdir()] == ["preview.mp4"]
    before = out.read_bytes()
    with pytest.raises(RuntimeError):
        with VideoWriter(out, 25.0, (64, 48)) as w:
            w.write(np.zeros((48, 64, 3), np.uint8))
            raise RuntimeError("stop")
    assert out.read_bytes() == before
    assert [p.name for p in out.parent.iterdir()] == ["preview.mp4"]
    w = VideoWriter(tmp_path / "x.mp4", 10.0, (64, 48))
    with pytest.raises(ValueError, match="the video is 64×48"):
        w.write(np.zeros((10, 10, 3), np.uint8))
    w.abort()
    assert not (tmp_path / "x.mp4").exists()


def test_video_writer_output_has_normal_permissions(tmp_path) -> None:
    """The finished mp4 gets the permissions open() would give (mkstemp's 0600 would hide it from others)."""
    import os

    import numpy as np

    from vbm.io.video import VideoWriter

    umask = os.umask(0o022)
    try:
        w = VideoWriter(tmp_path / "v.mp4", 10.0, (32, 24))
        w.write(np.zeros((24, 32, 3), np.uint8))
        path = w.close()
    finally:
        os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o644


# ---------------------------------------------------------------- PyAV decoding (frontend.decoder)

@pytest.mark.skipif(not __import__("vbm.io.av_capture", fromlist=["available"]).available(), reason="PyAV not installed")
def test_av_decoder_gives_opencvs_frames_times_and_failures(tiny_video, tmp_path, monkeypatch):
    import vbm.io.video as video

    def frames(path, **kw):
        out = {}
        for dec in ("cv2", "av"):
            r = FrameReader(path, decoder=dec, **kw)
            fr = list(r)
            out[dec] = ([(f.index, f.timestamp) for f in fr], [np.asarray(f.image) for f in fr], r.failed)
        assert out["cv2"][0] == out["av"][0] and out["cv2"][2] == out["av"][2]
        assert all(np.array_equal(a, b) for a, b in zip(out["cv2"][1], out["av"][1]))   # same swscale BGR
        return out["av"]

    assert len(frames(tiny_video)[0]) == 20
    assert [i for i, _ in frames(tiny_video, start=0.55, end=1.5, stride=3)[0]] == [6, 9, 12]
    long = write_video(tmp_path / "long.mp4", 420, fps=10.0)
    assert [i for i, _ in frames(long, start=36.0, end=37.0)[0]] == list(range(360, 370))   # seeks
    data = bytearray(tiny_video.read_bytes())
    mdat, moov = data.find(b"mdat"), data.find(b"moov")
    a = mdat + (moov - mdat) // 3
    data[a:a + 400] = bytes(400)
    (tmp_path / "corrupt.mp4").write_bytes(bytes(data))
    got, _, failed = frames(tmp_path / "corrupt.mp4")
    assert failed and sorted([i for i, _ in got] + failed) == list(range(20))


@pytest.mark.skipif(not __import__("vbm.io.av_capture", fromlist=["available"]).available(), reason="PyAV not installed")
def test_av_frame_grey_at_a_smaller_size_is_opencvs_grey_and_area_resize(tmp_path):
    from vbm.io.av_capture import DecodedFrame

    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), np.uint8), (5, 5), 1.5)
    path = tmp_path / "v.mkv"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (320, 240))
    for _ in range(3):
        w.write(img)
    w.release()
    fr = next(iter(FrameReader(path, decoder="av")))
    assert isinstance(fr.image, DecodedFrame) and fr.image.shape == (240, 320, 3)
    ref = cv2.resize(cv2.cvtColor(np.asarray(fr.image), cv2.COLOR_BGR2GRAY), (160, 120), interpolation=cv2.INTER_AREA)
    g = fr.image.gray_at((160, 120))
    assert g.shape == (120, 160) and g.dtype == np.uint8
    # luma from the Y plane (full range) vs grey from the clipped BGR: within a few levels
    assert np.abs(g.astype(int) - ref).mean() < 2.5 and np.abs(g.astype(int) - ref).max() <= 12


def _decode_order_stamped_video(path, n=40, fps=20):
    """An H.264 video with B-frames whose packets are re-stamped pts = dts (decode order), as a
    muxer that drops the reorder information writes them; each frame's grey level is its index."""
    av = pytest.importorskip("av")
    if "libx264" not in av.codecs_available:
        pytest.skip("PyAV without libx264")
    raw = path.with_suffix(".raw.mp4")
    with av.open(str(raw), "w") as out:
        s = out.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        s.options = {"bf": "3", "g": "12", "crf": "10"}
        for i in range(n):
            img = np.full((48, 64, 3), 5 * i, np.uint8)
            out.mux(s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        out.mux(s.encode(None))
    with av.open(str(raw)) as src, av.open(str(path), "w") as dst:
        ins = src.streams.video[0]
        o = dst.add_stream_from_template(ins)
        packets = [p for p in src.demux(ins) if p.size]
        d0 = min(p.dts for p in packets)
        for p in packets:
            p.dts = p.pts = p.dts - d0   # decode-order times
            p.stream = o
            dst.mux(p)
    return path


def test_times_in_decode_order_are_ignored_and_frames_keep_presentation_order(tmp_path):
    # a real case: AQUALOC's HEVC clip (shared data) is stamped this way: 0, 100, 150, 50 ms
    from vbm.io.av_capture import times_in_decode_order
    path = _decode_order_stamped_video(tmp_path / "decode_order.mp4")
    assert times_in_decode_order(path)
    for decoder in ("cv2", "av"):
        r = FrameReader(path, decoder=decoder)
        assert "decode order" in r.timestamps_from
        frames = list(r)
        assert len(frames) == 40
        assert [f.timestamp for f in frames] == pytest.approx([i / 20 for i in range(40)])
        levels = [grey_level(np.asarray(f.image)) for f in frames]
        assert np.all(np.diff(levels) > 2)   # the decoder's output order is the presentation order
    # a properly stamped B-frame video keeps its container times
    assert not times_in_decode_order(tmp_path / "decode_order.raw.mp4")
    assert FrameReader(tmp_path / "decode_order.raw.mp4").timestamps_from == "container frame times"
