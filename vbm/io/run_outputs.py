"""The run folder of ``vbm track`` (both the feature tracker and the stereo tracker write it).

Call :func:`write_run_folder` with a :class:`RunData`; it writes, each file atomically:

- ``trajectory.csv`` — one row per input frame (DESIGN.md columns; empty pose where none),
  ``segment`` the map each pose belongs to (0 the main map, others their own world frames),
- ``trajectory.tum`` — only frames with a pose in the main map (segment 0), for evo and the TUM tools,
- ``trajectory_segment_<k>.tum``, ``map_segment_<k>.ply`` — the same for each other map ``k``
  that never merged with the main one (its own world frame and scale),
- ``keyframes.csv`` — ``keyframe,frame,timestamp,x,y,z,qx,qy,qz,qw,n_points``,
- ``map.ply`` — x y z, red green blue, ``n_observations``, ``reprojection_error`` (px),
- ``map_filtered.ply`` — the same after dropping weakly observed points and Open3D's
  statistical outlier removal (the seed paper's clouds were full of depth spikes),
- ``colmap/cameras.txt, images.txt, points3D.txt`` — the keyframe map for COLMAP/OpenMVS,
- ``run.json`` — settings, versions, per-stage timings, frame counts, camera file hash, notes.

A stereo tracker fills the same fields (a metric map; ``colmap_camera`` may be the left camera).
"""
from __future__ import annotations

import io
import json
import os
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from vbm.geometry.quaternion import matrix_to_quat
from vbm.io.atomic import atomic_write_text
from vbm.io.colmap_images import image_name
from vbm.io.numeric_csv import save_numeric_csv
from vbm.io.ply import write_point_cloud
from vbm.io.trajectory import Trajectory, trajectory_table, write_trajectory_csv, write_tum


@dataclass
class RunData:
    """Everything a run folder holds. Arrays per frame have length N, per keyframe K, per point P.

    ``T_wc`` [N,4,4] is camera-to-world with NaN for frames without a pose. ``kf_observations``
    maps a keyframe index (0..K-1, position in the keyframe arrays) to (point indices into the
    point arrays [M], undistorted pixel coordinates [M,2] of the ``colmap_camera``).
    ``colmap_camera`` is ``(model, width, height, params)`` as COLMAP writes it, e.g.
    ``("PINHOLE", 640, 480, [fx, fy, cx, cy])``.
    ``segment`` [N] names the map of each posed frame (0 = the main map, the one the keyframe,
    point and COLMAP arrays describe; None = all 0); ``segment_maps`` holds the point clouds of
    the other maps by segment number. ``colmap_kf_T_wc`` [K,4,4], when set, are the
    keyframe poses of the colmap camera's own centre, if it differs from the camera the poses
    describe (a flat port's central model, whose centre is shifted along the axis).
    """

    frames: np.ndarray
    timestamps: np.ndarray
    T_wc: np.ndarray
    states: list[str]
    keyframe: np.ndarray
    inliers: np.ndarray
    kf_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    kf_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    kf_timestamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kf_T_wc: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    points_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    points_n_obs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    points_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kf_observations: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    colmap_camera: tuple[str, int, int, list[float]] | None = None
    segment: np.ndarray | None = None
    segment_maps: dict[int, "MapCloud"] = field(default_factory=dict)
    colmap_kf_T_wc: np.ndarray | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    # writes the keyframes' undistorted images (the COLMAP camera's) into a folder: (folder,
    # keyframe frame numbers) -> file names written; None = images.txt names images not written
    colmap_images: Callable[[Path, np.ndarray], list[str]] | None = None
    # a tracker's own files (e.g. RT-3DP's rig_trajectory.csv, map2d.png), written into the
    # staging folder with the rest: folder -> {name relative to it: path}
    extra_files: Callable[[Path], dict[str, Path]] | None = None


