"""The run: ``track_video`` feeds a frame source through ``SlamSystem`` and writes the run folder.

Opening the source (file, folder, glob or an iterable of frames), the user or automatic
static-overlay mask, timings and memory, and turning the system's records into ``RunData``
(final poses relative to the bundle-adjusted keyframes) for ``vbm.io.run_outputs``.
"""
from __future__ import annotations

import resource
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from vbm.camera.base import CameraModel
from vbm.errors import ConfigError, InputError

__all__ = ["track_video", "TrackResult", "default_config", "peak_rss_mb"]


@dataclass
class TrackResult:
    """Summary of a ``vbm track`` run (the files hold the details)."""

    out_dir: Path
    n_frames: int
    n_posed: int
    counts: dict[str, int]
    n_keyframes: int
    n_map_points: int
    n_failed_frames: int
    wall_time_s: float
    fps: float
    interrupted: bool
    timings: dict[str, float]
    files: dict[str, Path] = field(default_factory=dict)
    stopped_at: int | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def posed_fraction(self) -> float:
        return self.n_posed / self.n_frames if self.n_frames else 0.0


def default_config() -> dict[str, Any]:
    """configs/track.yaml as a dict."""
    from vbm.config import load_config
    return load_config("track")


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MB); VmHWM on Linux (not inherited from a parent)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _load_mask(mask: Any, shape: tuple[int, int] | None = None) -> np.ndarray | None:
    if mask is None:
        return None
    if isinstance(mask, np.ndarray):
        return mask
    import cv2
    p = Path(mask)
    if not p.is_file():
        raise InputError("mask image not found", path=p)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError("cannot read the mask image (expected PNG/JPEG, white = use, black = ignore)", path=p)
    return img


def _sample_grays(reader: Any, n: int, every: int) -> list[np.ndarray]:
    """Every ``every``-th of the first frames of a re-iterable reader as grey, ``n`` of them (input size)."""
    import cv2
    grays = []
    for i, fr in enumerate(reader):
        if i % every == 0:
            img = np.asarray(fr.image)   # a PyAV DecodedFrame as its BGR image: the same grey either way
            grays.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
        if len(grays) >= n:
            break
    return grays


