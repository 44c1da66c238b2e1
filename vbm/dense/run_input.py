"""What `vbm map` needs from a run folder: the camera, the video, every posed frame and the keyframes.

The run folder does not store images, so the keyframes (and the frames they are matched with)
are decoded again from the video that ``run.json`` names (``source``, ``range``); the camera
file is the one ``run.json`` names, checked against the sha256 it recorded so that a map is
never made with a camera other than the one that tracked the run. Relative paths in run.json
were relative to the working folder of ``vbm track``; they are tried from the current folder,
then from the run folder and its parents.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vbm.camera.base import CameraModel
from vbm.errors import DataError, InputError


@dataclass
class RunInput:
    """The parts of a run folder the dense stage uses (poses camera-to-world, run frame)."""

    run_dir: Path
    info: dict[str, Any]
    camera: CameraModel
    camera_path: Path
    video: Path | list[Path]     # one file / folder / glob / bag, or the chapter files of one dive
    frames: np.ndarray           # [N] video frame index of every posed frame (main segment)
    timestamps: np.ndarray       # [N] s
    T_wc: np.ndarray             # [N,4,4]
    kf_frames: np.ndarray        # [K] video frame index of each keyframe
    points: np.ndarray           # [P,3] sparse map (map_filtered.ply, else map.ply)
    kf_points: dict[int, np.ndarray]   # keyframe frame index -> indices into ``points`` it observes (if known)
    metric: bool                 # run.json says the run is metric (stereo / known scale)
    topic: str | None = None     # the image topic of a ROS bag input

    @property
    def video_text(self) -> str:
        """The input as one string, for messages and map.json."""
        return str(self.video) if isinstance(self.video, Path) else " + ".join(str(v) for v in self.video)

    def pose_of(self, frame: int) -> np.ndarray:
        """T_wc of a posed video frame."""
        i = int(np.searchsorted(self.frames, frame))
        if i >= len(self.frames) or self.frames[i] != frame:
            raise KeyError(frame)
        return self.T_wc[i]


def _resolve(name: str | None, run_dir: Path, what: str, field: str) -> Path:
    if not name:
        raise InputError(f"run.json does not name the {what}; give it with --{field}", path=run_dir / "run.json",
                         field=field)
    p = Path(name)
    candidates = [p] if p.is_absolute() else [Path.cwd() / p, run_dir / p] + [q / p for q in run_dir.resolve().parents]
    for c in candidates:
        if c.exists():
            return c
    raise InputError(f"the {what} that run.json names ({name}) is not found from here; give it with --{field}",
                     path=run_dir / "run.json", field=field)


def _colmap_observations(run_dir: Path, kf_frames: np.ndarray, n_points: int) -> dict[int, np.ndarray]:
    """Sparse point indices seen by each keyframe, from colmap/images.txt (POINT3D_ID is index + 1)."""
    path = run_dir / "colmap" / "images.txt"
    out: dict[int, np.ndarray] = {}
    if not path.is_file():
        return out
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    for head, obs in zip(lines[0::2], lines[1::2]):
        parts = head.split()
        if len(parts) < 10:
            continue
        name = parts[9]
        try:
            frame = int(name.split("_")[1].split(".")[0])
        except (IndexError, ValueError):
            continue
        vals = np.array(obs.split(), dtype=float).reshape(-1, 3) if obs.strip() else np.zeros((0, 3))
        ids = vals[:, 2].astype(np.int64) - 1
        out[frame] = ids[(ids >= 0) & (ids < n_points)]
    return out


def load_run(run_dir: str | Path, camera: str | Path | None = None, video: str | Path | None = None) -> RunInput:
    """Read ``run_dir`` (trajectory.csv, keyframes.csv, map ply, run.json) and find its camera and video."""
    from vbm.io.camera_file import camera_file_hash, load_camera
    from vbm.io.ply import read_point_cloud
    from vbm.io.trajectory import read_trajectory_table
    from vbm.geometry.quaternion import quat_to_matrix

    run = Path(run_dir)
    if not run.is_dir():
        raise InputError("not a run folder (expected the output folder of vbm track)", path=run)
    rj = run / "run.json"
    if not rj.is_file():
        raise InputError("run folder has no run.json (the run did not finish, or this is not a run folder)", path=run)
    try:
        info = json.loads(rj.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"not valid JSON ({err.msg}, line {err.lineno})", path=rj) from None
    cam_info = info.get("camera") or {}
    cam_path = Path(camera) if camera else _resolve(cam_info.get("file"), run, "camera file", "camera")
    if not cam_path.is_file():
        raise InputError("camera file not found", path=cam_path, field="camera")
    recorded = cam_info.get("sha256")
    if camera is None and recorded and camera_file_hash(cam_path) != recorded:
        raise InputError("this camera file differs from the one the run was tracked with (sha256 in run.json); "
                         "give the right one with --camera", path=cam_path, field="camera")
    cam = load_camera(cam_path)
    inp = info.get("input") if isinstance(info.get("input"), dict) else {}
    chapters = inp.get("files") if isinstance(inp.get("files"), list) else []
    vid: Path | list[Path]
    if video:
        vid = Path(video)
        if not vid.exists():
            raise InputError("video not found", path=vid, field="video")
    elif not info.get("source") and chapters:   # a dive tracked from several chapter files
        try:
            vid = [_resolve(str(c["file"]), run, "video", "video") for c in chapters]
        except (KeyError, TypeError):
            raise InputError("run.json's input.files is not a list of {file: ...}; give the video with --video",
                             path=rj, field="video") from None
    else:
        vid = _resolve(info.get("source"), run, "video", "video")
    topic = inp.get("topic") if isinstance(inp.get("topic"), str) else None

    table = read_trajectory_table(run / "trajectory.csv")
    if "segment" in table.columns:
        table = table[table["segment"].fillna(0).astype(int) == 0]
    vals = table[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(float)
    posed = np.all(np.isfinite(vals), axis=1)
    if posed.sum() < 2:
        raise DataError("the run has fewer than 2 posed frames: nothing to map", path=run / "trajectory.csv")
    frames = table["frame"].to_numpy(np.int64)[posed]
    order = np.argsort(frames, kind="stable")
    frames, vals = frames[order], vals[posed][order]
    T = np.tile(np.eye(4), (len(frames), 1, 1))
    T[:, :3, :3] = quat_to_matrix(vals[:, 3:])
    T[:, :3, 3] = vals[:, :3]
    ts = table["timestamp"].to_numpy(float)[posed][order]

    kf_path = run / "keyframes.csv"
    if kf_path.is_file():
        import pandas as pd
        kf_frames = pd.read_csv(kf_path)["frame"].to_numpy(np.int64)
    else:
        kf_frames = table["frame"].to_numpy(np.int64)[table["keyframe"].fillna(0).astype(bool).to_numpy()]
    kf_frames = np.array(sorted(set(kf_frames.tolist()) & set(frames.tolist())), np.int64)
    if len(kf_frames) == 0:
        raise DataError("the run has no posed keyframes", path=run)
    ply = run / "map_filtered.ply" if (run / "map_filtered.ply").is_file() else run / "map.ply"
    points = read_point_cloud(ply)[0] if ply.is_file() else np.zeros((0, 3))
    kf_points = _colmap_observations(run, kf_frames, len(points)) if ply.name == "map.ply" else {}
    if not kf_points and (run / "map.ply").is_file():
        # colmap/ point ids index map.ply; use it for the per-keyframe depth range
        full = read_point_cloud(run / "map.ply")[0]
        obs = _colmap_observations(run, kf_frames, len(full))
        if obs:
            points, kf_points = full, obs
    metric = bool(info.get("metric", False)) or str(info.get("scale", "")).startswith("metric")
    return RunInput(run, info, cam, cam_path, vid, frames, ts, T, kf_frames, np.asarray(points, float), kf_points,
                    metric, topic)
