"""The RT-3DP run folder: the same trajectory.csv / trajectory.tum / run.json as every vbm tracker,
plus keyframes.csv, map_filtered.ply, colmap/, rig_trajectory.csv (the paper's Σ_H poses), map2d.png (eq. 6–7) and map.ply. All atomic.

The shared files (trajectory.*, keyframes.csv, map.ply, map_filtered.ply, colmap/, run.json)
go through ``vbm.io.run_outputs.write_run_folder``, as for the feature tracker.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

import numpy as np
import pandas as pd

from vbm import __version__
from vbm.camera.rig import StereoRig
from vbm.io.atomic import atomic_write_text, write_image

if TYPE_CHECKING:  # pragma: no cover
    from vbm.stereo.result import StereoResult, TrackerSnapshot


def _rig_hash(rig: StereoRig) -> str:
    import hashlib
    return hashlib.sha256(json.dumps(rig.to_dict(), sort_keys=True).encode()).hexdigest()


def write_run(result: "StereoResult", tracker: "TrackerSnapshot", config: dict, rig: StereoRig,
              left_frames: Callable[[], Iterable[tuple[int, np.ndarray]]] | None = None) -> dict[str, str]:
    """Write every file of the run folder; returns {name: path}. run.json comes last (written = complete).

    ``left_frames`` (index, left image from the input's start) lets colmap/images/ hold the model
    frames that colmap/images.txt names, undistorted to its PINHOLE camera; without it (an input
    read once, or an interrupted run) that folder is not written and run.json says so.
    """
    from vbm.io.run_outputs import RunData, write_run_folder

    out = Path(result.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    keyframe = np.isin(result.frames, np.array(result.model_frames, dtype=int))
    # the paper's own frame: Σ_H (rig centre) in Σ_W = Σ_H of the first frame, (x, y, z, ε3)
    rig_tab = pd.DataFrame({"frame": result.frames, "timestamp": result.timestamps,
                            "x": result.phi_world[:, 0], "y": result.phi_world[:, 1], "z": result.phi_world[:, 2],
                            "e3": result.phi_world[:, 3], "fitness": result.fitness, "state": result.state,
                            "model_update": keyframe.astype(int)})
    mcfg = config["maps"]
    mosaic = None
    if tracker.map.n_models:
        mosaic = tracker.map.mosaic(float(mcfg["map2d_resolution_m"]), int(mcfg["map2d_margin_px"]),
                                    int(mcfg["max_side_px"]))
    map_origin = None if mosaic is None else mosaic[1].tolist()
    dense = tracker.dense.image(int(mcfg["map2d_margin_px"])) if tracker.dense is not None else None

    def own_files(folder: Path) -> dict[str, Path]:
        """RT-3DP's own files, staged with the shared ones (an interrupted re-run keeps the old run whole)."""
        own = {"rig_trajectory.csv": atomic_write_text(folder / "rig_trajectory.csv",
                                                       rig_tab.to_csv(index=False, na_rep="", lineterminator="\n"))}
        if mosaic is not None:
            own["map2d.png"] = write_image(folder / "map2d.png", mosaic[0])
        if dense is not None:
            own["map2d_dense.png"] = write_image(folder / "map2d_dense.png", dense[0])
        return own
    xyz_w, rgb, obs, _ = tracker.map.arrays()
    # map.ply lives in the run's world, the first left-camera frame (DESIGN.md)
    T_LH = tracker.T_LH
    xyz_l = xyz_w @ T_LH[:3, :3].T + T_LH[:3, 3]
    # keyframes = the frames where a model was made; their points are that model's grid
    frame_pos = {int(f): i for i, f in enumerate(result.frames)}
    kf_frames = np.array(result.model_frames, dtype=np.int64)
    kf_pos = np.array([frame_pos[int(f)] for f in kf_frames], dtype=np.int64)
    kf_obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    cam = rig.left
    if not cam.is_central and hasattr(cam, "central_approximation") and tracker.camera_distance_m is not None:
        # COLMAP needs a central camera: the flat port's best one at the seabed distance
        cam, _ = cam.central_approximation(tracker.camera_distance_m)
    K = getattr(cam, "K", None)
    first = 0
    for i, (n, px) in enumerate(zip(tracker.map.sizes, tracker.map.pixels)):
        uv = px
        if K is not None and hasattr(cam, "undistort"):
            xy = cam.undistort(px)
            uv = xy @ K[:2, :2].T + K[:2, 2]
        kf_obs[i] = (np.arange(first, first + n, dtype=np.int64), uv)
        first += n
    colmap_camera = ("PINHOLE", cam.width, cam.height, [cam.fx, cam.fy, cam.cx, cam.cy]) if K is not None else None
    n = len(result.frames)
    info = {
        "tracker": "rt3dp",
        "rig_sha256": _rig_hash(rig),
        "model_updates": len(result.model_frames),
        "timings_s": {k: round(v, 6) for k, v in result.timings.items()},
        "ms_per_frame": round(result.ms_per_frame, 3),
        "steady_ms_per_frame": round(result.steady_ms_per_frame, 3),
        "cpu_ms_per_frame": round(result.cpu_ms_per_frame, 3),
        "ga_evaluations": tracker.ga_evaluations,
        "model_depths_m": [round(d, 6) for d in result.depths],
        "frames_note": "trajectory.csv/.tum: left camera T_wc, world = first left-camera frame; "
                       "rig_trajectory.csv: rig centre Σ_H in Σ_W = Σ_H of the first frame (the paper's frames)",
        "map_note": "map.ply: the search-model points of every model update (n_observations = frames tracked "
                    "against that model); RT-3DP matches photometrically, so reprojection_error is not "
                    "defined and is written as 0",
        "T_left_hand": np.round(T_LH, 12).tolist(),
        "map2d": {"resolution_m": float(mcfg["map2d_resolution_m"]), "origin_xy_m": map_origin,
                  "frame": "Σ_W (rig centre of the first frame), x right, y down"},
        "map2d_dense": None if dense is None else {
            "resolution_m": tracker.dense.R, "origin_xy_m": dense[1].tolist(),
            "truncated": tracker.dense.truncated, "frame": "Σ_W, x right, y down"},
        "colmap_note": "PINHOLE camera of the left lens undistorted (a flat port: its central model at the "
                       "seabed distance); points2D are undistorted pixels; colmap/images/ holds the model frames "
                       "undistorted to that camera when the input could be read twice (not for an interrupted run "
                       "or maps.colmap_images: false)",
        "stopped_early": result.stopped_early,
        # an interrupted or failed run never replaces an earlier complete one (write_run_folder)
        "interrupted": bool(result.stopped_early) and result.stopped_early.startswith("KeyboardInterrupt"),
        "error": None if not result.stopped_early or result.stopped_early.startswith("KeyboardInterrupt")
        else result.stopped_early,
        "vbm_version": __version__,
    }
    d = RunData(frames=result.frames, timestamps=result.timestamps, T_wc=result.T_wc, states=list(result.state),
                keyframe=keyframe, inliers=np.full(n, np.nan), kf_ids=np.arange(len(kf_frames), dtype=np.int64),
                kf_frames=kf_frames, kf_timestamps=result.timestamps[kf_pos] if len(kf_pos) else np.zeros(0),
                kf_T_wc=result.T_wc[kf_pos] if len(kf_pos) else np.zeros((0, 4, 4)),
                points_xyz=xyz_l, points_rgb=rgb, points_n_obs=obs.astype(np.int64),
                points_error=np.zeros(len(xyz_l)), kf_observations=kf_obs, colmap_camera=colmap_camera,
                settings=config, info=info, extra_files=own_files)
    if colmap_camera is not None and left_frames is not None and hasattr(cam, "distort"):
        from vbm.io.colmap_images import keyframe_image_writer
        d.colmap_images = keyframe_image_writer(left_frames, cam)
    from vbm.interrupts import deferred_interrupts
    with deferred_interrupts():   # a second Ctrl-C (or SIGTERM) waits until run.json is written
        return {k: str(v) for k, v in write_run_folder(out, d).items()}


