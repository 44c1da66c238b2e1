"""``estimate_marker_poses()``: fiducial camera poses for every frame of a video (markers.csv rows)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from vbm.camera.base import CameraModel
from vbm.markers.detection import MarkerDetector
from vbm.markers.layout import MarkerLayout, load_layout
from vbm.markers.pose import estimate_pose


def _camera(camera: CameraModel | str | Path) -> CameraModel:
    if isinstance(camera, CameraModel):
        return camera
    from vbm.io.camera_file import load_camera

    return load_camera(camera)


def _check_size(camera: CameraModel, image: np.ndarray, source: str) -> None:
    from vbm.errors import DataError

    h, w = image.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise DataError(f"frames are {w}×{h} px but the camera file describes {camera.width}×{camera.height} px; "
                        "use the camera calibrated for this video (or resize the video)", path=source)


def estimate_marker_poses(source: Any, camera: CameraModel | str | Path, layout_path: str | Path | MarkerLayout,
                          start: float | None = None, end: float | None = None, stride: int = 1,
                          config: dict | None = None, progress: Callable[[int, int, int], None] | None = None,
                          out_path: str | Path | None = None, topic: str | None = None,
                          fps: float | None = None) -> pd.DataFrame:
    """One row per frame in markers.csv columns; T_wc from all visible fiducials, empty where none.

    ``source`` is a video, an image folder, a glob, a list of images or a ROS bag with its image
    ``topic`` (``vbm.io.video.FrameReader``); ``fps`` times the frames of an input without times of
    its own (as ``vbm track --fps``, so that the two tables associate).
    ``progress(frames_done, frames_with_pose, frame_index)`` is called after each frame. With
    ``out_path``, markers.csv is written atomically at the end — and, if the run is interrupted
    or fails part-way, the frames done so far are written there before the error propagates.
    ``df.attrs`` holds ``ambiguous`` (poses whose planar flip could not be resolved),
    ``rejected`` (frames whose reprojection RMS was too large) and ``failed`` (undecodable frames).
    """
    from vbm.config import load_config
    from vbm.io.trajectory import markers_table, write_markers_csv
    from vbm.io.video import FrameReader

    cfg = load_config("markers", config)
    dcfg, pcfg = cfg.get("detection", {}), cfg.get("pose", {})
    cam = _camera(camera)
    layout = layout_path if isinstance(layout_path, MarkerLayout) else load_layout(layout_path)
    detector = MarkerDetector(layout, dcfg)
    reader = FrameReader(source, start=start, end=end, stride=stride, topic=topic, fps=fps)
    max_rms = float(pcfg.get("max_reproj_rms_px", 3.0))
    history = int(pcfg.get("history_frames", 10))

    frames: list[int] = []
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    counts: list[int] = []
    errors: list[float] = []
    ambiguous = rejected = posed = 0
    last_T, last_frame = None, None
    nan_pose = np.full((4, 4), np.nan)

    def table() -> pd.DataFrame:
        df = markers_table(np.asarray(frames, np.int64), np.asarray(stamps, float),
                           np.asarray(poses).reshape(-1, 4, 4), np.asarray(counts, float), np.asarray(errors, float))
        df.attrs.update({"ambiguous": ambiguous, "rejected": rejected, "failed": list(reader.failed),
                         "source": str(reader.source)})
        return df

    try:
        checked = False
        for fr in reader:
            if not checked:
                _check_size(cam, fr.image, str(reader.source))
                checked = True
            obs = detector.detect(fr.image)
            prev = last_T if last_frame is not None and fr.index - last_frame <= history else None
            est = estimate_pose(cam, obs.world_points, obs.image_points, pcfg, prev) if len(obs) else None
            T, err = nan_pose, float("nan")
            if est is not None:
                err = est.rms_px
                if est.rms_px <= max_rms:
                    T = est.T_wc
                    posed += 1
                    ambiguous += int(est.ambiguous)
                    last_T, last_frame = est.T_wc, fr.index
                else:
                    rejected += 1
            frames.append(fr.index)
            stamps.append(fr.timestamp)
            poses.append(T)
            counts.append(obs.n_markers)
            errors.append(err)
            if progress is not None:
                progress(len(frames), posed, fr.index)
    except BaseException:
        if out_path is not None and frames:
            from vbm.interrupts import deferred_interrupts
            with deferred_interrupts():   # a second Ctrl-C must not cut the partial table short
                write_markers_csv(out_path, table())
        raise
    df = table()
    if out_path is not None:
        write_markers_csv(out_path, df)
    return df
