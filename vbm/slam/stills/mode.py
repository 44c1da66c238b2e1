"""The stills mode as a whole: whether it runs (``wanted``), registering the stills (``register_frames``),
whether its result replaces tracking's (``choose``), and the run folder's data from its model
(``stills_run_data``). The package docstring (``vbm.slam.stills``) says what the mode is for and how it works."""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from vbm.slam.stills.checks import check_models
from vbm.slam.stills.features import StillsFeatures, still_features
from vbm.slam.stills.mapping import camera_to_world, map_database
from vbm.slam.stills.matching import colmap_camera, match_and_verify, still_name
from vbm.slam.stills.merge import merge_all
from vbm.slam.stills.scale import scale_models


def wanted(rate_hz: float | None, n_frames: int, main_posed: int, cfg: dict[str, Any]) -> tuple[bool, str]:
    """Whether the stills mode should run: (yes/no, the reason, for run.json)."""
    if not bool(cfg["enabled"]):
        return False, "switched off (stills.enabled)"
    if n_frames < 3:
        return False, f"{n_frames} frames"
    if rate_hz is None or not np.isfinite(rate_hz):
        return False, "no frame rate"
    if rate_hz > float(cfg["max_rate_hz"]):
        return False, f"{rate_hz:.3g} frames/s: above stills.max_rate_hz ({float(cfg['max_rate_hz']):g})"
    frac = main_posed / n_frames
    if frac >= float(cfg["min_main_fraction"]):
        return False, f"tracking's main map posed {100 * frac:.1f} % of the frames (>= stills.min_main_fraction)"
    return True, (f"{rate_hz:.3g} frames/s and tracking's main map posed {main_posed} of {n_frames} frames "
                  f"({100 * frac:.1f} % < {100 * float(cfg['min_main_fraction']):g} %)")


def frame_rate(timestamps: np.ndarray) -> float | None:
    """Frames per second of real time: the median step between consecutive frames' times."""
    t = np.asarray(timestamps, float)
    t = t[np.isfinite(t)]
    if len(t) < 2:
        return None
    dt = float(np.median(np.diff(t)))
    return 1.0 / dt if dt > 0 else None


@dataclass
class StillsModel:
    """What the mapper registered: per posed frame its pose and model, and the largest model's points.

    ``frames`` [n] frame indices, ``T_wc`` [n,4,4] camera-to-world (each model in its own frame
    and scale), ``model`` [n] 0 = the largest; ``points_*`` the largest model's points and
    ``observations`` {frame index: (point indices, normalised undistorted coordinates [M,2])}.
    """

    frames: np.ndarray
    T_wc: np.ndarray
    model: np.ndarray
    n_observed: np.ndarray
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    points_error: np.ndarray
    points_n_obs: np.ndarray
    observations: dict[int, tuple[np.ndarray, np.ndarray]]
    other_points: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


def register(stills: list[StillsFeatures], cam: Any, fe: Any, cfg: dict[str, Any],
             workdir: str | Path | None = None, altitude_depth: float | None = None,
             markers: bool = False) -> StillsModel:
    """Match, verify and register ``stills`` with pycolmap's incremental mapper; ``cam`` is the
    tracking camera (processing size), ``fe`` the front end (its ``normalize`` gives the
    observations' normalised coordinates). With ``altitude_depth`` (m: the altitude less the flat
    port's axial offset) or ``markers`` (the stills' ``fiducials``) the models kept are made metric
    (``scale.scale_models``; its records in ``info["scale"]``)."""
    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="vbm_stills_", dir=workdir) as tmp:
        db_path = Path(tmp) / "database.db"
        pair_inliers, counts, image_ids = match_and_verify(stills, colmap_camera(cam), cfg, db_path)
        t_match, c_match = time.perf_counter() - t0, time.process_time() - c0
        models = map_database(db_path, tmp, cfg)
        models, checks = check_models(models, stills, pair_inliers, cam, fe, cfg)
        models, merges = merge_all(models, db_path, image_ids, pair_inliers, cfg)
        scaled = scale_models(models, stills, fe, altitude_depth, markers)
    return model_from_reconstructions(models, stills, {**counts, **checks, "merges": merges, "scale": scaled}, fe,
                                      t0, c0, t_match, c_match)