@dataclass
class MapCloud:
    """The points of one map: xyz [P,3], rgb [P,3] uint8, observation counts and mean reprojection error (px)."""

    xyz: np.ndarray
    rgb: np.ndarray
    n_obs: np.ndarray
    error: np.ndarray


def versions() -> dict[str, str]:
    """Versions of vbm, Python and the numerical dependencies, for run.json."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in ("vbm", "numpy", "cv2", "scipy", "pandas", "open3d"):
        mod = sys.modules.get(name)
        if mod is None and name != "open3d":
            try:
                mod = __import__(name)
            except ImportError:
                continue
        if mod is not None:
            out[name if name != "cv2" else "opencv"] = str(getattr(mod, "__version__", "?"))
    pc = sys.modules.get("pycolmap")
    if pc is not None:
        out["pycolmap"] = str(getattr(pc, "__version__", "?"))
    return out


def _keyframes_table(d: RunData) -> pd.DataFrame:
    K = len(d.kf_ids)
    T = np.asarray(d.kf_T_wc, float).reshape(K, 4, 4)
    q = matrix_to_quat(T[:, :3, :3]) if K else np.zeros((0, 4))
    n_pts = np.array([len(d.kf_observations.get(i, (np.zeros(0),))[0]) for i in range(K)], np.int64)
    return pd.DataFrame({"keyframe": np.asarray(d.kf_ids, np.int64), "frame": np.asarray(d.kf_frames, np.int64),
                         "timestamp": np.asarray(d.kf_timestamps, float),
                         "x": T[:, 0, 3], "y": T[:, 1, 3], "z": T[:, 2, 3],
                         "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3], "n_points": n_pts})


def statistical_outliers(xyz: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Boolean inlier mask by statistical outlier removal, Open3D's definition.

    For each point, the mean distance to its ``neighbors`` nearest neighbours; a point is kept
    when that mean is at most (mean + std_ratio · std) over all points — as
    ``open3d.geometry.PointCloud.remove_statistical_outlier``, with scipy's k-d tree instead of
    importing Open3D (seconds of start-up for a few milliseconds of work).
    """
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n <= neighbors:
        return np.ones(n, bool)
    d, _ = cKDTree(xyz).query(xyz, k=neighbors + 1)   # the first neighbour is the point itself
    mean_d = d[:, 1:].mean(axis=1)
    mu, sd = mean_d.mean(), mean_d.std(ddof=1)
    return mean_d <= mu + std_ratio * sd


def filter_map(xyz: np.ndarray, n_obs: np.ndarray, min_observations: int, neighbors: int,
               std_ratio: float) -> np.ndarray:
    """Indices of points kept by the observation-count filter and statistical outlier removal."""
    keep = np.flatnonzero(np.asarray(n_obs) >= min_observations)
    keep = keep[np.all(np.isfinite(xyz[keep]), axis=1)]
    return keep[statistical_outliers(xyz[keep], int(neighbors), float(std_ratio))]


