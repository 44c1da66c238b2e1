"""The map's frame from fiducials as ground control points (``vbm map --gcp markers_layout.yaml``).

Aligning the *trajectory* to marker-derived camera poses (``--align`` / ``--markers``) carries
every bias of those poses into the map through the lever arm between the camera and the seabed:
a camera-pose error of a millimetre in depth, seen obliquely, moves the whole orthomosaic
sideways. Photogrammetry places a map by its ground control points instead, and so does this:
each fiducial corner of the layout is detected in the posed frames, triangulated in the run's
frame from every view (least-squares intersection of the camera's rays — a flat port's exact
refracted rays), and the Sim(3) that takes the triangulated corners onto the layout's corners
(Umeyama) is the map's frame. Corners whose residual is an outlier are dropped and the fit
repeated; map.json reports the residuals (the "GCP RMSE" users know).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vbm.errors import DataError
from vbm.geometry.triangulation import intersect_rays


def _sample_frames(frames: np.ndarray, kf_frames: np.ndarray, n_max: int) -> np.ndarray:
    """The keyframes plus posed frames evenly spread between them, at most ``n_max`` in all."""
    extra = max(0, n_max - len(kf_frames))
    spread = frames[np.linspace(0, len(frames) - 1, min(extra, len(frames))).round().astype(int)] if extra else []
    return np.array(sorted(set(kf_frames.tolist()) | set(np.asarray(spread, np.int64).tolist())), np.int64)


def frame_from_gcps(run: Any, layout_path: str | Path, cfg: dict[str, Any] | None = None) -> tuple[Any, dict]:
    """(MapFrame of the Sim(3) map = S · run fitted to the layout's fiducial corners, report dict)."""
    from vbm.config import load_config
    from vbm.dense.frame import MapFrame
    from vbm.geometry.umeyama import umeyama_alignment
    from vbm.io.video import FrameReader
    from vbm.markers.detection import MarkerDetector
    from vbm.markers.layout import load_layout

    cfg = cfg or {}
    layout = load_layout(layout_path)
    detector = MarkerDetector(layout, load_config("markers").get("detection", {}))
    wanted = _sample_frames(run.frames, run.kf_frames, int(cfg.get("max_frames", 150)))
    want = set(wanted.tolist())
    cam = run.camera
    obs: dict[tuple[str, tuple[float, ...]], list[tuple[int, np.ndarray]]] = {}
    world: dict[tuple[str, tuple[float, ...]], np.ndarray] = {}
    for fr in FrameReader(run.video, start_frame=int(wanted.min()), end_frame=int(wanted.max()) + 1, topic=run.topic):
        if fr.index not in want:
            continue
        img = fr.image
        if (img.shape[1], img.shape[0]) != (cam.width, cam.height) and hasattr(cam, "resized"):
            cam = cam.resized(img.shape[1], img.shape[0])
        o = detector.detect(img)
        for label, start, n in o.groups:
            for i in range(start, start + n):
                key = (label, tuple(np.round(o.world_points[i], 7).tolist()))
                obs.setdefault(key, []).append((int(fr.index), o.image_points[i]))
                world[key] = o.world_points[i]
    min_views = int(cfg.get("min_views", 3))
    keys = [k for k, v in obs.items() if len(v) >= min_views]
    if len(keys) < 4:
        raise DataError(f"--gcp: only {len(keys)} fiducial corners of the layout were seen in {min_views} or more "
                        f"posed frames (need 4 not all in a line); the map cannot be placed by them",
                        path=str(layout_path))
    rays, used = [], []
    for k in keys:
        fr = np.array([f for f, _ in obs[k]], np.int64)
        px = np.array([p for _, p in obs[k]], float)
        o_c, d_c = cam.unproject(px)                 # camera frame, metres (a flat port: exact rays)
        ok = np.all(np.isfinite(o_c), axis=1) & np.all(np.isfinite(d_c), axis=1)
        if ok.sum() < min_views:
            continue
        T = np.stack([run.pose_of(int(f)) for f in fr[ok]])
        rays.append((T, np.asarray(o_c, float)[ok], np.asarray(d_c, float)[ok]))
        used.append(k)
    keys = used
    if len(keys) < 4:
        raise DataError(f"--gcp: only {len(keys)} fiducial corners have {min_views} valid rays", path=str(layout_path))
    W = np.array([world[k] for k in keys])
    keep = np.ones(len(keys), bool)
    units_per_metre = 0.0            # ray origins are metres off the lens: unknown in run units at first
    S = np.eye(4)
    for _ in range(int(cfg.get("iterations", 4))):
        X = np.array([intersect_rays(T[:, :3, 3] + np.einsum("nij,nj->ni", T[:, :3, :3], units_per_metre * o),
                                     np.einsum("nij,nj->ni", T[:, :3, :3], d)) for T, o, d in rays])
        R, t, c = umeyama_alignment(X[keep], W[keep], names=("triangulated corners", "layout corners"))
        S = np.eye(4)
        S[:3, :3], S[:3, 3] = c * R, t
        res = np.linalg.norm(X @ S[:3, :3].T + S[:3, 3] - W, axis=1)
        med = float(np.median(res[keep]))
        keep = res <= max(float(cfg.get("outlier_factor", 3.0)) * med, 1e-6)
        if keep.sum() < 4:
            keep = res <= np.sort(res)[3]
        units_per_metre = 1.0 / c
    labels = sorted({k[0] for k, ok in zip(keys, keep) if ok})
    if len(labels) < int(cfg.get("min_fiducials", 3)):
        raise DataError(f"--gcp: only {len(labels)} fiducial(s) of the layout ({', '.join(labels)}) were seen in "
                        f"{min_views} or more posed frames; one or two markers cannot hold a map level over its "
                        f"extent (need {int(cfg.get('min_fiducials', 3))}): place it with --align or --markers",
                        path=str(layout_path))
    report = {"layout": str(layout_path), "frames_searched": int(len(wanted)), "corners": int(len(keys)),
              "corners_used": int(keep.sum()), "fiducials": labels,
              "residual_rms_m": float(np.sqrt(np.mean(res[keep] ** 2))), "residual_max_m": float(res[keep].max()),
              "residual_rms_all_m": float(np.sqrt(np.mean(res ** 2))), "min_views": min_views}
    source = (f"{len(labels)} fiducials of {Path(layout_path).name} as ground control points "
              f"({int(keep.sum())} corners, RMS {1000 * report['residual_rms_m']:.2f} mm)")
    return MapFrame(S, "markers", True, source), report