def model_from_reconstructions(models: list[Any], stills: list[StillsFeatures], counts: dict[str, Any], fe: Any,
                               t0: float, c0: float, t_match: float, c_match: float) -> StillsModel:
    """The reconstructions kept (largest first) as a ``StillsModel``; ``counts`` go to its info."""
    by_name = {still_name(s.index): k for k, s in enumerate(stills)}
    frames, T_wc, model, n_obs_frame = [], [], [], []
    main_pts = None
    observations: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    other: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
    seen: set[int] = set()
    sizes = []
    for m_i, rec in enumerate(models):
        pids = np.array(sorted(rec.points3D.keys()), np.int64)
        row_of = {int(p): r for r, p in enumerate(pids.tolist())}
        xyz = np.array([rec.points3D[int(p)].xyz for p in pids]).reshape(-1, 3)
        err = np.array([rec.points3D[int(p)].error for p in pids], float)
        nob = np.array([rec.points3D[int(p)].track.length() for p in pids], np.int64)
        rgb = np.full((len(pids), 3), 128, np.uint8)
        n_here = 0
        for im in rec.images.values():
            if not im.has_pose or im.name not in by_name:
                continue
            k = by_name[im.name]
            if k in seen:          # a still in two models (their overlap): the larger keeps it
                continue
            seen.add(k)
            n_here += 1
            Twc = camera_to_world(im)
            p2 = [(j, int(p.point3D_id)) for j, p in enumerate(im.points2D) if p.has_point3D()]
            kp = np.array([j for j, _ in p2], np.int64)
            rows = np.array([row_of[p] for _, p in p2], np.int64)
            if len(kp):
                rgb[rows] = stills[k].rgb[kp]
            frames.append(stills[k].index)
            T_wc.append(Twc)
            model.append(m_i)
            n_obs_frame.append(len(kp))
            if m_i == 0:
                xn = fe.normalize(stills[k].px[kp]) if len(kp) else np.zeros((0, 2))
                observations[stills[k].index] = (rows, xn)
        sizes.append(n_here)
        if m_i == 0:
            main_pts = (xyz, rgb, err, nob)
        else:
            other[m_i] = (xyz, rgb, err, nob)
    if main_pts is None:
        main_pts = (np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros(0, np.int64))
    order = np.argsort(np.array(frames, np.int64), kind="stable")
    info = {"stills": len(stills), **counts, "models": sizes, "registered": int(sum(sizes)),
            "mean_keypoints": round(float(np.mean([len(s.px) for s in stills])), 1) if stills else 0.0,
            "match_wall_s": round(t_match, 2), "match_cpu_s": round(c_match, 2),
            "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2)}
    return StillsModel(np.array(frames, np.int64)[order], np.array(T_wc, float).reshape(-1, 4, 4)[order],
                       np.array(model, np.int64)[order], np.array(n_obs_frame, np.int64)[order],
                       *main_pts, observations, other, info)


def register_frames(frames: Iterable[Any], cam: Any, fe: Any, cfg: dict[str, Any],
                    workdir: str | Path | None = None, altitude_depth: float | None = None,
                    detector: Any = None) -> StillsModel:
    """``register`` over decoded frames (``.index``, ``.timestamp``, ``.image``: a FrameReader pass);
    with a fiducial ``detector`` (``--scale-markers``) each still's fiducials scale the models."""
    t0, c0 = time.perf_counter(), time.process_time()
    stills = [still_features(fr.index, fr.timestamp, fr.image, fe, cfg, detector) for fr in frames]
    t_feat, c_feat = time.perf_counter() - t0, time.process_time() - c0
    out = register(stills, cam, fe, cfg, workdir, altitude_depth, detector is not None)
    out.info.update({"features_wall_s": round(t_feat, 2), "features_cpu_s": round(c_feat, 2)})
    return out


def maps_posed(slam: Any) -> dict[int, int]:
    """Frames tracking posed in each of its maps (segment label -> frames), after registration."""
    segs: dict[int, int] = {}
    cache: dict[int, Any] = {}
    for r in slam.records:
        if r.T_c_ref is None or r.ref_kf < 0:
            continue
        if r.ref_kf not in cache:
            cache[r.ref_kf] = slam.keyframe_pose(r.ref_kf)
        kp = cache[r.ref_kf]
        if kp is not None:
            segs[kp[1]] = segs.get(kp[1], 0) + 1
    return segs


def choose(tracked: list[int], models: list[int], min_size: int) -> tuple[bool, str]:
    """Whether the stills mode's models replace tracking's maps: (yes/no, why, for run.json).

    ``tracked`` and ``models``: frames posed per map / per model. Both are counted alike, over the
    maps or models of at least ``min_size`` frames (the SfM discards smaller models; a 2-frame map
    is no map either), and the SfM replaces tracking only when it is at least as good on both counts
    and better on one of them: more frames posed in all, and a largest model no smaller than
    tracking's main map (or as many frames and a larger largest model). Frame counts alone, largest
    map against largest model, traded a tracked survey's main map for a less accurate SfM model that
    held more frames while posing fewer frames in all (the 1 fps reef survey: 187 of 281 frames in
    tracking's main map at 0.094 % of the path, every frame posed in 9 maps; the SfM's largest model
    246 at 0.60 %, 260 posed in 5). Tracking keeps the ties: its frames are refined against the final
    map, and where they are in several maps each one is the tracked map (and the atlas can join
    them). Where tracking fails (stills under moving light: its maps of 2-7 frames) the SfM
    dominates on both counts and is kept."""
    t = sorted((int(n) for n in tracked if int(n) >= min_size), reverse=True)
    s = sorted((int(n) for n in models if int(n) >= min_size), reverse=True)
    t_all, s_all = sum(t), sum(s)
    t_main, s_main = (t[0] if t else 0), (s[0] if s else 0)
    counts = (f"the SfM {s_all} frames in {len(s)} models (largest {s_main}), tracking {t_all} in {len(t)} maps "
              f"(main {t_main}), counting maps / models of >= {min_size} frames")
    if (s_all > t_all and s_main >= t_main) or (s_all == t_all and s_main > t_main):
        return True, f"the SfM model: {counts}"
    if s_all <= t_all:
        return False, f"tracking's maps: they pose at least as many frames ({counts})"
    return False, f"tracking's maps: its main map is larger than the SfM's largest model ({counts})"


def stills_run_data(slam: Any, model: StillsModel, cam: Any) -> tuple[Any, dict[str, int]]:
    """The run folder's contents from the stills model: every tracked frame keeps its row (a pose
    where the mapper registered it, else ``lost``), model k is segment k, every registered still of
    the largest model a keyframe. ``cam``: the tracking camera at the input's size (COLMAP's
    PINHOLE camera and the observations' pixels)."""
    from vbm.io.run_outputs import MapCloud, RunData
    recs = slam.records
    N = len(recs)
    index = np.array([r.index for r in recs], np.int64)
    row_of = {int(f): i for i, f in enumerate(index.tolist())}
    T_wc = np.full((N, 4, 4), np.nan)
    seg = np.full(N, -1, np.int64)
    inl = np.full(N, np.nan)
    rows = np.array([row_of[int(f)] for f in model.frames.tolist()], np.int64)
    T_wc[rows] = model.T_wc
    seg[rows] = model.model
    inl[rows] = model.n_observed
    posed = seg >= 0
    states = ["tracked" if p else "lost" for p in posed]
    main = model.model == 0
    kf_frames = model.frames[main]
    f = np.array([cam.fx, cam.fy])
    c = np.array([cam.cx, cam.cy])
    obs = {k: (model.observations[int(fr)][0], model.observations[int(fr)][1] * f + c)
           for k, fr in enumerate(kf_frames.tolist())}
    timestamps = np.array([r.timestamp for r in recs], float)
    others = {int(k): MapCloud(v[0], v[1], v[3], v[2]) for k, v in model.other_points.items()}
    segments = []
    for k in sorted(set(model.model.tolist())):
        fr = model.frames[model.model == k]
        n_pts = len(model.points_xyz) if k == 0 else len(model.other_points[k][0])
        segments.append({"segment": int(k), "posed_frames": len(fr), "keyframes": len(fr) if k == 0 else 0,
                         "map_points": n_pts, "first_frame": int(fr[0]), "last_frame": int(fr[-1]),
                         "merged_maps": []})
    data = RunData(
        frames=index, timestamps=timestamps, T_wc=T_wc, states=states, keyframe=np.isin(index, kf_frames),
        inliers=inl, kf_ids=np.arange(len(kf_frames), dtype=np.int64), kf_frames=kf_frames,
        kf_timestamps=timestamps[rows[main]], kf_T_wc=model.T_wc[main],
        points_xyz=model.points_xyz, points_rgb=model.points_rgb, points_n_obs=model.points_n_obs,
        points_error=model.points_error, kf_observations=obs,
        colmap_camera=("PINHOLE", cam.width, cam.height, [cam.fx, cam.fy, cam.cx, cam.cy]),
        segment=seg, segment_maps=others,
        info={"segments": segments, "merges": [], "twin_keyframes_fused": [],
              "segments_note": "stills mode: segment k is the SfM's k-th largest model (0: keyframes.csv, map.ply, "
                               "colmap/ and trajectory.tum); every other model keeps its own world frame and scale in "
                               "trajectory_segment_<k>.tum and map_segment_<k>.ply"})
    counts = {"posed": int(posed.sum()), "keyframes": len(kf_frames), "map_points": len(model.points_xyz),
              **{s: states.count(s) for s in ("tracked", "lost", "relocalized", "initializing")}}
    return data, counts
