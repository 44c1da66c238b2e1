"""The RT-3DP run folder: the same trajectory.csv / trajectory.tum / run.json as every vbm tracker,
plus rig_trajectory.csv (the paper's Σ_H poses), map2d.png (eq. 6–7) and map.ply. All atomic.

The shared run-folder writer ``vbm.io.run_outputs`` is used when it is there; until then the
same files are written with ``vbm.io.trajectory``'s writers directly.
"""
from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from vbm import __version__
from vbm.camera.rig import StereoRig
from vbm.io.atomic import atomic_write_text, write_image
from vbm.io.ply import write_point_cloud
from vbm.io.trajectory import Trajectory, trajectory_table, write_trajectory_csv, write_tum

if TYPE_CHECKING:  # pragma: no cover
    from vbm.stereo.tracker import RT3DPTracker, StereoResult


def _versions() -> dict[str, str]:
    import cv2
    import numba
    return {"vbm": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "numba": numba.__version__, "pandas": pd.__version__}


def _rig_hash(rig: StereoRig) -> str:
    import hashlib
    return hashlib.sha256(json.dumps(rig.to_dict(), sort_keys=True).encode()).hexdigest()


def write_run(result: "StereoResult", tracker: "RT3DPTracker", config: dict, rig: StereoRig) -> dict[str, str]:
    """Write every file of the run folder; returns {name: path}."""
    out = Path(result.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    keyframe = np.isin(result.frames, np.array(result.model_frames, dtype=int))
    table = trajectory_table(result.frames, result.timestamps, result.T_wc, result.state, keyframe=keyframe,
                             inliers=None)
    table["fitness"] = result.fitness
    ok = np.isfinite(result.T_wc[:, 0, 0])
    traj = Trajectory.from_poses(result.timestamps[ok], result.T_wc[ok], frames=result.frames[ok])
    run_outputs = _shared_writer()
    if run_outputs is not None:
        files.update(run_outputs(out, table, traj))
    else:
        files["trajectory.csv"] = str(write_trajectory_csv(out / "trajectory.csv", table))
        files["trajectory.tum"] = str(write_tum(out / "trajectory.tum", traj))
    # the paper's own frame: Σ_H (rig centre) in Σ_W = Σ_H of the first frame, (x, y, z, ε3)
    rig_tab = pd.DataFrame({"frame": result.frames, "timestamp": result.timestamps,
                            "x": result.phi_world[:, 0], "y": result.phi_world[:, 1], "z": result.phi_world[:, 2],
                            "e3": result.phi_world[:, 3], "fitness": result.fitness, "state": result.state,
                            "model_update": keyframe.astype(int)})
    files["rig_trajectory.csv"] = str(atomic_write_text(out / "rig_trajectory.csv",
                                                        rig_tab.to_csv(index=False, na_rep="", lineterminator="\n")))
    if tracker.map.n_models:
        img, origin = tracker.map.mosaic(float(config["maps"]["map2d_resolution_m"]),
                                         int(config["maps"]["map2d_margin_px"]))
        files["map2d.png"] = str(write_image(out / "map2d.png", img))
        xyz_w, rgb, obs, fitm = tracker.map.arrays()
        # map.ply lives in the run's world, the first left-camera frame (DESIGN.md)
        T_LH = tracker.geo.T_LH
        xyz_l = xyz_w @ T_LH[:3, :3].T + T_LH[:3, 3]
        files["map.ply"] = str(write_point_cloud(out / "map.ply", xyz_l, rgb,
                                                 {"observations": obs.astype(np.int32),
                                                  "fitness": fitm.astype(np.float32)},
                                                 comment="vbm rt3dp: search-model points, first left-camera frame"))
        map_origin = origin.tolist()
    else:
        map_origin = None
    n = len(result.frames)
    run = {
        "tracker": "rt3dp",
        "vbm_version": __version__,
        "versions": _versions(),
        "settings": config,
        "rig_sha256": _rig_hash(rig),
        "frames": {"total": n, "tracked": int(sum(s == "tracked" for s in result.state)),
                   "lost": int(sum(s == "lost" for s in result.state)),
                   "keyframes": len(result.model_frames), "model_updates": len(result.model_frames)},
        "timings_s": {k: round(v, 6) for k, v in result.timings.items()},
        "ms_per_frame": round(result.ms_per_frame, 3),
        "steady_ms_per_frame": round(result.steady_ms_per_frame, 3),
        "cpu_ms_per_frame": round(result.cpu_ms_per_frame, 3),
        "ga_evaluations": int(tracker.ga.evaluations),
        "model_depths_m": [round(d, 6) for d in result.depths],
        "frames_note": "trajectory.csv/.tum: left camera T_wc, world = first left-camera frame; "
                       "rig_trajectory.csv: rig centre Σ_H in Σ_W = Σ_H of the first frame (the paper's frames)",
        "T_left_hand": T_LH_list(tracker),
        "map2d": {"resolution_m": float(config["maps"]["map2d_resolution_m"]), "origin_xy_m": map_origin,
                  "frame": "Σ_W (rig centre of the first frame), x right, y down"},
        "stopped_early": result.stopped_early,
    }
    files["run.json"] = str(atomic_write_text(out / "run.json", json.dumps(run, indent=2, default=_json_default) + "\n"))
    return files


def T_LH_list(tracker: "RT3DPTracker") -> list[list[float]]:
    return np.round(tracker.geo.T_LH, 12).tolist()


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _shared_writer():
    """vbm.io.run_outputs' trajectory writer, when it has landed (same files as the feature tracker)."""
    try:
        from vbm.io import run_outputs  # noqa: F401
    except ImportError:
        return None
    fn = getattr(run_outputs, "write_trajectory_files", None)
    if fn is None:
        return None

    def call(out: Path, table: pd.DataFrame, traj: Trajectory) -> dict[str, str]:
        res = fn(out, table, traj)
        return {k: str(v) for k, v in res.items()} if isinstance(res, dict) else {}
    return call
