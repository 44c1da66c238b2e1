"""Frames from a video file, an image folder, a glob or a list of images; mp4 writing.

``FrameReader`` yields ``Frame(index, timestamp, image)``: ``index`` is the frame's position
in the whole source (not in the selection), ``timestamp`` is seconds from the start — the
container's frame time for videos when it has one, else ``index / fps`` — and ``image`` is
BGR uint8. Frames that fail to decode are skipped and their indices kept in ``.failed``.
"""
from __future__ import annotations

import glob as _glob
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import numpy as np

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
DEFAULT_FPS = 30.0  # image folders and globs have no frame times; index / fps, 30 unless told
# A failed grab before the container's frame count is a corrupt frame; this many in a row means
# the rest of the file is unreadable (truncated), so stop instead of grabbing to the end.
MAX_CONSECUTIVE_FAILURES = 250
# Seek instead of decoding forward when --start is this many frames in; land this many frames
# early and decode forward so the first frame is exact even when seeking is keyframe-coarse.
UNKNOWN_COUNT_FAILURES = 25  # without a frame count, this many failed grabs in a row end the stream
SEEK_MIN_FRAMES = 300
SEEK_MARGIN_FRAMES = 60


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


def _to_bgr8(img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:  # float images (EXR/HDR): clip to [0, 1]
            img = np.clip(np.nan_to_num(img.astype(np.float32)) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    return img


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


class FrameReader:
    """Iterate the frames of a video, an image folder, a glob or a list of image paths.

    ``start``/``end`` select ``start <= timestamp < end`` (seconds); ``start_frame``/``end_frame``
    select ``start_frame <= index < end_frame`` (both kinds may be combined); ``stride`` keeps
    every stride-th frame counted from the first selected one. ``fps`` gives image folders their
    frame rate (default 30) and videos whose container has none. Each iteration reads the
    source again from the start and resets ``.failed``.
    """

    def __init__(self, source: str | Path | Sequence[str | Path], start: float | None = None,
                 end: float | None = None, stride: int = 1, fps: float | None = None,
                 start_frame: int | None = None, end_frame: int | None = None):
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
        self._paths: list[Path] | None = None
        self._video: Path | None = None
        if isinstance(source, (list, tuple)):
            self.source = f"{len(source)} images"
            self._paths = [Path(p) for p in source]
            if not self._paths:
                raise InputError("empty list of images", path="frames")
            missing = [p for p in self._paths if not p.is_file()]
            if missing:
                raise InputError("image not found", path=missing[0])
        else:
            self.source = str(source)
            p = Path(source)
            if p.is_dir():
                self._paths = sorted((q for q in p.iterdir()
                                      if q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS),
                                     key=lambda q: natural_key(q.name))
                if not self._paths:
                    raise InputError(f"folder has no images ({', '.join(IMAGE_EXTENSIONS[:6])}, ...)", path=p)
            elif p.is_file():
                if p.suffix.lower() in IMAGE_EXTENSIONS:
                    self._paths = [p]
                else:
                    self._video = p
            elif _is_glob(str(source)):
                matches = [Path(m) for m in _glob.glob(str(source), recursive=True)]
                self._paths = sorted((m for m in matches if m.is_file() and m.suffix.lower() in IMAGE_EXTENSIONS),
                                     key=lambda q: natural_key(str(q)))
                if not self._paths:
                    raise InputError("pattern matches no images", path=source)
            else:
                raise InputError("not found (expected a video file, an image folder or a glob)", path=p)
        if self._video is not None:
            cap = self._open()
            container_fps = cap.get(cv2.CAP_PROP_FPS)
            count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            cap.release()
            good_fps = math.isfinite(container_fps) and 0 < container_fps < 10000
            self.fps = float(container_fps) if good_fps else float(fps or DEFAULT_FPS)
            self.fps_from_container = good_fps
            self.frame_count: int | None = int(count) if math.isfinite(count) and count > 0 else None
        else:
            self.fps = float(fps or DEFAULT_FPS)
            self.fps_from_container = False
            self.frame_count = len(self._paths)
            self.width = self.height = None  # known once a frame is read
            self._size_from: Path | None = None

    @property
    def is_video(self) -> bool:
        """True for a video file, False for images."""
        return self._video is not None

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

    def _open(self) -> "cv2.VideoCapture":
        cap = cv2.VideoCapture(str(self._video), cv2.CAP_ANY)
        if not cap.isOpened():
            cap.release()
            raise InputError("cannot open the video (unsupported, corrupt, or truncated before its index)",
                             path=self._video)
        return cap

    def __iter__(self) -> Iterator[Frame]:
        self.failed = []
        return self._iter_video() if self._video is not None else self._iter_images()

    def _selected(self, t: float, first_selected: list[int | None], index: int) -> bool:
        """Whether the frame at time t / index is in start/end/stride (first_selected is updated)."""
        if (self.start is not None and t < self.start) or (self.start_frame is not None and index < self.start_frame):
            return False
        if first_selected[0] is None:
            first_selected[0] = index
        return (index - first_selected[0]) % self.stride == 0

    def _iter_images(self) -> Iterator[Frame]:
        first: list[int | None] = [None]
        for index, path in enumerate(self._paths):
            t = index / self.fps
            if (self.end is not None and t >= self.end) or (self.end_frame is not None and index >= self.end_frame):
                break
            if not self._selected(t, first, index):
                continue
            try:
                img = read_image(path)
            except InputError:
                self.failed.append(index)
                continue
            if self.width is None:
                self.height, self.width = img.shape[:2]
                self._size_from = path
            elif img.shape[1::-1] != (self.width, self.height):
                # one camera model describes every frame: a mixed folder would be posed with the wrong one
                raise InputError(f"image is {img.shape[1]}×{img.shape[0]} px but {self._size_from.name} is "
                                 f"{self.width}×{self.height} px; every frame must have the same size", path=path)
            yield Frame(index, t, img)

    def _iter_video(self) -> Iterator[Frame]:
        cap = self._open()
        try:
            index = -1  # index of the last frame grabbed or lost
            resync = False  # after a seek, the first frame time tells where we landed
            first_wanted = max(0 if self.start is None else int(self.start * self.fps), self.start_frame or 0)
            if first_wanted > SEEK_MIN_FRAMES:
                index = self._seek(cap, first_wanted - SEEK_MARGIN_FRAMES) - 1
                resync = index >= 0
            first: list[int | None] = [None]
            last_msec = -math.inf
            use_container_time = True
            failures = 0
            first_size: tuple[int, tuple[int, int]] | None = None
            pending: list[int] = []  # indices of failed grabs not yet known to be before a good frame
            while True:
                if not cap.grab():
                    failures += 1
                    index += 1
                    pending.append(index)
                    at_end = self.frame_count is not None and index >= self.frame_count
                    limit = MAX_CONSECUTIVE_FAILURES if self.frame_count is not None else UNKNOWN_COUNT_FAILURES
                    if at_end or failures >= limit:
                        break
                    continue
                index += 1
                msec = cap.get(cv2.CAP_PROP_POS_MSEC)
                container_ok = use_container_time and math.isfinite(msec) and msec >= 0 and msec > last_msec
                if index > 0 and not container_ok:
                    use_container_time = False  # e.g. a backend that reports 0 for every frame
                t = msec / 1000.0 if (container_ok and use_container_time) else index / self.fps
                if resync and container_ok and self.fps_from_container:
                    index = int(round(t * self.fps))
                elif failures and container_ok and self.fps_from_container:
                    # a failed grab may have swallowed several frames: trust the frame time
                    index = max(index, int(round(t * self.fps)))
                    pending.extend(range(pending[-1] + 1 if pending else index, index))
                resync = False
                if abs(t - index / self.fps) < 1e-6:
                    t = index / self.fps  # container time in float ms carries rounding noise
                if pending:
                    self._record_failed(pending, index)
                    pending = []
                failures = 0
                last_msec = msec if container_ok else last_msec
                if (self.end is not None and t >= self.end) or (self.end_frame is not None and index >= self.end_frame):
                    return
                if not self._selected(t, first, index):
                    continue
                ok, img = cap.retrieve()
                if not ok or img is None:
                    self.failed.append(index)
                    continue
                if first_size is None:
                    first_size = (index, img.shape[1::-1])
                elif img.shape[1::-1] != first_size[1]:
                    raise InputError(f"frame {index} is {img.shape[1]}×{img.shape[0]} px but frame {first_size[0]} "
                                     f"is {first_size[1][0]}×{first_size[1][1]} px; every frame must have the "
                                     "same size", path=self._video)
                yield Frame(index, t, _to_bgr8(img))
            # the stream ended: lost grabs count as failed frames only up to the container's count
            if self.frame_count is not None:
                self._record_failed(list(range(index - len(pending) + 1, self.frame_count)), self.frame_count)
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

    def _seek(self, cap: "cv2.VideoCapture", frame: int) -> int:
        """Seek to about ``frame``; returns the index of the next frame grab() will give."""
        frame = max(0, frame)
        if cap.set(cv2.CAP_PROP_POS_FRAMES, frame):
            pos = cap.get(cv2.CAP_PROP_POS_FRAMES)
            if math.isfinite(pos) and 0 <= pos <= frame + 1:
                return int(pos)
        # seeking not supported: reopen and decode forward from the start
        cap.open(str(self._video))
        return 0

    def __repr__(self) -> str:
        kind = "video" if self.is_video else "images"
        return (f"FrameReader({self.source!r}, {kind}, fps={self.fps:g}, frame_count={self.frame_count}, "
                f"start={self.start}, end={self.end}, start_frame={self.start_frame}, "
                f"end_frame={self.end_frame}, stride={self.stride})")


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
