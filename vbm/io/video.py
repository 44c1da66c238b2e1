"""Frames from videos (one file or chapters), image folders, globs, lists and ROS bags; mp4 writing.

``FrameReader`` yields ``Frame(index, timestamp, image)``: ``index`` is the frame's position
in the whole source (not in the selection), ``timestamp`` is seconds from the start — the
container's frame time for videos when it has one (continued across chapter files), EXIF
times for stills that have them, header stamps for bags, else ``index / fps`` — and ``image``
is BGR uint8. Frames that fail to decode are skipped and their indices kept in ``.failed``.
"""
from __future__ import annotations

import glob as _glob
import math
import os
import re
import tempfile
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np

from vbm.io.pixels import to_bgr8 as _to_bgr8
from vbm.errors import ConfigError, InputError
from vbm.io.atomic import publish

# FFmpeg (inside OpenCV) logs decode errors to stderr; vbm never prints, it counts failures.
# AV_LOG_QUIET = -8. Set before cv2 opens the first video; a user's own setting wins.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import cv2  # noqa: E402

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".pgm", ".ppm", ".pnm",
                    ".jp2", ".exr", ".hdr", ".pfm", ".sr", ".ras", ".pbm")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv", ".webm", ".mts",
                    ".m2ts", ".ts", ".3gp", ".flv", ".ogv", ".mjpeg", ".mjpg", ".h264", ".h265", ".hevc")
BAG_EXTENSIONS = (".bag", ".db3", ".mcap")
DEFAULT_FPS = 30.0  # image folders and globs have no frame times; index / fps, 30 unless told
# A failed grab before the container's frame count is a corrupt frame; this many in a row means
# the rest of the file is unreadable (truncated), so stop instead of grabbing to the end.
MAX_CONSECUTIVE_FAILURES = 250
# Seek instead of decoding forward when --start is this many frames in; land this many frames
# early and decode forward so the first frame is exact even when seeking is keyframe-coarse.
UNKNOWN_COUNT_FAILURES = 25  # without a frame count, this many failed grabs in a row end the stream
SEEK_MIN_FRAMES = 300
# A container frame time within this of index / fps is that frame time, rounded by the container
# (MKV and AVI store whole milliseconds); a variable frame rate differs by far more.
CONTAINER_TIME_SNAP_S = 1e-3
SEEK_MARGIN_FRAMES = 60
DECODERS = ("cv2", "av")   # OpenCV's capture (BGR frames); PyAV (vbm.io.av_capture: grey at the processing size)


def _av_available() -> bool:
    from vbm.io.av_capture import available
    return available()


class Frame(NamedTuple):
    """One decoded frame: source index, time (s) and BGR uint8 image."""

    index: int
    timestamp: float
    image: np.ndarray


def natural_key(s: str) -> list:
    """Sort key where digit runs compare as numbers: img2 < img10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


def read_image(path: str | Path) -> np.ndarray:
    """A BGR uint8 image from a file; InputError when missing or not decodable."""
    path = Path(path)
    if not path.is_file():
        raise InputError("image not found", path=path)
    data = np.fromfile(path, dtype=np.uint8)  # works for non-ASCII paths, unlike cv2.imread
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError("cannot decode the image (corrupt or unsupported format)", path=path)
    return _to_bgr8(img)


@dataclass
class VideoFile:
    """One file of a (possibly multi-file) video: its container's frame rate, size and count."""

    path: Path
    fps: float | None
    frame_count: int | None
    width: int
    height: int
    creation_time: datetime | None
    # the container's frame times are in decode order (vbm.io.av_capture.times_in_decode_order):
    # frames are then timed index / fps
    times_in_decode_order: bool = False

    @classmethod
    def probe(cls, path: Path) -> "VideoFile":
        cap = _open_video(path)
        fps = cap.get(cv2.CAP_PROP_FPS)
        count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        cap.release()
        good_fps = math.isfinite(fps) and 0 < fps < 10000
        from vbm.io.av_capture import times_in_decode_order
        return cls(path, float(fps) if good_fps else None,
                   int(count) if math.isfinite(count) and count > 0 else None, w, h, mp4_creation_time(path),
                   times_in_decode_order(path))


