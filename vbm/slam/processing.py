"""Processing size: frames scaled once on decode, the camera and the pixel settings with them.

Tracking cost grows with the pixel count while the accuracy of a pose hardly does past
~1000 px of width (features are localised to a fraction of a pixel either way), so large
inputs are tracked at ``frontend.process_width`` (auto: ``auto_width`` for inputs wider than
``auto_min_ratio`` × it). The grey frame is scaled in the decode thread by area averaging
(``frontend.downscale``, or swscale's area filter when PyAV decodes: ``choose_decoder``); the camera is resized with it (``CameraModel.resized``: a flat
port's lens intrinsics scale, its housing in metres stays). Every setting named ``*_px`` in
configs/track.yaml is given at ``pixel_reference_width`` and is multiplied by processing
width / that, once, here — so one config serves 640×480 and 4K alike. Search windows and
image distances scale both ways (image motion in pixels is proportional to the width);
tolerances of feature-localisation noise (``frontend.pixel_noise_settings``: RANSAC, outlier
and reprojection gates) do not scale (``frontend.pixel_noise_max_scale``): a corner or a KLT
track is localised to about a pixel at any size, so halving a 2.5 px gate at 320 px rejected
good tracks (twice the keyframes, and the Sim(3) check of a loop fell below its inlier count),
and widening it 1.5× at 960 px let poorer tracks in (the 4K survey's ATE 1.31× its 640 px run's).
"""
from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import Any, Iterator, NamedTuple

import cv2
import numpy as np

from vbm.camera.base import CameraModel
from vbm.errors import ConfigError
from vbm.io.decode_ahead import DecodeAhead


def processing_width(input_width: int, fcfg: dict[str, Any]) -> int:
    """The width frames are tracked at, from ``frontend.process_width`` (auto, native or pixels)."""
    pw = fcfg.get("process_width")
    if pw in ("native", 0):
        return int(input_width)
    if pw in (None, "auto"):
        target = int(fcfg["auto_width"])
        return target if input_width > float(fcfg["auto_min_ratio"]) * target else int(input_width)
    if isinstance(pw, bool) or not isinstance(pw, (int, float)) or int(pw) != pw or pw < 64:
        raise ConfigError(f"expected 'auto', 'native' or a width in pixels >= 64, got {pw!r}",
                          field="frontend.process_width")
    return min(int(pw), int(input_width))   # never upsampled: that adds cost, not detail


def choose_decoder(setting: Any, resizes: bool) -> str:
    """The video decoder (``frontend.decoder``): "cv2" (OpenCV's capture) or "av" (PyAV, see vbm.io.av_capture).

    auto: PyAV when frames are scaled down (it makes the grey image at the processing size from
    the luma plane in one swscale pass instead of full-size BGR, grey, then a resize: at
    3840×2160 that halves the decode thread's CPU) and PyAV is installed; otherwise OpenCV, whose
    grey frames every other input kind (images, bags) shares, so those track alike.
    """
    from vbm.io.av_capture import available
    if setting not in ("auto", "cv2", "av"):
        raise ConfigError(f"expected 'auto', 'cv2' or 'av', got {setting!r}", field="frontend.decoder")
    if setting == "auto":
        return "av" if resizes and available() else "cv2"
    if setting == "av" and not available():
        raise ConfigError("decoder 'av' needs PyAV (pip install av)", field="frontend.decoder")
    return setting


def scale_pixel_settings(cfg: dict[str, Any], factor: float) -> dict[str, Any]:
    """A copy of ``cfg`` with every ``*_px`` setting multiplied by ``factor`` (ints stay ints).

    Settings named in ``frontend.pixel_noise_settings`` (noise tolerances) are multiplied by
    ``max(1, factor)`` capped at ``frontend.pixel_noise_max_scale``: never tighter than at the
    reference width (see the module docstring), and with the cap of 1 never looser either.
    """
    out = copy.deepcopy(cfg)
    fc = cfg.get("frontend") or {}
    noise = set(fc.get("pixel_noise_settings") or ())
    noise_max = float(fc.get("pixel_noise_max_scale", math.inf))

    def walk(d: dict[str, Any]) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v)
            elif k.endswith("_px") and isinstance(v, (int, float)) and not isinstance(v, bool):
                f = min(max(1.0, factor), noise_max) if k in noise else factor
                d[k] = max(1, int(round(v * f))) if isinstance(v, int) else float(v) * f

    if factor != 1.0:
        walk(out)
    return out


