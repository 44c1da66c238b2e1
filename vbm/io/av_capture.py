"""Video decoding through PyAV (FFmpeg) straight to a reduced-size grey image.

For an input larger than the processing size, OpenCV's capture converts every frame to
full-size BGR (swscale) before the tracker makes it grey and scales it down: at 3840×2160 the
colour conversion, ``cvtColor`` and the resize cost more CPU than decoding itself (bench:
71 ms vs 23 ms per frame). Here the decoder runs with FFmpeg's own threads and each frame is
converted once, by swscale, from its Y plane to grey at the processing size (area filter);
the full-size BGR image is made only when asked for (map colours, at keyframes).

``AvCapture`` offers the part of ``cv2.VideoCapture`` that ``vbm.io.video.FrameReader`` uses
(grab / retrieve / get / set / release), so the frame selection, timestamps, failed-frame
accounting and chapters stay in one place; ``retrieve`` gives a ``DecodedFrame``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

try:   # optional: without PyAV the reader uses OpenCV's capture
    import av
    from av.video.reformatter import ColorRange, Interpolation, VideoReformatter
except ImportError:   # pragma: no cover - depends on the environment
    av = None


# 8-bit formats whose first plane is the luma at full size (the grey image, no conversion needed)
_PLANAR_Y8 = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21"})
# limited-range luma (16-235) to full range (0-255), rounded as swscale does
_LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * 255 / 219), 0, 255).astype(np.uint8)


def available() -> bool:
    """Whether PyAV is installed."""
    return av is not None


# A reordering codec holds at most this many frames back (H.264 / HEVC decoded picture buffer)
MAX_REORDER_FRAMES = 16
# Packets looked at before deciding that a reordering stream's times are its decode order
_STAMP_PROBE_PACKETS = 32


def times_in_decode_order(path: str | Path) -> bool:
    """Whether the container stamps the frames of a reordering (B-frame) stream in decode order.

    Some muxers (a raw H.264 / HEVC stream remuxed without its reorder information) write
    pts = dts in decode order. Decoders still output the frames in presentation order, so
    their container times come out permuted: AQUALOC's clip gives 0, 100, 150, 50, 250 ms for
    its first frames, a 20 fps video whose images are in order. Such times cannot time the
    frames. The cheap tests first: a stream that does not reorder, or whose packets carry
    pts != dts, is stamped properly; otherwise the first frames are decoded and their times
    must increase. False when PyAV is missing or cannot read the file (OpenCV's times are used).
    """
    if av is None:
        return False
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if not stream.codec_context.has_b_frames:
                return False
            for i, packet in enumerate(container.demux(stream)):
                if packet.pts is not None and packet.dts is not None and packet.pts != packet.dts:
                    return False
                if i >= _STAMP_PROBE_PACKETS:
                    break
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            last = None
            for i, frame in enumerate(container.decode(stream)):
                if frame.pts is not None:
                    if last is not None and frame.pts <= last:
                        return True
                    last = frame.pts
                if i >= 2 * MAX_REORDER_FRAMES:
                    break
    except (av.error.FFmpegError, IndexError, OSError):
        return False
    return False


class DecodedFrame:
    """A decoded video frame, converted on demand: ``gray_at(size)`` (swscale) or as BGR (``bgr``).

    Behaves as the BGR uint8 image for what the tracker does with a frame (``shape``, ``ndim``,
    indexing, ``np.asarray``); the conversion is made once, on first use.
    """

    __slots__ = ("_frame", "_bgr", "shape")

    def __init__(self, frame: Any):
        self._frame = frame
        self._bgr: np.ndarray | None = None
        self.shape = (int(frame.height), int(frame.width), 3)

    ndim = 3
    dtype = np.dtype(np.uint8)

    def gray_at(self, size: tuple[int, int]) -> np.ndarray:
        """The frame's luma as 8-bit grey at ``size`` (w, h), area-averaged when smaller (full range).

        8-bit frames scaled by a power of two take their Y plane as it is: OpenCV's area resize
        of it is a block mean, and limited-range luma is stretched to full range by a table
        (within 1 grey level of swscale's result, at half its cost: 1.3 vs 2.9 ms at 1920 -> 960 px).
        """
        w, h = int(size[0]), int(size[1])
        fr = self._frame
        W, H = int(fr.width), int(fr.height)
        k = W // w
        if fr.format.name in _PLANAR_Y8 and (w * k, h * k) == (W, H) and k & (k - 1) == 0 and k >= 2:
            p = fr.planes[0]
            g = np.frombuffer(p, np.uint8).reshape(p.height, p.line_size)[:, :p.width]
            while g.shape[1] > w:   # halvings: OpenCV's 2x area resize is its vectorised block mean
                g = cv2.resize(g, (g.shape[1] // 2, g.shape[0] // 2), interpolation=cv2.INTER_AREA)
            # full-range sources (JPEG range, the yuvj formats) as they are; others are limited (16-235)
            full = fr.format.name.startswith("yuvj") or int(fr.color_range) == 2
            return g if full else cv2.LUT(g, _LIMITED_TO_FULL)
        # one swscale thread: the decode-ahead thread's CPU is the conversion's (1.8 ms at 1920 -> 960 px)
        g = VideoReformatter().reformat(self._frame, width=w, height=h, format="gray", interpolation=Interpolation.AREA,
                                        dst_color_range=ColorRange.JPEG, threads=1)
        return g.to_ndarray()

    @property
    def bgr(self) -> np.ndarray:
        """The full-size BGR uint8 image (made on first use; 10-bit sources are cut to 8 bit)."""
        if self._bgr is None:
            self._bgr = self._frame.to_ndarray(format="bgr24")
        return self._bgr

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        return self.bgr if dtype is None else self.bgr.astype(dtype)

    def __getitem__(self, key: Any) -> Any:
        return self.bgr[key]


class AvCapture:
    """The subset of ``cv2.VideoCapture`` that FrameReader uses, decoding with PyAV.

    POS_MSEC is the frame's presentation time from the stream's start, as OpenCV's FFmpeg
    backend reports it; a packet that fails to decode makes ``grab`` return False (a failed
    frame), as a failed grab does in OpenCV.
    """

    def __init__(self, path: str | Path):
        self.path = str(path)
        self._open()

    def _open(self) -> None:
        self._container = av.open(self.path)
        self._stream = self._container.streams.video[0]
        self._stream.thread_type = "AUTO"   # FFmpeg's frame and slice threads (decoding is deterministic)
        self._tb = float(self._stream.time_base) if self._stream.time_base else 0.0
        st = self._stream.start_time
        self._start = int(st) if st is not None else 0
        self._frames = self._decode()
        self._frame: Any = None
        self._pos = 0

    def isOpened(self) -> bool:   # noqa: N802  (cv2's name)
        return self._container is not None

    def _decode(self) -> Iterator[Any]:
        """Frames in order; None for a packet that failed to decode (a lost frame)."""
        for packet in self._container.demux(self._stream):
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                yield None
                continue
            yield from frames
        try:   # the decoder's delayed frames
            yield from self._stream.decode(None)
        except av.error.FFmpegError:
            return

    def grab(self) -> bool:
        fr = next(self._frames, False)
        if fr is False:
            self._frame = None
            return False
        self._frame = fr
        if fr is None:
            return False
        self._pos += 1
        return True

    def retrieve(self) -> tuple[bool, DecodedFrame | None]:
        if self._frame is None:
            return False, None
        return True, DecodedFrame(self._frame)

    def get(self, prop: int) -> float:
        s = self._stream
        if prop == cv2.CAP_PROP_POS_MSEC:
            fr = self._frame
            pts = None if fr is None else (fr.pts if fr.pts is not None else fr.dts)
            return math.nan if pts is None else (int(pts) - self._start) * self._tb * 1000.0
        if prop == cv2.CAP_PROP_POS_FRAMES:
            return float(self._pos)
        if prop == cv2.CAP_PROP_FPS:
            r = s.average_rate or s.guessed_rate
            return float(r) if r else math.nan
        if prop == cv2.CAP_PROP_FRAME_COUNT:
            return float(s.frames) if s.frames else math.nan
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(s.codec_context.width)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(s.codec_context.height)
        return math.nan

    def set(self, prop: int, value: float) -> bool:
        """Seek to about frame ``value`` (POS_FRAMES): the keyframe at or before it; the reader resyncs by time."""
        if prop != cv2.CAP_PROP_POS_FRAMES:
            return False
        fps = self.get(cv2.CAP_PROP_FPS)
        if not (math.isfinite(fps) and fps > 0 and self._tb > 0):
            return False
        target = self._start + int(float(value) / fps / self._tb)
        try:
            self._container.seek(target, stream=self._stream, backward=True, any_frame=False)
        except av.error.FFmpegError:
            return False
        self._frames = self._decode()
        self._frame = None
        self._pos = int(value)   # approximate: FrameReader re-derives the index from the first frame's time
        return True

    def open(self, path: str) -> bool:   # cv2's reopen (after a failed seek)
        self.release()
        self.path = str(path)
        self._open()
        return True

    def release(self) -> None:
        if getattr(self, "_container", None) is not None:
            self._container.close()
            self._container = None
