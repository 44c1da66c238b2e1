"""colmap/images/: the keyframes of a run, undistorted to the PINHOLE camera of colmap/cameras.txt.

Both trackers export a COLMAP text model whose images.txt names ``frame_%06d.png``; COLMAP,
OpenMVS or ``vbm map`` can densify that export as it is only if the images are there, warped to
the camera the model says. ``keyframe_image_writer`` takes a second pass over the input (a file
or a re-iterable list), so no image is held in memory while tracking; ``KeyframeImageStage``
undistorts and writes each keyframe while tracking, in a thread, from the frame already decoded
(at 1920×1080 the second pass's decoding cost ~6.5 ms per frame of the dive, the images of its
keyframes ~9 ms per frame more), and only the keyframes it never saw (an initialisation's first
view, an earlier frame) are decoded again.
"""
from __future__ import annotations

import os
import shutil
import struct
import tempfile
import threading
import time
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np

try:   # ISA-L's deflate for the PNGs (``encode_png``); without it OpenCV writes them
    from isal import isal_zlib as _isal_zlib
except ImportError:  # pragma: no cover
    _isal_zlib = None

KeyframeImageWriter = Callable[[Path, np.ndarray], list[str]]


def keyframe_image_writer(frames: Callable[[], Iterable[tuple[int, np.ndarray]]], cam: Any,
                          stop: threading.Event | None = None) -> KeyframeImageWriter:
    """A writer ``(folder, keyframe indices) -> file names`` for ``RunData.colmap_images``.

    ``frames()`` yields (frame index, image) from the start of the input each time it is called;
    ``cam`` is the central lens model at the input's size whose ``fx fy cx cy`` colmap/cameras.txt
    writes and whose ``distort`` maps normalised rays to the lens's (distorted) pixels. Once
    ``stop`` is set the pass ends at the next frame (what it wrote is returned).
    """
    def write(folder: Path, kf_frames: np.ndarray) -> list[str]:
        wanted = set(int(f) for f in np.asarray(kf_frames).tolist())
        src = _undistortion_map(cam)
        folder.mkdir(parents=True, exist_ok=True)
        names = []
        for index, image in frames():
            if stop is not None and stop.is_set():
                break
            if int(index) not in wanted:
                continue
            names.append(_write_undistorted(folder, int(index), image, src))
            wanted.discard(int(index))
            if not wanted:
                break
        _forget_map()
        return names

    return write


def image_name(index: int) -> str:
    """The file name images.txt gives frame ``index``."""
    return f"frame_{int(index):06d}.png"


_MAP_ROWS = 64                     # rows of the map computed at a time (temporaries of ~4 MB at 4K)
_IDENTITY_PX = 1.0 / 128           # a map this close to every pixel itself is the identity (see _undistortion_map)
# PNG: lossless whatever the settings; zlib's run-length strategy on the "up" filter (each row minus
# the one above) was the fastest of OpenCV's choices on every clip tried, and mostly smaller than its
# default (run-length on "sub"); undistorted keyframes: AQUALOC 968×608 16.7 -> 15.2 ms, 0.53 -> 0.45 MB;
# 1920×1080 survey 60 -> 45 ms, 1.85 -> 1.32 MB; sample_data 640×480 10.7 -> 9.8 ms, 0.46 -> 0.42 MB;
# Sparus 384×288 4.35 -> 4.19 ms but 0.155 -> 0.170 MB (level 1 on "up": smaller, 5-15 % slower;
# no compression: 4x faster, 3-4x larger)
_PNG_PARAMS = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
_map_lock = threading.Lock()
_last_map: tuple[Any, np.ndarray | None] | None = None   # (camera key, map): the stage and the decode pass share it


def _camera_key(cam: Any) -> Any:
    """What fixes ``cam``'s pixel mapping (size and kernel parameters), or None when it cannot be told."""
    params = getattr(cam, "kernel_params", None)
    if params is None:
        return None
    code, p = params()
    return type(cam).__qualname__, int(cam.width), int(cam.height), int(code), np.asarray(p, float).tobytes()