@dataclass
class Processing:
    """How one run sees its input: the camera at the input size and at the processing size."""

    camera: CameraModel            # at the processing size: what the tracker uses
    input_camera: CameraModel      # at the input's size (the camera file, scaled when the input is)
    pixel_factor: float            # processing width / pixel_reference_width: the *_px settings' scale
    notes: list[str] = field(default_factory=list)
    decoder: str = "cv2"           # how videos are decoded (choose_decoder): "cv2" or "av"

    @property
    def input_size(self) -> tuple[int, int]:
        return self.input_camera.image_size

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.image_size

    @property
    def resizes(self) -> bool:
        return self.size != self.input_size

    def resize_mask(self, mask: np.ndarray | None) -> np.ndarray | None:
        """A user mask given at the input size, at the processing size (nearest: stays binary)."""
        if mask is None or not self.resizes or mask.shape[1::-1] != self.input_size:
            return mask
        return cv2.resize(mask, self.size, interpolation=cv2.INTER_NEAREST)

    def info(self) -> dict[str, Any]:
        """run.json's record of the two sizes."""
        return {"input_size": list(self.input_size), "processing_size": list(self.size),
                "scale": round(self.size[0] / self.input_size[0], 6),
                "pixel_settings_scale": round(self.pixel_factor, 6), "decoder": self.decoder, "notes": self.notes}


def plan_processing(camera: CameraModel, input_size: tuple[int, int] | None, fcfg: dict[str, Any]) -> Processing:
    """The processing plan for ``camera`` and frames of ``input_size`` (None: the camera's size).

    A camera file of another size with the same aspect ratio is scaled to the input (one note
    says so); another aspect ratio raises ConfigError naming both sizes.
    """
    notes = []
    cam = camera
    if input_size is not None:
        cam, note = camera.fitted_to(input_size[0], input_size[1], float(fcfg["aspect_tolerance"]))
        if note:
            notes.append(note)
    W, H = cam.image_size
    pw = processing_width(W, fcfg)
    proc_cam = cam
    if pw != W:
        proc_cam = cam.resized(pw, max(1, int(round(H * pw / W))))
        notes.append(f"tracking at {proc_cam.width}×{proc_cam.height} (frames of {W}×{H} scaled ×{pw / W:.4g} "
                     f"on decode); outputs in the {W}×{H} camera's terms")
    return Processing(proc_cam, cam, pw / float(fcfg["pixel_reference_width"]), notes)


class PreparedFrame(NamedTuple):
    """A frame ready for tracking: source index, time (s), the input BGR frame, its grey image at processing size."""

    index: int
    timestamp: float
    image: np.ndarray
    gray: np.ndarray
    hazy: bool | None = None       # ``preprocess`` measured less texture contrast than its target (Frontend.last_hazy)