def _flat_field(reader: Any, cam: Any, input_size: tuple[int, int], ff: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The run's flat field (``frontend.flat_field``, vbm.slam.flatfield) from a pre-pass over the first frames."""
    from vbm.slam.flatfield import estimate_flat_field
    if not hasattr(reader, "expected_frames"):   # a FrameReader: can be read twice
        return None, {"used": False, "reason": "source cannot be read twice"}
    grays = _sample_grays(reader, int(ff["frames"]), int(ff["every"]))
    sx, sy = input_size[0] / cam.width, input_size[1] / cam.height   # pixel centres: (c + 0.5) s - 0.5
    return estimate_flat_field(grays, ((cam.cx + 0.5) * sx - 0.5, (cam.cy + 0.5) * sy - 0.5),
                               (cam.width, cam.height), (cam.cx, cam.cy), ff)


def _auto_mask(reader: Any, am: dict[str, Any], input_scale: float = 1.0) -> tuple[np.ndarray | None, dict[str, Any]]:
    """Static-overlay mask from a pre-pass over the first frames (only for re-iterable readers).

    The frames are searched at the input's size, so ``dilate_px`` (a processing-size setting,
    already scaled by scale_pixel_settings) is multiplied by ``input_scale`` = input width /
    processing width: the margin covers the same part of the image at any input size.
    """
    from vbm.slam.frontend import detect_static_overlay
    if not hasattr(reader, "expected_frames"):   # a FrameReader: can be read twice
        return None, {"used": False, "reason": "source cannot be read twice"}
    grays = _sample_grays(reader, int(am["frames"]), int(am["every"]))
    dilate = int(round(float(am["dilate_px"]) * input_scale))
    m = detect_static_overlay(grays, int(am["max_range"]), float(am["max_static_fraction"]), dilate,
                              float(am["extend"]))
    if m is None:
        return None, {"used": False, "frames": len(grays)}
    return m, {"used": True, "frames": len(grays), "masked_fraction": float(np.mean(m == 0))}


@contextmanager
def _stop_signals_blocked() -> Iterator[None]:
    """SIGINT/SIGTERM blocked in this thread for the block: a thread started inside keeps that mask,
    so the set-up's background threads (the mask pre-pass, the first frames' decoding) never meet a
    signal while pycolmap loads, whose glog handler must not (see vbm/_pycolmap.py); the signals reach
    the main thread as before once the block ends."""
    import signal
    before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def _auto_mask_beside(source: Any, reader: Any, open_input: Callable[[str], Any], am: dict[str, Any],
                      input_scale: float, resources: ExitStack) -> Callable[[], tuple[np.ndarray | None, dict[str, Any]]]:
    """``_auto_mask`` started in a thread; the returned function waits for its (mask, info).

    A FrameReader of a path gets a reader of its own (the same frames: every pass selects
    alike), so the flat-field pre-pass and the tracking pass never share an iteration with it;
    any other source is searched in place, before this returns (as ``_auto_mask`` did). The
    thread starts with SIGINT/SIGTERM blocked: it runs while pycolmap loads, whose glog handler
    must not meet a signal (see vbm/_pycolmap.py); Ctrl-C reaches the main thread as before.
    """
    from concurrent.futures import ThreadPoolExecutor

    from vbm.io.video import FrameReader
    if not isinstance(reader, FrameReader) or reader is source:   # given as a reader: read in place
        got = _auto_mask(reader, am, input_scale)
        return lambda: got
    pool = ThreadPoolExecutor(1, thread_name_prefix="vbm-mask-pre-pass")
    resources.callback(pool.shutdown)   # however the set-up ends, the pass ends first
    with _stop_signals_blocked():   # the pool's thread starts on the first submit and keeps this mask
        fut = pool.submit(lambda: _auto_mask(open_input(reader.decoder), am, input_scale))
    return fut.result


def _timing_notes(reader: Any, fps: float | None) -> list[str]:
    """One line when the frame times are a guess (stills without EXIF times, no --fps) or ``fps`` is
    not used (the input times its frames): the tracker's keyframe and relocalisation timing follow them."""
    how = getattr(reader, "timestamps_from", None)
    if how is None:
        return []
    if fps is not None and how != "index / fps":
        return [f"--fps {fps:g} not used: the frames are timed by their {how}"]
    if fps is None and getattr(reader, "kind", None) == "images" and how == "index / fps":
        return [f"the images carry no EXIF times: frames timed at {reader.fps:g} per second "
                "(give --fps for stills taken at another rate)"]
    return []


def _open_source(source: Any, start: float | None, end: float | None, stride: int, topic: str | None,
                 decoder: str = "cv2", fps: float | None = None) -> Any:
    """A FrameReader for a path (or a list of paths) decoding videos with ``decoder``, timing frames
    at ``fps`` where the input has no times of its own; any other ``source`` as it is."""
    if isinstance(source, (str, Path)) or (isinstance(source, (list, tuple)) and source
                                           and all(isinstance(s, (str, Path)) for s in source)):
        from vbm.io.video import FrameReader
        return FrameReader(source, start=start, end=end, stride=stride, topic=topic, decoder=decoder, fps=fps)
    return source  # an iterable of frames with .index, .timestamp, .image (tests, the stereo tracker)


def track_video(source: Any, camera: CameraModel | str | Path, config: dict[str, Any] | None, out_dir: str | Path,
                start: float | None = None, end: float | None = None, stride: int = 1, mask: Any = None,
                progress: Callable[[int, str, int], None] | None = None, topic: str | None = None,
                on_note: Callable[[str], None] | None = None, fps: float | None = None) -> TrackResult:
    """Track a video (file, chapter files, folder, glob, ROS bag or an iterable of frames) and write the run folder.

    ``start``/``end`` select frames by time (s, as FrameReader), ``stride`` keeps every k-th;
    ``topic`` is the image topic of a ROS bag; ``fps`` the frame rate of an input without times
    of its own (an image folder without EXIF times: 30 unless told); ``on_note(line)`` hears how the camera was
    fitted to the input and the processing size, before tracking starts. Frames are decoded ahead in a thread that also
    makes their grey image at the processing size (``frontend.process_width``, see
    ``vbm.slam.processing``).
    ``config`` is merged over configs/track.yaml. Corrupt frames are skipped and counted by the
    frame reader. On Ctrl-C or an error part-way the run folder is still written with what was
    computed (run.json says where it stopped) and the exception is re-raised.
    """
    import cv2

    from vbm.config import merge
    threads = merge(default_config(), config or {})["opencv_threads"]
    before = cv2.getNumThreads()
    if threads is not None:
        # OpenCV's own worker pool: the run already keeps both cores busy with its threads (tracking,
        # decode-ahead, keyframe ORB) and the local-BA process; a pool per call only adds spinning
        # workers. Same results (OpenCV's parallel loops are deterministic); restored afterwards.
        cv2.setNumThreads(int(threads))
    try:
        with ExitStack() as resources:   # closed however the run ends (the keyframe-image thread)
            return _track_video(source, camera, config, out_dir, start, end, stride, mask, progress, topic, on_note,
                                resources, fps)
    finally:
        cv2.setNumThreads(before)


def _track_video(source: Any, camera: CameraModel | str | Path, config: dict[str, Any] | None, out_dir: str | Path,
                 start: float | None, end: float | None, stride: int, mask: Any,
                 progress: Callable[[int, str, int], None] | None, topic: str | None,
                 on_note: Callable[[str], None] | None, resources: ExitStack, fps: float | None = None) -> TrackResult:
    """``track_video`` with OpenCV's thread count set."""
    import cv2

    from vbm.config import merge
    from vbm.io.run_outputs import write_run_folder
    from vbm.slam.frontend import Frontend
    from vbm.slam.processing import choose_decoder, plan_processing, prepared_frames, scale_pixel_settings
    from vbm.slam.refinement import map_statistics
    from vbm.slam.system import SlamSystem

    t_start = time.perf_counter()
    cfg = merge(default_config(), config or {})
    camera_hash = None
    camera_path = None
    if isinstance(camera, (str, Path)):
        from vbm.io.camera_file import camera_file_hash, load_camera
        camera_path = Path(camera)
        cam_model = load_camera(camera_path)
        camera_hash = camera_file_hash(camera_path)
    else:
        cam_model = camera
    if stride < 1:
        raise ConfigError("stride must be ≥ 1", field="stride")

    def open_input(decoder: str = "cv2") -> Any:   # every pass over the input selects the same frames
        return _open_source(source, start, end, stride, topic, decoder, fps)

    reader = open_input()
    input_size = (reader.width, reader.height) if getattr(reader, "width", None) else None
    proc = plan_processing(cam_model, input_size, cfg["frontend"])
    if getattr(reader, "kind", None) == "videos":
        reader.decoder = proc.decoder = choose_decoder(cfg["frontend"]["decoder"], proc.resizes)
    cfg = scale_pixel_settings(cfg, proc.pixel_factor)
    for note in [*_timing_notes(reader, fps), *proc.notes] if on_note is not None else ():
        on_note(note)
    user_mask = _load_mask(mask)
    auto_mask_info = None
    am = cfg["frontend"]["auto_mask"]
    mask_pass = None
    if user_mask is None and bool(am["enabled"]):
        # the overlay pre-pass (decoding ~100 frames: 0.3-0.6 s at 1920×1080) runs beside the rest
        # of the set-up (camera models, the local-BA child's start, pycolmap, numba's caches) on a
        # reader of its own; its mask reaches the front end before the first frame
        mask_pass = _auto_mask_beside(source, reader, open_input, am, proc.input_size[0] / proc.size[0], resources)
    cinfo, refraction = _tracking_camera(proc.camera, cfg)
    worker = None
    if bool(cfg["mapping"]["async_ba"]):
        from vbm.slam.optimizer import BAWorker
        # the local-BA child starts now: its start-up (Python, numpy, vbm, pycolmap: ~1 s of CPU)
        # overlaps the set-up below instead of the first frames (on AQUALOC's 80 frames it was
        # ~14 ms of CPU per frame of the loop, on the second core the decode-ahead thread needs)
        worker = BAWorker()
        resources.callback(worker.close)   # however the set-up or the run ends (close() twice is harmless)
    seed = int(cfg["seed"])
    cv2.setRNGSeed(seed)
    np.random.seed(seed)
    fe = Frontend(cinfo.central, cfg["frontend"], proc.resize_mask(user_mask), proc.input_size)
    fe.refraction = refraction
    fe.axial_offset_m = float(cinfo.approx.axial_offset_m) if cinfo.approx is not None else 0.0
    flat_field_info: dict[str, Any] = {"used": False}
    if bool(cfg["frontend"]["flat_field"]["enabled"]):
        fe.flat_field, flat_field_info = _flat_field(reader, cinfo.central, proc.input_size, cfg["frontend"]["flat_field"])
    keep_mb = float(cfg["frontend"].get("keep_prepared_mb", 0)) if bool(cfg["refinement"]["enabled"]) else 0.0
    frames = prepared_frames(reader, proc, fe, int(cfg["frontend"]["decode_ahead"]), int(keep_mb * 2 ** 20))
    ahead = None
    rc = cfg["refinement"]
    if frames.keeping and str(rc["klt_image"]) == "tracking_normalized" and float(rc["normalize_ahead_mb"]) > 0:
        from vbm.slam.refinement import NormalizeAhead
        # the refinement's search images made during the loop, on the core it leaves partly idle
        ahead = NormalizeAhead(float(rc["klt_image_sigma_px"]), int(float(rc["normalize_ahead_mb"]) * 2 ** 20))
        resources.callback(ahead.stop)
    # its first frames decoded during the rest of the set-up, in a thread (and FFmpeg's threads)
    # started with the stop signals blocked, as the mask pre-pass's: pycolmap loads meanwhile
    with _stop_signals_blocked():
        frames.start()
    resources.callback(frames.close)
    # pycolmap (BA, refinement, export) is loaded here, once the set-up's threads run with the stop
    # signals blocked: its import takes a second or more and replaces signal handlers (see vbm/_pycolmap.py)
    import vbm._pycolmap  # noqa: F401
    fe.warm_up()
    slam = SlamSystem(fe, cfg, worker)
    if cfg["scale"]["markers_layout"] is not None:
        slam.scale_detector = _scale_marker_detector(cfg["scale"]["markers_layout"])
    oc = cfg["outputs"]
    file_input = isinstance(source, (str, Path)) or (isinstance(source, (list, tuple)) and bool(source))
    stage = None
    if bool(oc["colmap_images"]) and file_input:
        from vbm.io.colmap_images import KeyframeImageStage
        # colmap/images/ written while tracking, from the frames decoded for it (no second pass)
        stage = resources.enter_context(KeyframeImageStage(Path(out_dir), cinfo.central.resized(*proc.input_size),
                                                           int(oc["colmap_images_queue"]),
                                                           int(float(oc["colmap_images_defer_mb"]) * 2 ** 20)
                                                           if bool(cfg["refinement"]["enabled"]) else 0))
    if mask_pass is not None:
        user_mask, auto_mask_info = mask_pass()
        fe.set_mask(proc.resize_mask(user_mask))
    interrupted = False
    error: BaseException | None = None
    t_loop, cpu_loop = time.perf_counter(), time.process_time()
    n = 0
    try:
        it = iter(frames)
        while True:
            t0 = time.perf_counter()
            try:
                fr = next(it)
            except StopIteration:
                break
            slam.timer.total["decode"] += time.perf_counter() - t0
            rec = slam.process(int(fr.index), float(fr.timestamp), fr.image, fr.gray, fr.hazy)
            if ahead is not None:
                ahead.add(int(fr.index), fr.gray)
            if stage is not None and rec.keyframe:
                stage.add(rec.index, fr.image)
            n += 1
            if progress is not None:
                progress(rec.index, rec.state, slam.n_map_points)
    except KeyboardInterrupt as err:
        interrupted, error = True, err
    except Exception as err:  # keep what we have, then let the caller see the error
        error = err
    loop_time = time.perf_counter() - t_loop
    loop_cpu = time.process_time() - cpu_loop   # every thread of this process (decode-ahead, OpenCV's pool)
    stage_cpu_loop = stage.cpu_s if stage is not None else None
    try:
        slam.finish(global_ba=bool(cfg["global_ba"]["enabled"]) and not interrupted)
    except KeyboardInterrupt as err:
        interrupted, error = True, err
    except Exception as err:
        if not interrupted and error is None:
            raise
        # the loop was cut short inside a frame, whose state may be half-updated: the frames
        # already posed are saved all the same, and run.json says the final steps failed
        slam.events.append({"event": "finish_failed", "error": f"{type(err).__name__}: {err}"})
    finally:
        # the child solves the offline refinement's global BA too (BAWorker.solve); else it ends now
        if worker is not None and (interrupted or error is not None or not bool(cfg["refinement"]["enabled"])):
            worker.close(wait=False)   # reaped by ``resources`` at the end
    failed = list(getattr(reader, "failed", []) or [])   # before the reader is read again
    if n == 0 and error is None and not interrupted:
        # an empty run folder would read as a result; say why there is none instead
        from vbm.errors import DataError
        why = (f"all {len(failed)} frames in range failed to decode" if failed else
               "the --start/--end/--stride selection holds no frame of the input" if (start or end) else
               "the input holds no frames")
        raise DataError(f"no frame to track: {why}", path=str(source) if isinstance(source, (str, Path)) else None)
    registration: dict[str, Any] = {"enabled": True, "interrupted": True}
    stills_info: dict[str, Any] = {"used": False}
    stills_model = None
    wd_scale = None
    try:
        registration = _register(slam, reader, proc, cfg, interrupted or error is not None)
        stills_model, stills_info = _stills(slam, open_input, proc, cfg, interrupted or error is not None, out_dir,
                                            stage.flush if stage is not None else None)
        if stills_model is not None:
            refinement = {"enabled": False, "reason": "stills mode: the stills were registered by SfM (its BA)"}
        elif stage is not None and not interrupted and error is None:
            # the keyframes are final: the images the stage has not written yet are written
            # beside the refinement (its BA leaves a core idle) rather than after it
            stage.catch_up(_keyframe_image_writer(open_input, cinfo.central.resized(*proc.input_size), proc.decoder,
                                                  stage.stopping),
                           _main_keyframe_frames(slam))
        if stills_model is None:
            wd_scale = _approx_exact(slam, proc.camera, cinfo, cfg, interrupted or error is not None)
            refinement = _refine(slam, reader, proc, cfg, interrupted or error is not None,
                                 not proc.camera.is_central and slam.fe.refraction is None, frames.kept(),
                                 slam.ba_worker, ahead)
    except KeyboardInterrupt as err:   # the tracked run is kept; poses are written back only at the pass's end
        interrupted, error = True, err
        refinement = {"enabled": True, "interrupted": True}
    finally:
        if worker is not None:
            worker.close(wait=False)
    # the stills mode's models were scaled by its own pass (vbm.slam.stills.scale); tracking's maps are not the result
    final_scale = slam.set_final_marker_scale() if slam.scale_detector is not None and stills_model is None else []
    if stills_model is not None:
        from vbm.slam.stills.mode import stills_run_data
        from vbm.slam.stills.scale import scale_info
        data, counts = stills_run_data(slam, stills_model, cinfo.central.resized(*proc.input_size))
        scale = scale_info(cfg, stills_model.info.get("scale", []))
    else:
        data, counts = _run_data(slam, cfg, cinfo, cinfo.central.resized(*proc.input_size))
        scale = {**_scale_info(cfg, slam.scale_events, wd_scale), **({"final": final_scale} if final_scale else {})}
    _add_undecodable_rows(data, failed)
    refraction_info = _to_lens_frame(data, proc.camera, cinfo, cfg, refraction, wd_scale is not None)
    warnings = _approximation_warnings(cinfo, cfg, refraction)
    wall = time.perf_counter() - t_start
    timings = {k: round(v, 4) for k, v in sorted(slam.timer.total.items())}
    data.info.update({
        # one path (a video, folder, glob or bag); several files are listed in input.files
        "source": str(source) if isinstance(source, (str, Path)) else
        (None if isinstance(source, (list, tuple)) else type(source).__name__),
        "range": {"start": start, "end": end, "stride": stride},
        "input": _input_info(reader, topic),
        "processing": proc.info(),
        "timings_decode_thread_cpu_ms_per_frame": frames.cpu_ms_per_frame(),
        # CPU of writing colmap/images/ during the loop (low priority; a part of loop_cpu_s)
        "timings_keyframe_images_loop_cpu_s": round(stage_cpu_loop, 3) if stage_cpu_loop is not None else None,
        "camera": {"file": str(camera_path) if camera_path else None, "sha256": camera_hash,
                   "model": cinfo.model, "tracking_model": cinfo.approximation,
                   "central_approximation_rms_px": cinfo.approximation_rms_px,
                   "central_approximation_max_px": cinfo.approximation_max_px,
                   "working_distance_m": float(cfg["camera"]["flatport_working_distance_m"])
                   if not cam_model.is_central else None,
                   **refraction_info},
        "scale": scale,
        "warnings": warnings,
        "timings_s": timings,
        "timings_ms_per_frame": {k: round(1000 * v / max(1, n), 3) for k, v in sorted(slam.timer.total.items())},
        "loop_time_s": round(loop_time, 3), "wall_time_s": round(wall, 3),
        # CPU of the frame loop, all threads of this process (not the local-BA child): the cost
        # on a shared machine, where wall-clock fps depends on the other load
        "loop_cpu_s": round(loop_cpu, 3),
        "fps": round(n / loop_time, 2) if loop_time > 0 else None,
        "failed_frames": {"count": len(failed), "indices": failed[:1000]},
        "events": slam.events[:1000],
        "initialization": {"attempts": slam.init_attempts, "failures": dict(slam.init_failures)},
        "bundle_adjustment": slam.ba_stats,
        "wide_baseline": dict(slam.wide_stats),
        "merge_checks": slam.atlas.checks,
        "registration": registration,
        "stills": stills_info,
        "refinement": refinement,
        "map_statistics": map_statistics(slam.map, slam.fe.f),
        "interrupted": interrupted,
        "error": None if error is None or interrupted else f"{type(error).__name__}: {error}",
        "stopped_at_frame": slam.records[-1].index if slam.records else None,
        "peak_memory_mb": round(peak_rss_mb(), 1),
        "flat_field": flat_field_info,
        "static_overlay_mask": auto_mask_info if auto_mask_info is not None else
        {"used": mask is not None, "source": "user" if mask is not None else "none"},
        "colmap_note": "PINHOLE camera of the undistorted lens model; points2D are undistorted pixels; "
                       "colmap/images/ holds the keyframes undistorted to that camera (unless --no-colmap-images)",
    })
    data.settings = cfg
    if stage is not None and not interrupted and error is None:
        data.colmap_images = stage.writer(_keyframe_image_writer(open_input, cinfo.central.resized(*proc.input_size),
                                                                 proc.decoder))
    from vbm.interrupts import deferred_interrupts
    with deferred_interrupts():   # a second Ctrl-C (or SIGTERM) waits until run.json is written
        files = write_run_folder(out_dir, data, int(oc["sor_neighbors"]), float(oc["sor_std_ratio"]),
                                 int(oc["min_observations"]))
    result = TrackResult(Path(out_dir), len(slam.records), counts["posed"], counts, counts["keyframes"],
                         counts["map_points"], len(failed), wall, n / loop_time if loop_time > 0 else 0.0,
                         interrupted, timings, files, slam.records[-1].index if slam.records else None,
                         warnings)
    if error is not None:
        raise error
    return result


def _main_keyframe_frames(slam: Any) -> np.ndarray:
    """Frame indices of the main map's keyframes, as ``_run_data`` will find them (the refinement
    moves poses but neither poses a frame nor changes its map)."""
    from vbm.slam.refinement import frame_poses
    _, seg_of = frame_poses(slam)
    main = next((s for s, k in output_segments(seg_of).items() if k == 0), 0)
    return np.array([kf.frame for kf in slam.map.keyframes.values() if kf.segment == main], np.int64)


def output_segments(seg_of: np.ndarray) -> dict[int, int]:
    """File segment number of each map label: the map with the most posed frames is 0 (the
    first on ties); the map labelled 0 inside the run then takes that one's number; all other
    maps keep their own."""
    segs, cnt = np.unique(seg_of[seg_of >= 0], return_counts=True)
    out = {int(s): int(s) for s in segs}
    if len(segs):
        main = int(segs[np.argmax(cnt)])
        if main != 0:
            out[main] = 0
            if 0 in out:
                out[0] = main
    return out


def _observations(m: Any, kfs: list[int], label: int, cam: Any) -> tuple[np.ndarray, np.ndarray, dict]:
    """Points of map ``label`` with ≥ 2 observations, their mean reprojection error (px) and
    the keyframes' observations {keyframe index: (point index, undistorted pixels)}."""
    n_obs_all = m.n_observations()
    alive = np.flatnonzero(m.alive[: m.n_points] & (n_obs_all >= 2) & (m.segment[: m.n_points] == label))
    index_of = np.full(m.n_points, -1, np.int64)
    index_of[alive] = np.arange(len(alive))
    err_sum = np.zeros(len(alive))
    err_n = np.zeros(len(alive))
    f = np.array([cam.fx, cam.fy])
    c = np.array([cam.cx, cam.cy])
    obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i, k in enumerate(kfs):
        kf = m.keyframes[k]
        sel = index_of[kf.pids] >= 0 if len(kf.pids) else np.zeros(0, bool)
        pid, xn = kf.pids[sel], kf.xn[sel]
        P = m.xyz[pid] @ kf.T_cw[:3, :3].T + kf.T_cw[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm((P[:, :2] / P[:, 2:3] - xn) * f, axis=1)
        j = index_of[pid]
        np.add.at(err_sum, j, np.nan_to_num(e, nan=0.0, posinf=0.0))
        np.add.at(err_n, j, 1)
        obs[i] = (j, xn * f + c)
    err = np.where(err_n > 0, err_sum / np.maximum(err_n, 1), np.nan)
    return alive, err, obs


def _metric_scale_given(cfg: dict[str, Any]) -> bool:
    """A known altitude or fiducials of known size make the map metric from its initialisation."""
    return cfg["scale"]["altitude_m"] is not None or cfg["scale"]["markers_layout"] is not None


def _scale_marker_detector(layout_path: Any) -> Any:
    """The marker detector of ``--scale-markers`` (configs/markers.yaml's detection settings)."""
    from vbm.config import load_config
    from vbm.markers.detection import MarkerDetector
    from vbm.markers.layout import load_layout

    layout = load_layout(layout_path)
    if not layout.markers and not layout.boards:
        raise ConfigError("the layout has no fiducial to take a size from", field="scale.markers_layout")
    return MarkerDetector(layout, load_config("markers").get("detection", {}))


def _scale_info(cfg: dict[str, Any], marker_events: list[dict[str, Any]] | None = None,
                wd_scale: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """run.json's ``scale``: whether the outputs are in metres, and where that came from."""
    alt = cfg["scale"]["altitude_m"]
    if wd_scale is not None:
        return {"metric": False, "source": "working_distance", "approximate": True,
                "working_distance_m": float(cfg["camera"]["flatport_working_distance_m"]), "maps": wd_scale,
                "note": "NOT metric: after tracking, each map was scaled so that its keyframes' median scene "
                        "depth is the working distance (approximate metres, as good as --working-distance), "
                        "for the offline refinement's exact-refraction corrections (camera.flatport_fit: "
                        "approx_exact)"}
    if cfg["scale"]["markers_layout"] is not None:
        events = list(marker_events or [])
        scaled = [e for e in events if not e.get("without_markers")]
        return {"metric": bool(scaled) and len(scaled) == len(events), "source": "markers",
                "markers_layout": str(cfg["scale"]["markers_layout"]), "initialisations": events,
                "note": "map and trajectory in metres: the sizes of the layout's fiducials (not their poses) seen "
                        "in both initialisation views fixed the scale of each map (monocular scale may still "
                        "drift along the dive); a map listed without_markers is in arbitrary units"}
    if alt is not None:
        return {"metric": True, "source": "altitude", "altitude_m": float(alt),
                "note": "map and trajectory in metres: the first keyframe's median point depth was set to "
                        "the known altitude of the lens (behind a flat port, from the central model's centre: "
                        "plus -axial_offset_m; monocular scale may still drift along the dive)"}
    return {"metric": False, "source": None,
            "note": "monocular: arbitrary units (the first keyframe's median point depth is 1)"}


def _tracking_camera(cam_model: CameraModel, cfg: dict[str, Any]) -> tuple[Any, Any]:
    """(CameraInfo of the central model the tracker runs on, ExactRefraction or None).

    ``camera.flatport_fit``: ``auto`` tracks through exact refraction when the scale is metric
    (``scale.altitude_m``) and through the depth-range central model otherwise.
    """
    from vbm.slam.frontend import central_model
    from vbm.slam.refraction import ExactRefraction, depth_range

    ccfg = cfg["camera"]
    wd = float(ccfg["flatport_working_distance_m"])
    if cam_model.is_central:
        return central_model(cam_model, wd), None
    fit = str(ccfg["flatport_fit"])
    if fit not in ("auto", "one_plane", "depth_range", "exact", "approx_exact"):
        raise ConfigError(f"expected auto, one_plane, depth_range, exact or approx_exact, got {fit!r}",
                          field="camera.flatport_fit")
    metric = _metric_scale_given(cfg)
    if fit == "exact" and not metric:
        raise ConfigError("exact refraction needs the metric scale: give the altitude at initialisation "
                          "(--altitude) or fiducials of known size (--scale-markers)", field="camera.flatport_fit")
    exact = fit == "exact" or (fit == "auto" and metric)
    cinfo = central_model(cam_model, wd, depth_range(ccfg), "one_plane" if fit == "one_plane" else "depth_range")
    if fit == "approx_exact" and not metric:     # tracked on the depth-range model; exact in the refinement
        cinfo.fit = "approx_exact"
        cinfo.approximation += ("; exact refraction in the offline refinement, at the approximate scale of the "
                                "working distance")
        return cinfo, None
    exact = exact or fit == "approx_exact"      # approx_exact with a metric scale is exact
    if exact:
        cinfo.fit = "exact"
        cinfo.approximation += "; exact refraction (per-observation corrections in pose refinement and BA)"
        return cinfo, ExactRefraction(cam_model, cinfo.approx, 1.0)
    return cinfo, None


def _approximation_warnings(cinfo: Any, cfg: dict[str, Any], refraction: Any) -> list[str]:
    """A warning when the central model's error over the depth range exceeds the outlier gates
    (new points, tracking outliers, BA outliers): observations would be rejected or bend the map."""
    if cinfo.approx is None:
        return []
    gate = min(float(cfg["mapping"]["max_reproj_px"]), float(cfg["tracking"]["outlier_px"]),
               float(cfg["mapping"]["ba_outlier_px"]))
    if cinfo.approximation_max_px <= gate:
        return []
    lo, hi = cinfo.depth_range_m
    fix = ("the exact-refraction corrections remove it once the points are mapped" if refraction is not None
           else "narrow --depth-range, or give --altitude with --refraction exact")
    return [f"the flat port's central model is off by up to {cinfo.approximation_max_px:.2f} px "
            f"(RMS {cinfo.approximation_rms_px:.2f} px) over {lo:g}-{hi:g} m, above the {gate:g} px outlier "
            f"gates: {fix}"]


def _approx_exact(slam: Any, cam_model: CameraModel, cinfo: Any, cfg: dict[str, Any], stopped: bool
                  ) -> list[dict[str, Any]] | None:
    """``flatport_fit: approx_exact`` without a metric scale: each map scaled to the working
    distance (``vbm.slam.refraction.working_distance_scale``) and the exact corrections switched
    on for the offline refinement; the maps scaled, or None when not asked / not refined."""
    from vbm.slam.refraction import ExactRefraction, working_distance_scale

    if cinfo.fit != "approx_exact" or stopped or not bool(cfg["refinement"]["enabled"]) or not slam.map.keyframes:
        return None
    wd, c = float(cfg["camera"]["flatport_working_distance_m"]), float(cinfo.approx.axial_offset_m)
    done = working_distance_scale(slam, wd, c)
    slam.fe.refraction = ExactRefraction(cam_model, cinfo.approx, 1.0)
    passes = int(cfg["camera"]["approx_exact_ba_passes"])
    if passes > 0 and done:
        # the depth-range map's scale drifts with the altitude (its error depends on depth), which
        # biases the median depth just measured: every keyframe bundle-adjusted on exact residuals
        # at that scale, then the scale measured again on the corrected map
        for _ in range(passes):
            for seg in sorted({kf.segment for kf in slam.map.keyframes.values()}):
                slam.global_ba(seg, int(cfg["global_ba"]["iterations"]))
        again = {d["map"]: d["factor"] for d in working_distance_scale(slam, wd, c)}
        for d in done:
            d["factor"] *= again.get(d["map"], 1.0)
            d["second_factor"] = again.get(d["map"], 1.0)
    return done


def _to_lens_frame(data: Any, cam_model: CameraModel, cinfo: Any, cfg: dict[str, Any], refraction: Any,
                   wd_scaled: bool = False) -> dict[str, Any]:
    """Poses of the central model's centre → poses of the lens (in place); run.json's camera fields.

    COLMAP's export keeps the central centre's poses (its PINHOLE camera is that model's).
    Without a metric scale the offset is converted to map units with the first keyframe's
    median depth (1 unit) taken as the geometric mean of the depth range, an estimate.
    """
    from vbm.slam.refraction import to_lens_frame

    if cam_model.is_central or cinfo.approx is None:
        return {}
    lo, hi = cinfo.depth_range_m
    metric = _metric_scale_given(cfg)
    mpu = 1.0 if metric or wd_scaled else float(np.sqrt(lo * hi))   # wd_scaled: approximate metres
    data.colmap_kf_T_wc = data.kf_T_wc.copy()
    data.T_wc = to_lens_frame(data.T_wc, cinfo.approx, mpu)
    data.kf_T_wc = to_lens_frame(data.kf_T_wc, cinfo.approx, mpu)
    return {"flatport_fit": cinfo.fit, "depth_range_m": [lo, hi],
            "axial_offset_m": cinfo.approx.axial_offset_m,
            "approximation_note": "central_approximation_rms_px / max_px: error of the central model over the "
                                  "whole depth range (15 planes), before any exact-refraction correction",
            "pose_reference": "lens centre: poses of the central model's centre shifted back by axial_offset_m "
                              + ("(metric map)" if metric else "(map in approximate metres)" if wd_scaled else
                                 f"(offset in map units estimated with 1 unit = {mpu:.4g} m)")
                              + "; colmap/ keeps the central model's centre"}


def _input_info(reader: Any, topic: str | None) -> dict[str, Any]:
    """run.json's record of the input: its kind, size, files (each one's frame range) and absolute start."""
    st = getattr(reader, "start_time", None)
    info = {"kind": getattr(reader, "kind", type(reader).__name__),
            "size": [reader.width, reader.height] if getattr(reader, "width", None) else None,
            "fps": getattr(reader, "fps", None), "timestamps": getattr(reader, "timestamps_from", None),
            "start_time": st.isoformat() if st is not None else None}
    if getattr(reader, "kind", None) == "videos":
        info["files"] = reader.chapters
    if topic is not None or getattr(reader, "kind", None) == "bag":
        info["topic"] = getattr(getattr(reader, "_bag", None), "topic", topic)
    return info


def _refine(slam: Any, reader: Any, proc: Any, cfg: dict[str, Any], stopped: bool,
            approximated: bool = False, kept: list[Any] | None = None, ba_worker: Any = None,
            ahead: Any = None) -> dict[str, Any]:
    """The offline refinement (``vbm.slam.refinement``) when the input can be read again.

    A FrameReader (file, chapters, folder, glob, bag) or a container of frames is read once
    more, through the same decode-ahead preparation as tracking; a one-shot iterator (live
    input) cannot be, and is not refined. ``approximated``: a flat port tracked through its
    central approximation. ``kept``: the tracking pass's prepared frames when they were all kept
    (``frontend.keep_prepared_mb``): the same greys, without decoding the input again.
    ``ba_worker``: the local-BA child, which solves the pass's global BA (``refine_offline``).
    ``ahead``: the ``NormalizeAhead`` thread of the frame loop, stopped here; the search images it
    made are used when the kept frames are (the same frames).
    """
    normalized = ahead.stop() if ahead is not None else None
    rc = cfg["refinement"]
    if not bool(rc["enabled"]):
        return {"enabled": False, "reason": "switched off (--no-refine or refinement.enabled)"}
    if stopped:
        return {"enabled": False, "reason": "tracking stopped early"}
    if not (hasattr(reader, "expected_frames") or iter(reader) is not reader):
        return {"enabled": False, "reason": "live input (cannot be read twice)"}
    if not slam.map.keyframes:
        return {"enabled": False, "reason": "no map"}
    from vbm.slam.processing import prepared_frames
    from vbm.slam.refinement import refine_offline
    frames = kept if kept is not None else prepared_frames(reader, proc, slam.fe, int(cfg["frontend"]["decode_ahead"]))
    with slam.timer("refinement"):
        idle = ba_worker if ba_worker is not None and ba_worker.pending is None else None
        out = refine_offline(slam, frames, rc, approximated, idle, normalized if kept is not None else None)
    if ahead is not None:   # made during the frame loop (its CPU is in loop_cpu_s, not in cpu_s above)
        out["normalize_ahead_cpu_s"] = round(ahead.cpu_s, 3)
    return {**out, "frames_from": "kept from tracking" if kept is not None else "input read again"}


def _register(slam: Any, reader: Any, proc: Any, cfg: dict[str, Any], stopped: bool) -> dict[str, Any]:
    """The final registration of the frames left without a pose (``vbm.slam.registration``),
    before the refinement so that they take part in it; recorded input only (read again)."""
    rc = cfg["registration"]
    if not bool(rc["enabled"]):
        return {"enabled": False, "reason": "switched off (registration.enabled)"}
    if stopped:
        return {"enabled": False, "reason": "tracking stopped early"}
    if not (hasattr(reader, "expected_frames") or iter(reader) is not reader):
        return {"enabled": False, "reason": "live input (cannot be read twice)"}
    from vbm.slam.processing import prepared_frames
    from vbm.slam.registration import register_leftovers
    frames = prepared_frames(reader, proc, slam.fe, int(cfg["frontend"]["decode_ahead"]))
    with slam.timer("registration"):
        return register_leftovers(slam, frames, rc)


def _stills(slam: Any, open_input: Callable[[str], Any], proc: Any, cfg: dict[str, Any], stopped: bool,
            out_dir: str | Path, release: Callable[[], None] | None = None) -> tuple[Any, dict[str, Any]]:
    """The stills mode (``vbm.slam.stills``) when tracking posed too little of a low-rate recorded
    input: (its model if it is kept, else None; run.json's ``stills``). ``release`` is called when it
    runs, before it starts (the keyframe images deferred for colmap/images are written out of memory)."""
    from vbm.slam.stills.mode import choose, frame_rate, maps_posed, register_frames, wanted
    sc = cfg["stills"]
    if stopped:
        return None, {"used": False, "reason": "tracking stopped early"}
    recs = slam.records
    rate = frame_rate(np.array([r.timestamp for r in recs], float))
    tracked = sorted(maps_posed(slam).values(), reverse=True)
    tracked_main = tracked[0] if tracked else 0
    run, why = wanted(rate, len(recs), tracked_main, sc)
    if not run:
        return None, {"used": False, "reason": why}
    reader = open_input("cv2")   # BGR arrays (PyAV's frames are not); the same frames as tracking's pass
    if not (hasattr(reader, "expected_frames") or iter(reader) is not reader):
        return None, {"used": False, "reason": "live input (cannot be read twice)"}
    parent = Path(out_dir).resolve().parent
    alt = cfg["scale"]["altitude_m"]
    # as tracking's initialisation: depths from the central model's centre, |c| behind the lens
    altitude_depth = float(alt) - slam.fe.axial_offset_m if alt is not None else None
    if release is not None:
        release()
    with slam.timer("stills"):
        model = register_frames(reader, slam.fe.camera, slam.fe, sc, parent if parent.is_dir() else None,
                                altitude_depth, slam.scale_detector)
    main = int(np.sum(model.model == 0))
    keep, kept = choose(tracked, list(model.info.get("models", [main])), int(sc["min_model_size"]))
    info = {"used": keep, "ran": True, "reason": why, "tracked_main_map_frames": tracked_main,
            "tracked_maps_frames": tracked, "sfm_largest_model_frames": main, **model.info, "kept": kept}
    return (model if keep else None), info


def _keyframe_image_writer(open_input: Callable[[str], Any], cam: Any, decoder: str = "cv2", stop: Any = None) -> Any:
    """A ``RunData.colmap_images`` writer: one more decode pass over the input (~1 ms per 640×480
    frame; nothing kept in memory while tracking) that saves each keyframe undistorted to ``cam``;
    for the keyframes ``KeyframeImageStage`` did not see while tracking. ``stop`` (an Event) ends
    the pass early."""
    from vbm.io.colmap_images import keyframe_image_writer

    def frames() -> Any:
        # the tracking pass's decoder (the same frame indices); PyAV's frames become BGR only when
        # used (the keyframes), where OpenCV's capture converts every frame (1080p: 2.7 ms/frame)
        return ((fr.index, fr.image) for fr in open_input(decoder))
    return keyframe_image_writer(frames, cam, stop)


def _add_undecodable_rows(data: Any, failed: list[int]) -> None:
    """Give every frame that could not be decoded its row (state ``lost``, no pose), in frame order.

    trajectory.csv has one row per input frame (DESIGN.md), so a skipped frame must not vanish
    from it; its timestamp is the tracked frames' time interpolated (or extrapolated linearly)
    at its index.
    """
    fr = np.asarray(data.frames, np.int64)
    miss = np.array(sorted(set(int(i) for i in failed) - set(fr.tolist())), np.int64)
    if not len(miss):
        return
    ts = np.asarray(data.timestamps, float)
    if len(fr) >= 2:
        a, b = np.polyfit(fr.astype(float), ts, 1)
        t_miss = np.where((miss > fr.min()) & (miss < fr.max()), np.interp(miss, fr, ts), a * miss + b)
    else:
        t_miss = np.full(len(miss), np.nan)
    order = np.argsort(np.concatenate([fr, miss]), kind="stable")
    n = len(miss)
    data.frames = np.concatenate([fr, miss])[order]
    data.timestamps = np.concatenate([ts, t_miss])[order]
    data.T_wc = np.concatenate([np.asarray(data.T_wc, float).reshape(-1, 4, 4), np.full((n, 4, 4), np.nan)])[order]
    data.states = [(list(data.states) + ["lost"] * n)[i] for i in order]
    data.keyframe = np.concatenate([np.asarray(data.keyframe, bool), np.zeros(n, bool)])[order]
    data.inliers = np.concatenate([np.asarray(data.inliers, float), np.full(n, np.nan)])[order]
    if data.segment is not None:
        data.segment = np.concatenate([np.asarray(data.segment, np.int64), np.full(n, -1, np.int64)])[order]


def _run_data(slam: Any, cfg: dict[str, Any], cinfo: Any, cam: Any) -> tuple[Any, dict[str, int]]:
    """Final poses (relative to keyframes after BA), keyframes, points and observations.

    Every map of the atlas is written: each frame keeps the pose in the map it was tracked in
    (``segment``; see ``output_segments`` for the numbering); the keyframes, points and COLMAP
    model are those of the main map, the other maps' points go to ``map_segment_<k>.ply``.
    ``cam`` is the tracking camera at the input's size: COLMAP's camera and the keyframe
    observations are written in the input's pixels whatever the processing size was.
    """
    from vbm.geometry.lie import pose_inverse
    from vbm.io.run_outputs import MapCloud, RunData

    m = slam.map
    recs = slam.records
    N = len(recs)
    T_wc = np.full((N, 4, 4), np.nan)
    seg_of = np.full(N, -1)
    states = [r.state for r in recs]
    cache: dict[int, Any] = {}
    for i, r in enumerate(recs):
        if r.T_c_ref is None or r.ref_kf < 0:
            continue
        if r.ref_kf not in cache:
            cache[r.ref_kf] = slam.keyframe_pose(r.ref_kf)
        kp = cache[r.ref_kf]
        if kp is None:
            continue
        T_kf, seg, scale_now = kp
        T_rel = r.T_c_ref.copy()
        T_rel[:3, 3] *= scale_now / r.ref_scale    # Sim(3) corrections since the frame was tracked
        T_wc[i] = pose_inverse(T_rel @ T_kf)
        seg_of[i] = seg
    number = output_segments(seg_of)
    main = next((s for s, k in number.items() if k == 0), 0)
    kfs = [k for k in sorted(m.keyframes) if m.keyframes[k].segment == main]
    K = len(kfs)
    kf_T = np.array([m.keyframes[k].T_wc for k in kfs]).reshape(K, 4, 4)
    n_obs_all = m.n_observations()
    alive, err, obs = _observations(m, kfs, main, cam)
    others: dict[int, MapCloud] = {}
    segments = []
    for label, k in sorted(number.items(), key=lambda t: t[1]):
        skf = [j for j in sorted(m.keyframes) if m.keyframes[j].segment == label]
        if k == 0:
            n_pts = len(alive)
        else:
            a, e, _ = _observations(m, skf, label, cam)
            others[k] = MapCloud(m.xyz[a].copy(), m.color[a].copy(), n_obs_all[a], e)
            n_pts = len(a)
        fr = np.flatnonzero(seg_of == label)
        segments.append({"segment": k, "posed_frames": len(fr), "keyframes": len(skf), "map_points": n_pts,
                         "first_frame": int(recs[fr[0]].index), "last_frame": int(recs[fr[-1]].index),
                         "merged_maps": sorted(slam.atlas.merged_into(label))})
    seg_out = np.array([number.get(int(s), -1) for s in seg_of], np.int64)
    rec_frames = np.array([r.index for r in recs], np.int64)
    data = RunData(
        frames=rec_frames, timestamps=np.array([r.timestamp for r in recs]), T_wc=T_wc, states=states,
        keyframe=np.array([r.keyframe and r.ref_kf in m.keyframes for r in recs], bool),
        inliers=np.array([r.inliers for r in recs]),
        kf_ids=np.array(kfs, np.int64), kf_frames=np.array([m.keyframes[k].frame for k in kfs], np.int64),
        kf_timestamps=np.array([m.keyframes[k].timestamp for k in kfs]), kf_T_wc=kf_T,
        points_xyz=m.xyz[alive].copy(), points_rgb=m.color[alive].copy(),
        points_n_obs=n_obs_all[alive], points_error=err, kf_observations=obs,
        colmap_camera=("PINHOLE", cam.width, cam.height, [cam.fx, cam.fy, cam.cx, cam.cy]),
        segment=seg_out, segment_maps=others,
        info={"segments": segments, "merges": slam.atlas.merges_report(number),
              "twin_keyframes_fused": [vars(t) for t in slam.twins],
              "segments_note": "segment 0 is the main map (most posed frames): keyframes.csv, map.ply, colmap/ "
                               "and trajectory.tum; every other map keeps its own world frame and scale in "
                               "trajectory_segment_<k>.tum and map_segment_<k>.ply"})
    posed = int(np.all(np.isfinite(T_wc.reshape(N, 16)), axis=1).sum()) if N else 0
    counts = {"posed": posed, "keyframes": K, "map_points": len(alive),
              **{s: states.count(s) for s in ("tracked", "lost", "relocalized", "initializing")}}
    return data, counts