def _undistortion_map(cam: Any) -> np.ndarray | None:
    """[H,W,2] float32: for each pixel of the PINHOLE camera, the lens's (distorted) pixel it samples;
    None when that is the pixel itself (an undistorted lens: the image is written as it is).

    Computed in blocks of rows (the same per-pixel values as all at once: 3840×2160 869 -> 284 ms
    CPU, without 130 MB temporaries) and kept for the next call with the same camera: a run's
    low-priority stage and its decode pass for the keyframes it missed use one map. Identity
    within ``_IDENTITY_PX``: OpenCV's bilinear remap rounds its coordinates to 1/32 px
    (INTER_TAB_SIZE), so such a map returns every pixel unchanged (1920×1080: 17 ms per keyframe saved).
    """
    global _last_map
    key = _camera_key(cam)
    with _map_lock:
        if key is not None and _last_map is not None and _last_map[0] == key:
            return _last_map[1]
        out = np.empty((cam.height, cam.width, 2), np.float32)
        identity = True
        xu = (np.arange(cam.width, dtype=float) - cam.cx) / cam.fx
        for y0 in range(0, cam.height, _MAP_ROWS):
            yv = (np.arange(y0, min(cam.height, y0 + _MAP_ROWS), dtype=float) - cam.cy) / cam.fy
            xn = np.empty((len(yv), cam.width, 2))
            xn[..., 0] = xu
            xn[..., 1] = yv[:, None]
            # pinhole pixel -> normalised ray -> the lens's (distorted) pixel, sampled by remap
            block = np.asarray(cam.distort(xn.reshape(-1, 2)), np.float32).reshape(len(yv), cam.width, 2)
            out[y0:y0 + len(yv)] = block
            if identity:   # every pixel samples itself (NaN: not)
                identity = bool(np.all(np.abs(block[..., 0] - np.arange(cam.width)) < _IDENTITY_PX)
                                and np.all(np.abs(block[..., 1] - np.arange(y0, y0 + len(yv))[:, None]) < _IDENTITY_PX))
        out.flags.writeable = False
        result = None if identity else out
        if key is not None:
            _last_map = (key, result)
        return result


def _forget_map() -> None:
    """Drop the kept map (the end of a run's image writing: 66 MB at 3840×2160)."""
    global _last_map
    with _map_lock:
        _last_map = None


def _write_undistorted(folder: Path, index: int, image: Any, src: np.ndarray | None) -> str:
    """Frame ``index`` remapped by ``src`` (``_undistortion_map``; None: as it is) into ``folder`` as PNG."""
    img = np.asarray(image)
    if src is not None:
        # the two-channel map as it is: its x / y planes as two maps are strided views that OpenCV
        # copies on every call (same pixels; 1920×1080 23 -> 17 ms)
        img = cv2.remap(img, src, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    name = image_name(index)
    data = encode_png(img)
    if data is not None:
        try:
            (folder / name).write_bytes(data)
        except OSError as e:
            raise OSError(f"cannot write {folder / name}: {e.strerror or e}") from e
    elif not cv2.imwrite(str(folder / name), img, _PNG_PARAMS):
        raise OSError(f"cannot write {folder / name}")
    return name


def encode_png(img: np.ndarray) -> bytes | None:
    """An 8-bit grey or BGR image as PNG bytes (RGB, the "up" filter on every row, deflated by ISA-L),
    or None when ISA-L (the ``isal`` package) is missing or the image is of another kind (then
    ``cv2.imwrite`` writes it, as before).

    Lossless like OpenCV's (the same pixels read back), ~2.3x less CPU: zlib's deflate was most of
    a keyframe image's cost (1920×1080: 59 ms of which ~45 deflating, even with its fastest,
    run-length strategy) where ISA-L's level 1 deflate, made for speed (SIMD hashing and
    Huffman coding), takes ~20 ms for a file of the same size (1.39 vs 1.40 MB). The filter
    (each row minus the one above, the channels reordered to RGB) is one vectorised pass
    (``_png_up_filter``); CRCs by zlib's ``crc32``.
    """
    if _isal_zlib is None or img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        return None
    h, w = img.shape[:2]
    if h == 0 or w == 0:
        return None
    raw = _png_up_filter(np.ascontiguousarray(img).reshape(h, -1), 1 if img.ndim == 2 else 3)
    idat = _isal_zlib.compress(memoryview(raw.reshape(-1)), 1)
    header = struct.pack(">IIBBBBB", w, h, 8, 0 if img.ndim == 2 else 2, 0, 0, 0)
    return b"".join([b"\x89PNG\r\n\x1a\n", _png_chunk(b"IHDR", header), _png_chunk(b"IDAT", idat),
                     _png_chunk(b"IEND", b"")])


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    """A PNG chunk: length, tag, data, CRC-32 of tag and data."""
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)) & 0xFFFFFFFF)