class PreparedFrames:
    """Frames of ``source`` turned grey, scaled and enhanced (``Frontend.preprocess``) in a decode-ahead thread.

    The tracker's own thread then only tracks; ``cpu_ms_per_frame`` is the decode thread's
    CPU time for its share (decoding; grey, scaling and CLAHE). ``image`` stays the input
    frame (map colours are sampled from it at full detail).

    ``keep_bytes``: when the whole input's grey frames at the processing size fit in this many
    bytes (``source.expected_frames`` × w × h), a pass keeps them (index, time and grey; not the
    input frame), and ``kept()`` hands them to the offline refinement, which otherwise decodes and
    prepares the input a second time (1920×1080 survey: ~9 ms CPU per frame; 3840×2160: ~25).
    A longer input is read twice as before: memory stays bounded.
    """

    def __init__(self, source: Any, proc: Processing, frontend: Any, depth: int, keep_bytes: int = 0):
        self.proc, self.frontend = proc, frontend
        self.cpu = {"decode": 0.0, "preprocess": 0.0}
        self.n = 0
        self._last = 0.0
        self._ahead = DecodeAhead(source, self._prepare, depth)
        self._clip: float | None = None
        self._i = 0   # frames of the current pass
        n = getattr(source, "expected_frames", None)
        w, h = proc.size
        self._keep_ok = bool(keep_bytes > 0 and n and n * w * h <= keep_bytes)
        self._kept: list[PreparedFrame] | None = None
        self._begun = False   # start(): the next pass's decoding is under way

    def _prepare(self, fr: Any) -> PreparedFrame:
        t0 = time.thread_time()
        self.cpu["decode"] += t0 - self._last   # since the previous frame was handed over: its decoding
        # the adaptive clip limit measured on every n-th frame of the pass and kept in between (haze
        # changes over seconds, not frames; clip_for is ~45 % of preprocessing): the same frames
        # of every pass measure it, so a second pass prepares the same greys
        every = int(getattr(self.frontend, "clip_every", 1))
        reuse = every > 1 and self._clip is not None and self._i % every != 0
        gray = self.frontend.preprocess(fr.image, self._clip if reuse else None)
        if every > 1:
            self._clip = getattr(self.frontend, "last_clip", None)
        self._i += 1
        hazy = bool(getattr(self.frontend, "last_hazy", False))   # as measured by clip_for for this frame (or the one it reuses)
        t1 = time.thread_time()
        self.cpu["preprocess"] += t1 - t0
        self.n += 1
        self._last = t1
        return PreparedFrame(int(fr.index), float(fr.timestamp), fr.image, gray, hazy)

    def start(self) -> None:
        """Begin the next pass's decoding and preparation now (``DecodeAhead.start``): ``track_video``
        calls it before its last set-up steps (pycolmap's import, the kernels' loading, the local-BA
        child's start: ~1 s of one thread's CPU), so the first frames wait in the queue when the
        loop starts instead of being decoded then, on the other core. ``close()`` ends it if the
        pass never comes. The same frames and greys as a pass begun by ``iter``."""
        if not self._begun:
            self._reset()
            self._ahead.start()
            self._begun = True

    def close(self) -> None:
        """End a pass begun by ``start`` that was never iterated (harmless otherwise)."""
        self._begun = False
        self._ahead.close()

    def _reset(self) -> None:
        self._last = 0.0   # thread_time of the new decode thread starts near 0
        self._i, self._clip = 0, None

    def __iter__(self) -> Iterator[PreparedFrame]:
        if self._begun:    # begun by start(): its state is this pass's
            self._begun = False
        else:
            self._reset()
        if not self._keep_ok:
            return iter(self._ahead)
        return self._keeping()

    def _keeping(self) -> Iterator[PreparedFrame]:
        self._kept = None
        kept = []
        for fr in self._ahead:
            kept.append(PreparedFrame(fr.index, fr.timestamp, None, fr.gray, fr.hazy))
            yield fr
        self._kept = kept   # only a pass read to its end is handed on

    @property
    def keeping(self) -> bool:
        """True when a pass keeps its prepared frames for ``kept()`` (the input fits ``keep_bytes``)."""
        return self._keep_ok

    def kept(self) -> list[PreparedFrame] | None:
        """The last complete pass's frames (``image`` None, ``gray`` as prepared), or None (not kept)."""
        return self._kept

    def cpu_ms_per_frame(self) -> dict[str, float]:
        return {k: round(1000 * v / max(1, self.n), 3) for k, v in self.cpu.items()}


def prepared_frames(source: Any, proc: Processing, frontend: Any, depth: int, keep_bytes: int = 0) -> PreparedFrames:
    """``source``'s frames, prepared for tracking in a background thread (see PreparedFrames)."""
    return PreparedFrames(source, proc, frontend, depth, keep_bytes)