def _open_video(path: Path, decoder: str = "cv2") -> Any:
    if decoder == "av":
        from vbm.io.av_capture import AvCapture
        try:
            return AvCapture(path)
        except Exception:   # PyAV cannot read it (av.error.FFmpegError and kin): OpenCV may
            pass
    cap = cv2.VideoCapture(str(path), cv2.CAP_ANY)
    if not cap.isOpened():
        cap.release()
        raise InputError("cannot open the video (unsupported, corrupt, or truncated before its index)", path=path)
    # FFmpeg frames (10-bit HEVC included) are converted to 8-bit BGR (OpenCV's default, made explicit);
    # a 16-bit frame from another backend is cut to 8 bit by _to_bgr8
    cap.set(cv2.CAP_PROP_CONVERT_RGB, 1)
    return cap


def is_bag(path: str | Path) -> bool:
    """A ROS 1 bag (.bag), a ROS 2 storage file (.db3, .mcap) or a ROS 2 bag folder (metadata.yaml)."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in BAG_EXTENSIONS
    return p.is_dir() and (p / "metadata.yaml").is_file()


def _classify(source: str | Path | Sequence[str | Path]) -> tuple[str, list[Path]]:
    """("videos" | "images" | "bag", paths) of a source; InputError when it is none of them."""
    if isinstance(source, (list, tuple)):
        paths = [Path(p) for p in source]
        if not paths:
            raise InputError("empty list of files", path="frames")
        missing = [p for p in paths if not p.is_file() and not is_bag(p)]
        if missing:
            kind = "image" if missing[0].suffix.lower() in IMAGE_EXTENSIONS else "file"
            raise InputError(f"{kind} not found", path=missing[0])
        if len(paths) == 1:
            return _classify(paths[0])
        videos = [p for p in paths if p.suffix.lower() not in IMAGE_EXTENSIONS]
        if videos and len(videos) != len(paths):
            raise InputError("a mix of videos and images; give the video files (chapters of one dive) or the "
                             "images, not both", path=videos[0])
        if any(is_bag(p) for p in paths):
            raise InputError("one ROS bag at a time (with --topic)", path=paths[0])
        return ("videos", paths) if videos else ("images", paths)
    p = Path(source)
    if is_bag(p):
        return "bag", [p]
    if p.is_dir():
        imgs = sorted((q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS),
                      key=lambda q: natural_key(q.name))
        if not imgs:
            raise InputError(f"folder has no images ({', '.join(IMAGE_EXTENSIONS[:6])}, ...)", path=p)
        return "images", imgs
    if p.is_file():
        return ("images", [p]) if p.suffix.lower() in IMAGE_EXTENSIONS else ("videos", [p])
    if _is_glob(str(source)):
        matches = sorted((Path(m) for m in _glob.glob(str(source), recursive=True) if Path(m).is_file()),
                         key=lambda q: natural_key(str(q)))
        imgs = [m for m in matches if m.suffix.lower() in IMAGE_EXTENSIONS]
        vids = [m for m in matches if m.suffix.lower() in VIDEO_EXTENSIONS]
        if imgs and vids:
            raise InputError(f"pattern matches {len(vids)} videos and {len(imgs)} images; make it match one kind",
                             path=source)
        if vids:
            return "videos", vids
        if imgs:
            return "images", imgs
        raise InputError("pattern matches no images or videos", path=source)
    raise InputError("not found (expected a video file, an image folder, a glob or a ROS bag)", path=p)


class FrameReader:
    """Iterate the frames of a video (one file or several chapters), images, or a ROS bag topic.

    Sources: a video file; a list or glob of video files, read in order as one dive (the
    chapters a camera splits a recording into: same size and frame rate, timestamps continue
    across files); an image folder, a glob or a list of images (times from EXIF
    DateTimeOriginal + SubSecTimeOriginal when every image has them, else index / fps); a ROS 1
    or ROS 2 bag with ``topic`` (sensor_msgs/Image or CompressedImage; times from the headers).

    ``start``/``end`` select ``start <= timestamp < end`` (seconds); ``start_frame``/``end_frame``
    select ``start_frame <= index < end_frame`` (both kinds may be combined); ``stride`` keeps
    every stride-th frame counted from the first selected one. ``fps`` gives image folders their
    frame rate (default 30) and videos whose container has none. Each iteration reads the
    source again from the start and resets ``.failed``. ``.width``/``.height`` are known on
    construction; ``.start_time`` is the absolute time of timestamp 0 when the source records
    one (the first file's container creation time, the first EXIF time, the first header
    stamp), else None.
    """

    def __init__(self, source: str | Path | Sequence[str | Path], start: float | None = None,
                 end: float | None = None, stride: int = 1, fps: float | None = None,
                 start_frame: int | None = None, end_frame: int | None = None, topic: str | None = None,
                 decoder: str = "cv2"):
        if decoder not in DECODERS:
            raise ConfigError(f"expected one of {list(DECODERS)}, got {decoder!r}", field="decoder")
        # "av": videos decode through PyAV and yield vbm.io.av_capture.DecodedFrame images (BGR on
        # demand, grey at any size by swscale) - for the tracker's reduced processing size
        self.decoder = "av" if decoder == "av" and _av_available() else "cv2"
        if isinstance(stride, bool) or int(stride) != stride or int(stride) < 1:
            raise ConfigError(f"expected a positive integer, got {stride!r}", field="stride")
        for name, v in (("start", start), ("end", end), ("fps", fps)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"expected a non-negative number of seconds, got {v!r}", field=name)
        if fps is not None and fps <= 0:
            raise ConfigError(f"expected a positive frame rate, got {fps!r}", field="fps")
        if start is not None and end is not None and end <= start:
            raise ConfigError(f"end ({end} s) must be after start ({start} s)", field="end")
        for name, v in (("start_frame", start_frame), ("end_frame", end_frame)):
            if v is not None and (isinstance(v, bool) or not float(v).is_integer() or v < 0):
                raise ConfigError(f"expected a frame index (integer >= 0), got {v!r}", field=name)
        if start_frame is not None and end_frame is not None and end_frame <= start_frame:
            raise ConfigError(f"end_frame ({end_frame}) must be after start_frame ({start_frame})", field="end_frame")
        self.start, self.end, self.stride = start, end, int(stride)
        self.start_frame = None if start_frame is None else int(start_frame)
        self.end_frame = None if end_frame is None else int(end_frame)
        self.failed: list[int] = []
        self.kind, paths = _classify(source)
        self.source = (f"{len(source)} files" if isinstance(source, (list, tuple)) and len(source) > 1
                       else str(source[0] if isinstance(source, (list, tuple)) else source))
        self.start_time: datetime | None = None
        self.timestamps_from = "index / fps"
        self._paths: list[Path] | None = None
        self._videos: list[VideoFile] = []
        self._bag = None
        if topic is not None and self.kind != "bag":
            raise ConfigError(f"--topic is for ROS bags; {self.source} is not one", field="topic")
        if self.kind == "videos":
            self._open_chapters(paths, fps)
        elif self.kind == "images":
            self._paths = paths
            self.fps = float(fps or DEFAULT_FPS)
            self.fps_from_container = False
            self.frame_count = len(paths)
            self.width = self.height = None   # from the first decodable image (corrupt ones are skipped)
            for p in paths:
                try:
                    self.height, self.width = read_image(p).shape[:2]
                    break
                except InputError:
                    continue
            self._times = self._exif_times()
        else:
            from vbm.io.rosbag import BagTopic
            self._bag = BagTopic(paths[0], topic)
            self.frame_count = self._bag.count
            self.fps = float(fps or self._bag.fps or DEFAULT_FPS)
            self.fps_from_container = self._bag.fps is not None
            self.width, self.height = self._bag.width, self._bag.height
            self.start_time = self._bag.start_time
            self.timestamps_from = "message header stamps"

    # -- construction --------------------------------------------------------------------
    def _open_chapters(self, paths: list[Path], fps: float | None) -> None:
        self._videos = [VideoFile.probe(p) for p in paths]
        a = self._videos[0]
        for b in self._videos[1:]:
            same_fps = (a.fps is None) == (b.fps is None) and (a.fps is None or abs(a.fps - b.fps) <= 1e-3 * a.fps)
            if (b.width, b.height) != (a.width, a.height) or not same_fps:
                raise InputError(f"chapters differ: {a.path.name} is {a.width}×{a.height} at {_fps_text(a.fps)}, "
                                 f"{b.path.name} is {b.width}×{b.height} at {_fps_text(b.fps)}; "
                                 "a dive's files must share size and frame rate", path=b.path)
        self.fps = a.fps if a.fps is not None else float(fps or DEFAULT_FPS)
        self.fps_from_container = a.fps is not None
        counts = [v.frame_count for v in self._videos]
        self.frame_count = None if any(c is None for c in counts) else int(sum(counts))
        self.width, self.height = a.width, a.height
        self.start_time = a.creation_time
        self.timestamps_from = "container frame times" if self.fps_from_container else "index / fps"
        if any(v.times_in_decode_order for v in self._videos):
            self.timestamps_from = "index / fps (the container's frame times are in decode order)"
        # each file's first frame index in the dive (container counts; corrected as files are read)
        self._first_index = [0]
        for c in counts[:-1]:
            self._first_index.append(self._first_index[-1] + (c or 0))

    def _exif_times(self) -> list[float] | None:
        """Seconds since the first image from EXIF, when every image has an increasing time; else None."""
        times = []
        for p in self._paths:
            t = exif_time(p)
            if t is None or (times and t <= times[-1]):
                return None
            times.append(t)
        self.start_time = times[0]
        self.timestamps_from = "EXIF DateTimeOriginal + SubSecTimeOriginal"
        return [(t - times[0]).total_seconds() for t in times]

    @property
    def is_video(self) -> bool:
        """True for video files (one or several), False for images and bags."""
        return self.kind == "videos"

    @property
    def chapters(self) -> list[dict[str, Any]]:
        """Each video file's path, first frame index and frame count (container's), for run.json."""
        out = []
        for v, first in zip(self._videos, self._first_index):
            out.append({"file": str(v.path), "first_frame": int(first), "frames": v.frame_count,
                        "start_s": round(first / self.fps, 6),
                        "creation_time": v.creation_time.isoformat() if v.creation_time else None})
        return out

    @property
    def expected_frames(self) -> int | None:
        """How many frames iteration should yield (from frame_count, start, end, stride; an estimate)."""
        if self.frame_count is None:
            return None
        first = max(0 if self.start is None else math.ceil(self.start * self.fps - 1e-9), self.start_frame or 0)
        last = self.frame_count if self.end is None else min(self.frame_count, math.ceil(self.end * self.fps - 1e-9))
        if self.end_frame is not None:
            last = min(last, self.end_frame)
        n = max(0, last - first)
        return (n + self.stride - 1) // self.stride

    def __iter__(self) -> Iterator[Frame]:
        self.failed = []
        if self.kind == "videos":
            return self._iter_videos()
        return self._iter_items()

    def _selected(self, t: float, first_selected: list[int | None], index: int) -> bool:
        """Whether the frame at time t / index is in start/end/stride (first_selected is updated)."""
        if (self.start is not None and t < self.start) or (self.start_frame is not None and index < self.start_frame):
            return False
        if first_selected[0] is None:
            first_selected[0] = index
        return (index - first_selected[0]) % self.stride == 0

    def _past_end(self, t: float, index: int) -> bool:
        return (self.end is not None and t >= self.end) or (self.end_frame is not None and index >= self.end_frame)

    # -- images and bags: one item per frame, decoded only when selected -------------------
    def _items(self) -> Iterator[tuple[int, float, Callable[[], np.ndarray | None]]]:
        if self._bag is not None:
            yield from self._bag.items()
            return
        for index, path in enumerate(self._paths):
            t = self._times[index] if self._times is not None else index / self.fps

            def load(path: Path = path) -> np.ndarray | None:
                try:
                    return read_image(path)
                except InputError:
                    return None
            yield index, t, load

    def _iter_items(self) -> Iterator[Frame]:
        first: list[int | None] = [None]
        first_size: tuple[int, tuple[int, int]] | None = None
        for index, t, load in self._items():
            if self._past_end(t, index):
                break
            if not self._selected(t, first, index):
                continue
            img = load()
            if img is None:
                self.failed.append(index)
                continue
            if first_size is None:
                first_size = (index, img.shape[1::-1])
            elif img.shape[1::-1] != first_size[1]:
                # one camera model describes every frame: a mixed folder would be posed with the wrong one
                what = self._paths[first_size[0]].name if self._paths is not None else f"frame {first_size[0]}"
                raise InputError(f"image is {img.shape[1]}×{img.shape[0]} px but {what} is "
                                 f"{first_size[1][0]}×{first_size[1][1]} px; every frame must have the same size",
                                 path=self._paths[index] if self._paths is not None else self._bag.path)
            yield Frame(index, t, img)

    # -- videos ----------------------------------------------------------------------------
    def _iter_videos(self) -> Iterator[Frame]:
        first: list[int | None] = [None]
        for k, v in enumerate(self._videos):
            base = self._first_index[k]
            n, finished = yield from self._iter_video(v, base, first)
            if k + 1 < len(self._videos) and v.frame_count is None:
                self._first_index[k + 1] = base + n   # the file's real length, now known
            if finished:
                return

    def _iter_video(self, v: VideoFile, base: int, first: list[int | None]) -> Iterator[Frame]:
        """Frames of one file whose first frame is ``base`` in the dive.

        Returns (frames the file held, whether the selection ended inside it)."""
        fps_known = v.fps is not None
        first_wanted = max(0 if self.start is None else int(self.start * self.fps), self.start_frame or 0) - base
        if v.frame_count is not None and first_wanted >= v.frame_count:
            return v.frame_count, False   # the whole file is before the selection
        t0 = base / self.fps
        cap = _open_video(v.path, self.decoder)
        try:
            index = -1  # index (in this file) of the last frame grabbed or lost
            resync = False  # after a seek, the first frame time tells where we landed
            # seeking lands by frame time, so a file whose times are in decode order is decoded forward
            if first_wanted > SEEK_MIN_FRAMES and not v.times_in_decode_order:
                index = self._seek(cap, v.path, first_wanted - SEEK_MARGIN_FRAMES) - 1
                resync = index >= 0
            last_msec = -math.inf
            use_container_time = not v.times_in_decode_order
            failures = 0
            first_size: tuple[int, tuple[int, int]] | None = None
            pending: list[int] = []  # indices of failed grabs not yet known to be before a good frame
            while True:
                if not cap.grab():
                    failures += 1
                    index += 1
                    pending.append(index)
                    at_end = v.frame_count is not None and index >= v.frame_count
                    limit = MAX_CONSECUTIVE_FAILURES if v.frame_count is not None else UNKNOWN_COUNT_FAILURES
                    if at_end or failures >= limit:
                        break
                    continue
                index += 1
                msec = cap.get(cv2.CAP_PROP_POS_MSEC)
                container_ok = use_container_time and math.isfinite(msec) and msec >= 0 and msec > last_msec
                if index > 0 and not container_ok:
                    use_container_time = False  # e.g. a backend that reports 0 for every frame
                t = msec / 1000.0 if (container_ok and use_container_time) else index / self.fps
                if resync and container_ok and fps_known:
                    index = int(round(t * self.fps))
                elif failures and container_ok and fps_known:
                    # a failed grab may have swallowed several frames: trust the frame time
                    index = max(index, int(round(t * self.fps)))
                    pending.extend(range(pending[-1] + 1 if pending else index, index))
                resync = False
                if abs(t - index / self.fps) <= CONTAINER_TIME_SNAP_S:
                    t = index / self.fps  # container times are rounded (float ms; whole ms in MKV/AVI)
                if pending:
                    self._record_failed([base + i for i in pending], base + index)
                    pending = []
                failures = 0
                last_msec = msec if container_ok else last_msec
                g, tg = base + index, t0 + t
                if self._past_end(tg, g):
                    return index, True
                if not self._selected(tg, first, g):
                    continue
                ok, img = cap.retrieve()
                if not ok or img is None:
                    self.failed.append(g)
                    continue
                if first_size is None:
                    first_size = (g, img.shape[1::-1])
                elif img.shape[1::-1] != first_size[1]:
                    raise InputError(f"frame {g} is {img.shape[1]}×{img.shape[0]} px but frame {first_size[0]} "
                                     f"is {first_size[1][0]}×{first_size[1][1]} px; every frame must have the "
                                     "same size", path=v.path)
                yield Frame(g, tg, img if hasattr(img, "gray_at") else _to_bgr8(img))
            # the stream ended: lost grabs count as failed frames only up to the container's count
            n = v.frame_count if v.frame_count is not None else index - len(pending) + 1
            if v.frame_count is not None:
                self._record_failed([base + i for i in range(index - len(pending) + 1, v.frame_count)],
                                    base + v.frame_count)
            return n, False
        finally:
            cap.release()

    def _record_failed(self, indices: list[int], before: int) -> None:
        """Add the lost frame indices (< before) that fall inside start/end to ``.failed``."""
        for i in indices:
            if i >= before:
                continue
            t = i / self.fps
            if ((self.start is None or t >= self.start) and (self.end is None or t < self.end)
                    and (self.start_frame is None or i >= self.start_frame)
                    and (self.end_frame is None or i < self.end_frame)):
                self.failed.append(i)

    def _seek(self, cap: "cv2.VideoCapture", path: Path, frame: int) -> int:
        """Seek to about ``frame``; returns the index of the next frame grab() will give."""
        frame = max(0, frame)
        if cap.set(cv2.CAP_PROP_POS_FRAMES, frame):
            pos = cap.get(cv2.CAP_PROP_POS_FRAMES)
            if math.isfinite(pos) and 0 <= pos <= frame + 1:
                return int(pos)
        # seeking not supported: reopen and decode forward from the start
        cap.open(str(path))
        return 0

    def __repr__(self) -> str:
        return (f"FrameReader({self.source!r}, {self.kind}, fps={self.fps:g}, frame_count={self.frame_count}, "
                f"start={self.start}, end={self.end}, start_frame={self.start_frame}, "
                f"end_frame={self.end_frame}, stride={self.stride})")


def _fps_text(fps: float | None) -> str:
    return f"{fps:g} fps" if fps is not None else "an unknown frame rate"


def mp4_creation_time(path: str | Path) -> datetime | None:
    """The movie header's creation time of an MP4/MOV file (UTC), or None when absent or unset.

    ISO/IEC 14496-12 §8.2.2: the 'mvhd' box inside 'moov' holds creation_time as seconds
    since 1904-01-01 00:00 UTC (32 bits in version 0, 64 in version 1). Cameras write moov
    at the start or the end of the file; only box headers are read, never the media.
    """
    try:
        with open(path, "rb") as f:
            moov = _find_box(f, 0, os.fstat(f.fileno()).st_size, b"moov")
            mvhd = _find_box(f, *moov, b"mvhd") if moov else None
            if mvhd is None:
                return None
            f.seek(mvhd[0])
            head = f.read(12)
    except OSError:
        return None
    if len(head) < 12:
        return None
    secs = int.from_bytes(head[4:12] if head[0] == 1 else head[4:8], "big")
    if secs == 0:
        return None
    try:
        return datetime(1904, 1, 1, tzinfo=timezone.utc) + timedelta(seconds=secs)
    except OverflowError:
        return None


def _find_box(f: Any, start: int, end: int, name: bytes) -> tuple[int, int] | None:
    """(payload start, box end) of the first box called ``name`` between ``start`` and ``end``."""
    pos = start
    while pos + 8 <= end:
        f.seek(pos)
        h = f.read(8)
        if len(h) < 8:
            return None
        size, hlen = int.from_bytes(h[:4], "big"), 8
        if size == 1:
            ext = f.read(8)
            if len(ext) < 8:
                return None
            size, hlen = int.from_bytes(ext, "big"), 16
        elif size == 0:
            size = end - pos   # the box runs to the end of its parent
        if size < hlen:
            return None
        if h[4:8] == name:
            return pos + hlen, min(pos + size, end)
        pos += size
    return None


def exif_time(path: str | Path) -> datetime | None:
    """EXIF DateTimeOriginal + SubSecTimeOriginal of an image (naive local time), or None.

    Pillow reads only the header; formats without EXIF (PNG from most tools) give None.
    """
    try:
        from PIL import Image
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769)       # the Exif IFD
            text, subsec = sub.get(36867), sub.get(37521)   # DateTimeOriginal, SubSecTimeOriginal
    except Exception:   # not an image Pillow knows, or a broken EXIF block: no time
        return None
    if not isinstance(text, str):
        return None
    try:
        t = datetime.strptime(text.strip().rstrip("\x00"), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    digits = "".join(ch for ch in str(subsec or "") if ch.isdigit())
    return t + timedelta(seconds=float("0." + digits)) if digits else t


class VideoWriter:
    """Write BGR uint8 frames to a video (mp4 with the ``mp4v`` codec by default), atomically.

    Frames go to a temporary file in the same folder, renamed to ``path`` by ``close()``;
    leaving a ``with`` block by an exception deletes the temporary file instead.
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], fourcc: str = "mp4v",
                 is_color: bool = True):
        self.path = Path(path)
        if not (fps > 0 and math.isfinite(fps)):
            raise ConfigError(f"expected a positive frame rate, got {fps!r}", field="fps")
        self.size = (int(size[0]), int(size[1]))
        if self.size[0] <= 0 or self.size[1] <= 0:
            raise ConfigError(f"expected (width, height) > 0, got {size!r}", field="size")
        self.is_color = bool(is_color)
        self.frames_written = 0
        folder = self.path.parent
        folder.mkdir(parents=True, exist_ok=True)
        suffix = self.path.suffix or ".mp4"
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=f".tmp{suffix}", dir=folder)
        os.close(fd)
        self._tmp = Path(tmp)
        self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps),
                                       self.size, self.is_color)
        if not self._writer.isOpened():
            self._tmp.unlink(missing_ok=True)
            raise InputError(f"cannot write a '{fourcc}' video here (codec or container unsupported)",
                             path=self.path)
        self._closed = False

    def write(self, image: np.ndarray) -> None:
        """Append one frame ([H,W,3] BGR or [H,W] grey uint8, of the writer's size)."""
        if self._closed:
            raise ValueError("VideoWriter is closed")
        img = np.asarray(image)
        if img.shape[1::-1] != self.size:
            raise ValueError(f"frame is {img.shape[1]}×{img.shape[0]}, the video is {self.size[0]}×{self.size[1]}")
        img = _to_bgr8(img) if self.is_color else (img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
        self._writer.write(np.ascontiguousarray(img))
        self.frames_written += 1

    def close(self) -> Path:
        """Finish the file and move it into place; returns the final path."""
        if not self._closed:
            self._writer.release()
            self._closed = True
            with open(self._tmp, "rb+") as f:
                os.fsync(f.fileno())
            publish(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Discard the video: the temporary file is deleted and ``path`` is left as it was."""
        if not self._closed:
            self._writer.release()
            self._closed = True
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def __del__(self) -> None:  # an unclosed writer never leaves a half file under the final name
        try:
            if not getattr(self, "_closed", True):
                self.abort()
        except Exception:
            pass