def _png_up_filter(rows: np.ndarray, channels: int) -> np.ndarray:
    """[H, 1 + W·C] uint8: each row's filter-type byte (2, "up") and its bytes minus the row above's
    (modulo 256; the first row as it is), the channels of a BGR row reversed (PNG stores RGB).

    OpenCV's BGR→RGB copy and one numpy subtraction of the rows (uint8 wraps modulo 256): the
    same bytes as a compiled per-pixel loop at ~1/5 of its CPU (3840×2160 ~43 → ~9 ms, 1920×1080
    6.9 → 1.5 ms; both release the GIL)."""
    h, n = rows.shape
    out = np.empty((h, n + 1), np.uint8)
    out[:, 0] = 2
    if h == 0 or n == 0:
        return out
    src = cv2.cvtColor(np.ascontiguousarray(rows).reshape(h, n // 3, 3), cv2.COLOR_BGR2RGB).reshape(h, n) \
        if channels == 3 else rows
    out[0, 1:] = src[0]
    np.subtract(src[1:], src[:-1], out=out[1:, 1:])
    return out


def _lower_priority() -> None:
    """The calling thread at a low CPU priority (nice 10; Linux: nice is per thread): it takes
    ~10 % of a core the tracking threads want, and catches up after the last frame; what it has
    not started by then is written by the caller (``writer``), so a loaded machine never starves it
    (at nice 19 under load 16 the 4K survey took 729 s end to end after a 100 s frame loop)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):   # not Linux, or not permitted: normal priority
        pass


class KeyframeImageStage:
    """Keyframe images undistorted and written while tracking (one background thread).

    ``add(index, image)`` at each new keyframe queues it: OpenCV's remap and PNG encoder release
    the GIL, so the writing runs beside tracking, at a low priority (on AQUALOC at normal
    priority it added 10.6 ms per frame to the tracking loop's CPU: 13 keyframes in 80 frames). The files go to a hidden folder inside
    ``parent`` (the run folder, so moving them into place is a rename); ``writer(fallback)`` is
    the ``RunData.colmap_images`` writer that moves in the keyframes the map kept and writes the
    others it names with ``fallback`` (a second decode pass up to the last of them). ``close()``
    removes whatever is left (culled keyframes, an interrupted run).
    """

    def __init__(self, parent: Path, cam: Any, max_queue: int = 8, defer_bytes: int = 0):
        parent.mkdir(parents=True, exist_ok=True)
        # defer_bytes: ``add`` keeps frames up to this many bytes for ``catch_up`` to write: when an
        # offline refinement follows, whose BA leaves a core idle, the writing waits for it instead
        # of taking CPU from the frame loop (AQUALOC 968x608: 3.4 ms/frame of the loop). A frame
        # over the budget is written in the loop as without deferral, never left to a decode pass
        # (a long dive would otherwise decode its whole video once more for its keyframes).
        self.defer_bytes = int(defer_bytes)
        self._kept_bytes = 0
        self.folder = Path(tempfile.mkdtemp(prefix=".vbm-keyframe-images-", dir=parent))
        self.cam = cam
        self.max_queue = int(max_queue)
        self.cpu_s = 0.0   # the thread's CPU time
        self._src: np.ndarray | None = None
        self._have_src = False                       # _src computed (None is the identity)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="vbm-keyframe-images", initializer=_lower_priority)
        self._jobs: dict[int, Future] = {}
        self._images: dict[int, np.ndarray] = {}   # queued frames, until written
        self._catch_up: Future | None = None        # see catch_up
        self._catch_pool: ThreadPoolExecutor | None = None
        self.stopping = threading.Event()           # set by close(): catch_up's decode pass ends (``stop``)

    def add(self, index: int, image: Any) -> None:
        """Keep keyframe ``index``'s frame for ``catch_up`` while ``defer_bytes`` allow, else queue it
        for the low-priority thread, unless ``max_queue`` frames already wait (the decode pass then writes it)."""
        if int(index) in self._jobs or int(index) in self._images:
            return
        img = np.asarray(image)
        if self._kept_bytes + img.nbytes <= self.defer_bytes:
            self._images[int(index)] = img
            self._kept_bytes += img.nbytes
            return
        if sum(not j.done() for j in self._jobs.values()) >= self.max_queue:
            return
        self._images[int(index)] = img

        def job(index: int = int(index)) -> str:
            return self._write(index, self._images.pop(index))
        self._jobs[int(index)] = self._pool.submit(job)

    def _write(self, index: int, image: np.ndarray) -> str:
        t0 = time.thread_time()
        if not self._have_src:
            self._src, self._have_src = _undistortion_map(self.cam), True
        name = _write_undistorted(self.folder, index, image, self._src)
        self.cpu_s += time.thread_time() - t0
        return name

    def catch_up(self, fallback: KeyframeImageWriter, kf_frames: np.ndarray) -> None:
        """Write the keyframes ``kf_frames`` the stage has not written yet: the frames it kept
        (a deferring stage) are queued for its low-priority thread; the ones it never saw are
        written by ``fallback`` (a decode pass, made with ``stop=self.stopping`` so that closing the
        stage early, e.g. on Ctrl-C during the refinement, ends it instead of waiting for it), in a
        thread at the caller's priority.

        Called once the keyframes are final and before the offline refinement. The refinement
        re-matches frames on every core, then runs its global BA on one (in the local-BA child,
        so this process's GIL stays free: ``BAWorker.solve``); at a low priority the images take
        the core the BA leaves idle rather than CPU from the re-matching (1080p survey: the 15
        catch-up images were all written during the re-matching at normal priority, none beside the
        BA). What the thread has not started when ``writer`` runs is written there, at the caller's
        priority, as for the frames queued while tracking (a loaded machine never starves them).
        """
        wanted = np.unique(np.asarray(kf_frames, np.int64)).tolist()
        missing = []
        for index in wanted:
            j = self._jobs.get(index)
            if j is None and index not in self._images:
                missing.append(index)
            elif j is None:   # kept by a deferring stage: queued now (a frame queued while tracking stays queued)
                def job(index: int = int(index)) -> str:
                    return self._write(index, self._images.pop(index))
                self._jobs[index] = self._pool.submit(job)
        if not missing:
            return

        def decode_pass() -> set[int]:
            fallback(self.folder, np.array(missing, np.int64))
            return {i for i in missing if (self.folder / image_name(i)).is_file()}
        self._catch_pool = ThreadPoolExecutor(1, thread_name_prefix="vbm-keyframe-images-catch-up")
        self._catch_up = self._catch_pool.submit(decode_pass)

    def flush(self) -> None:
        """Queue every frame a deferring stage keeps on its low-priority thread, so that they leave
        memory as they are written: for a long pass that follows tracking and needs the memory more
        than the frames wait for an idle core (the stills mode: up to ``defer_bytes``, 256 MB, would
        otherwise stay in memory through it). ``catch_up`` and ``writer`` find them written."""
        for index in list(self._images):
            if index not in self._jobs:
                def job(index: int = int(index)) -> str:
                    return self._write(index, self._images.pop(index))
                self._jobs[index] = self._pool.submit(job)

    def writer(self, fallback: KeyframeImageWriter) -> KeyframeImageWriter:
        def write(folder: Path, kf_frames: np.ndarray) -> list[str]:
            folder.mkdir(parents=True, exist_ok=True)
            names, missing = [], []
            caught = self._catch_up.result() if self._catch_up is not None else set()
            # one image per frame: a frame can be a keyframe of two maps (a map restarted from it)
            for index in np.unique(np.asarray(kf_frames, np.int64)).tolist():
                if index in caught:
                    name = image_name(index)
                    os.replace(self.folder / name, folder / name)
                    names.append(name)
                    continue
                job = self._jobs.get(index)
                if job is None and index not in self._images:
                    missing.append(index)
                    continue
                # kept by a deferring stage (no catch_up) or not started yet: written here, at the
                # caller's priority (a low-priority thread on a loaded machine would be starved);
                # started: its result (or error) is awaited
                name = self._write(index, self._images.pop(index)) if job is None or job.cancel() else job.result()
                os.replace(self.folder / name, folder / name)
                names.append(name)
            if missing:
                names += fallback(folder, np.array(missing, np.int64))
            return names
        return write

    def __enter__(self) -> "KeyframeImageStage":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.stopping.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self._catch_pool is not None:
            self._catch_pool.shutdown(wait=True)
        _forget_map()
        shutil.rmtree(self.folder, ignore_errors=True)