def _colmap_texts(d: RunData) -> tuple[str, str, str]:
    model, w, h, params = d.colmap_camera
    cams = ("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: 1\n1 {model} {int(w)} {int(h)} " + " ".join(repr(float(p)) for p in params) + "\n")
    K = len(d.kf_ids)
    T = np.asarray(d.kf_T_wc if d.colmap_kf_T_wc is None else d.colmap_kf_T_wc, float).reshape(K, 4, 4)
    img = io.StringIO()
    img.write("# Image list with two lines of data per image:\n"
              "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
              f"# Number of images: {K}\n")
    tracks: dict[int, list[tuple[int, int]]] = {}
    for i in range(K):
        Rcw = T[i, :3, :3].T
        tcw = -Rcw @ T[i, :3, 3]
        q = [float(v) for v in matrix_to_quat(Rcw[None])[0]]
        tcw = [float(v) for v in tcw]
        img.write(f"{i + 1} {q[3]!r} {q[0]!r} {q[1]!r} {q[2]!r} {tcw[0]!r} {tcw[1]!r} {tcw[2]!r} 1 "
                  f"{image_name(d.kf_frames[i])}\n")
        pidx, uv = d.kf_observations.get(i, (np.zeros(0, np.int64), np.zeros((0, 2))))
        if len(pidx):
            rows = np.column_stack([uv, pidx + 1])
            img.write(" ".join(f"{u:.3f} {v:.3f} {int(p)}" for u, v, p in rows.tolist()))
            for j, p in enumerate(pidx.tolist()):
                tracks.setdefault(p, []).append((i + 1, j))
        img.write("\n")
    pts = io.StringIO()
    P = len(d.points_xyz)
    pts.write("# 3D point list with one line of data per point:\n"
              "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
              f"# Number of points: {P}\n")
    for p in range(P):
        x, y, z = (float(v) for v in d.points_xyz[p])
        r, g, b = (int(v) for v in d.points_rgb[p])
        tr = " ".join(f"{a} {b_}" for a, b_ in tracks.get(p, []))
        pts.write(f"{p + 1} {x!r} {y!r} {z!r} {r} {g} {b} {float(d.points_error[p]):.4f} {tr}\n")
    return cams, img.getvalue(), pts.getvalue()


def write_run_folder(out_dir: str | Path, d: RunData, sor_neighbors: int = 20, sor_std_ratio: float = 2.0,
                     min_observations: int = 3) -> dict[str, Path]:
    """Write the whole run folder (see module docstring); returns {name: path}.

    The files are first written into a hidden staging folder inside ``out_dir``; only when all
    of them are complete are they moved into place (renames), ``run.json`` last — so a run
    that fails part-way (disk full, a second error) leaves the earlier run as it was, never a
    folder that mixes two runs, and the presence of ``run.json`` means every file is of the same
    run. An interrupted or failed run never replaces an earlier complete one: it is kept
    beside it in ``out_dir/interrupted/``. Files of the earlier run that this one does not
    write (e.g. ``colmap/``) are removed.
    """
    import shutil
    import tempfile

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".vbm-run-partial-", dir=out))
    try:
        staged = _write_files(stage, d, sor_neighbors, sor_std_ratio, min_observations)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    stopped_early = bool(d.info.get("interrupted")) or d.info.get("error") is not None
    if stopped_early and _is_complete_run(out / "run.json"):
        beside = out / "interrupted"
        shutil.rmtree(beside, ignore_errors=True)
        os.replace(stage, beside)
        return {name: beside / name for name in staged}
    old_files = _listed_files(out / "run.json")
    (out / "run.json").unlink(missing_ok=True)   # from here until the last rename: not a complete run
    for name in staged:
        if name != "run.json":
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / name, out / name)
    for name in old_files - set(staged):
        if ".." not in Path(name).parts:
            (out / name).unlink(missing_ok=True)
    os.replace(stage / "run.json", out / "run.json")
    shutil.rmtree(stage, ignore_errors=True)
    if not stopped_early:
        shutil.rmtree(out / "interrupted", ignore_errors=True)   # an older partial run is now stale
    return {name: out / name for name in staged}


def _is_complete_run(run_json: Path) -> bool:
    try:
        info = json.loads(run_json.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and not info.get("interrupted") and info.get("error") is None


def _listed_files(run_json: Path) -> set[str]:
    try:
        info = json.loads(run_json.read_text())
        return {str(f) for f in info.get("files", [])} if isinstance(info, dict) else set()
    except (OSError, ValueError, TypeError, AttributeError):
        return set()


def _write_files(out: Path, d: RunData, sor_neighbors: int, sor_std_ratio: float,
                 min_observations: int) -> list[str]:
    """Every run file into ``out`` (run.json last); returns their names relative to ``out``."""
    files: dict[str, Path] = {}
    T = np.asarray(d.T_wc, float).reshape(-1, 4, 4)
    posed = np.all(np.isfinite(T.reshape(len(T), 16)), axis=1)
    seg = np.zeros(len(T), np.int64) if d.segment is None else np.asarray(d.segment, np.int64).reshape(-1)
    table = trajectory_table(np.asarray(d.frames), np.asarray(d.timestamps), T, d.states,
                             np.asarray(d.keyframe, bool), np.asarray(d.inliers, float), seg)
    files["trajectory.csv"] = write_trajectory_csv(out / "trajectory.csv", table)
    ts, frames = np.asarray(d.timestamps, float), np.asarray(d.frames)
    segment_files: dict[int, list[str]] = {}
    for k in sorted(set(seg[posed].tolist()) | {0} | set(d.segment_maps)):
        sel = posed & (seg == k)
        name = "trajectory.tum" if k == 0 else f"trajectory_segment_{k}.tum"
        files[name] = write_tum(out / name, Trajectory.from_poses(ts[sel], T[sel], frames[sel]))
        if k != 0:
            segment_files[k] = [name]
        if k in d.segment_maps and k != 0:
            c = d.segment_maps[k]
            ply = f"map_segment_{k}.ply"
            files[ply] = write_point_cloud(out / ply, c.xyz, c.rgb,
                                           {"n_observations": np.asarray(c.n_obs, np.int32),
                                            "reprojection_error": np.asarray(c.error, np.float32)})
            segment_files[k].append(ply)
    kt = _keyframes_table(d)
    # fixed decimals, not "%.9g": 9 significant digits would cut a Unix (EXIF) timestamp to seconds
    files["keyframes.csv"] = save_numeric_csv(out / "keyframes.csv", list(kt.columns),
                                              [kt[c].to_numpy(float) for c in kt.columns],
                                              [0 if kt[c].dtype.kind in "iu" else 9 for c in kt.columns])
    attrs = {"n_observations": np.asarray(d.points_n_obs, np.int32),
             "reprojection_error": np.asarray(d.points_error, np.float32)}
    files["map.ply"] = write_point_cloud(out / "map.ply", d.points_xyz, d.points_rgb, attrs)
    keep = filter_map(d.points_xyz, d.points_n_obs, min_observations, sor_neighbors, sor_std_ratio)
    files["map_filtered.ply"] = write_point_cloud(out / "map_filtered.ply", d.points_xyz[keep], d.points_rgb[keep],
                                                  {k: v[keep] for k, v in attrs.items()})
    if d.colmap_camera is not None:
        cams, imgs, pts = _colmap_texts(d)
        files["colmap/cameras.txt"] = atomic_write_text(out / "colmap" / "cameras.txt", cams)
        files["colmap/images.txt"] = atomic_write_text(out / "colmap" / "images.txt", imgs)
        files["colmap/points3D.txt"] = atomic_write_text(out / "colmap" / "points3D.txt", pts)
        if d.colmap_images is not None and len(d.kf_frames):
            for name in d.colmap_images(out / "colmap" / "images", np.asarray(d.kf_frames, np.int64)):
                files[f"colmap/images/{name}"] = out / "colmap" / "images" / name
    if d.extra_files is not None:
        files.update(d.extra_files(out))
    states = pd.Series(d.states)
    counts = {"frames": int(len(d.frames)), "posed": int(posed.sum()), "posed_main_map": int((posed & (seg == 0)).sum()),
              **{s: int((states == s).sum()) for s in ("tracked", "lost", "relocalized", "initializing")},
              "keyframes": int(len(d.kf_ids)), "map_points": int(len(d.points_xyz)),
              "map_points_filtered": int(len(keep))}
    info = {"counts": counts, **d.info, "segment_files": segment_files, "settings": d.settings,
            "versions": versions(), "files": sorted(files)}
    files["run.json"] = atomic_write_text(out / "run.json", json.dumps(_jsonable(info), indent=2) + "\n")
    return list(files)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x
