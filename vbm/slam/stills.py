"""Stills mode: low-rate input that frame-to-frame tracking poses too little of, registered by SfM.

Photo-mode stills 0.5-2 s apart over a tiled pool floor under moving caustics are the case this
is for: the light nets change completely between stills, so ORB corners (mostly the light's) match
at chance and KLT cannot follow; tracking leaves such a sequence in 2-7-frame maps (README,
2026-12-18 (pool)). SIFT on the illumination-normalised image (``Frontend.normalise_illumination``:
the grey image over its local mean) matches the floor itself (81-99 % right on the pool proxy).
Each still is matched to the ``neighbours`` stills after it in time (a diver's stills overlap
with several of their successors), every pair geometrically verified
(``pycolmap.estimate_calibrated_two_view_geometry``: essential / homography RANSAC with the
camera known), and the stills are registered by COLMAP's incremental mapper (pycolmap: PnP of each
next image against the model's tracks, triangulation, local and global BA, retriangulation) with
the tracking camera's intrinsics fixed. Each reconstruction becomes a segment of the run, the
largest segment 0 (as the atlas's maps).

It runs only after tracking, on recorded input whose frame rate is at most ``max_rate_hz`` and of
which tracking's main map posed less than ``min_main_fraction`` (``wanted``), and its result is
kept only if its largest model holds more frames than tracking's main map: on video, and on a
low-rate sequence tracking handles (the 1 fps reef survey: one map over every frame), nothing
changes. run.json's ``stills`` says whether it ran, why, and what it gave.
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from vbm.io.camera_file import COLMAP_PIXEL_OFFSET, camera_to_colmap
from vbm.slam.sift_pair import SiftFeatures, match_sift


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
class StillsFeatures:
    """One still's RootSIFT keypoints (processing-size pixels), descriptors and keypoint colours."""

    index: int
    timestamp: float
    sift: SiftFeatures
    rgb: np.ndarray


def still_features(index: int, timestamp: float, image: np.ndarray, fe: Any, cfg: dict[str, Any]) -> StillsFeatures:
    """RootSIFT of one still on its illumination-normalised grey image at the processing size."""
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    if (g.shape[1], g.shape[0]) != (fe.w, fe.h):
        g = cv2.resize(g, (fe.w, fe.h), interpolation=cv2.INTER_AREA)
    if fe.flat_field is not None:
        g = fe.flat_field.apply(g)
    if bool(cfg["normalise"]):
        g = fe.normalise_illumination(g)
    s = SiftFeatures(g, int(cfg["n_features"]), fe.mask, float(cfg["contrast_threshold"]))
    if image.ndim == 3 and len(s.px):
        sx, sy = image.shape[1] / fe.w, image.shape[0] / fe.h
        u = np.clip(np.round(s.px[:, 0] * sx).astype(int), 0, image.shape[1] - 1)
        v = np.clip(np.round(s.px[:, 1] * sy).astype(int), 0, image.shape[0] - 1)
        rgb = image[v, u, ::-1].astype(np.uint8)
    else:
        rgb = np.full((len(s.px), 3), 128, np.uint8)
    return StillsFeatures(int(index), float(timestamp), s, rgb)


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


def _colmap_camera(cam: Any) -> Any:
    """The tracking camera as a pycolmap camera (``camera_to_colmap``: COLMAP's model and pixel
    convention, so the keypoints written for it are shifted by ``COLMAP_PIXEL_OFFSET`` too)."""
    from vbm._pycolmap import pycolmap
    model, w, h, params = camera_to_colmap(cam)
    c = pycolmap.Camera(model=model, width=int(w), height=int(h), params=params.tolist())
    c.has_prior_focal_length = True
    return c


def pairs_in_time(n: int, neighbours: int) -> list[tuple[int, int]]:
    """Still pairs (i, j), i < j, j within ``neighbours`` stills after i."""
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + neighbours))]


def retrieval_pairs(stills: list[StillsFeatures], cfg: dict[str, Any]) -> list[tuple[int, int]]:
    """Loop candidates: for each still the ``loop_candidates`` most similar stills farther apart in
    time than ``neighbours``, by a bag of RootSIFT words.

    As vbm's place recognition (``vbm.slam.bow``), the vocabulary is trained on the dive itself (no
    file to ship): k-means of descriptors sampled from every still into ``vocabulary_words`` words;
    each still is a tf-idf histogram (L2-normalised), compared by cosine (Sivic & Zisserman 2003).
    A revisit of the same floor (the next lane, the way back) is proposed here and only kept if
    its pair verifies geometrically.
    """
    k_top = int(cfg["loop_candidates"])
    n = len(stills)
    gap = int(cfg["neighbours"])
    if k_top <= 0 or n <= gap + 1:
        return []
    rng = np.random.default_rng(0)
    per = max(1, int(cfg["vocabulary_sample"]) // n)
    sample = np.concatenate([s.sift.desc[rng.choice(len(s.sift.desc), min(per, len(s.sift.desc)), replace=False)]
                             for s in stills if len(s.sift.desc)])
    words = min(int(cfg["vocabulary_words"]), len(sample) // 4)
    if words < 8:
        return []
    cv2.setRNGSeed(0)
    _, _, centres = cv2.kmeans(sample.astype(np.float32), words, None,
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 15, 1e-3), 1, cv2.KMEANS_PP_CENTERS)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    H = np.zeros((n, words), np.float32)
    for i, s in enumerate(stills):
        if len(s.sift.desc):
            w = np.array([m.trainIdx for m in bf.match(s.sift.desc, centres)], np.int64)
            H[i] = np.bincount(w, minlength=words)
    df = np.count_nonzero(H, axis=0)
    V = H * np.log(n / np.maximum(df, 1))[None, :]
    V /= np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-12)
    S = V @ V.T
    idx = np.arange(n)
    S[np.abs(idx[:, None] - idx[None, :]) <= gap] = -np.inf
    out = set()
    for i in range(n):
        for j in np.argsort(-S[i])[:k_top]:
            if np.isfinite(S[i, j]):
                out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)


def register(stills: list[StillsFeatures], cam: Any, fe: Any, cfg: dict[str, Any],
             workdir: str | Path | None = None) -> StillsModel:
    """Match, verify and register ``stills`` with pycolmap's incremental mapper; ``cam`` is the
    tracking camera (processing size), ``fe`` the front end (its ``normalize`` gives the
    observations' normalised coordinates)."""
    from vbm._pycolmap import pycolmap
    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="vbm_stills_", dir=workdir) as tmp:
        db_path = Path(tmp) / "database.db"
        pc = _colmap_camera(cam)
        db = pycolmap.Database.open(str(db_path))
        cid = db.write_camera(pc)
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid)
        rig = pycolmap.Rig()
        rig.add_ref_sensor(sensor)
        rid = db.write_rig(rig)
        ids = []
        for s in stills:
            iid = db.write_image(pycolmap.Image(name=f"{s.index:06d}", camera_id=cid))
            frame = pycolmap.Frame()
            frame.rig_id = rid
            frame.add_data_id(pycolmap.data_t(sensor, iid))
            db.write_frame(frame)
            db.write_keypoints(iid, (s.sift.px + COLMAP_PIXEL_OFFSET).astype(np.float32))
            ids.append(iid)
        tvo = pycolmap.TwoViewGeometryOptions()
        tvo.ransac.max_error = float(cfg["verify_max_error_px"])
        min_inl = int(cfg["min_pair_inliers"])
        ratio = float(cfg["ratio"])
        n_matched = n_verified = n_loops = 0
        inliers = []
        loops = retrieval_pairs(stills, cfg)
        for i, j in pairs_in_time(len(stills), int(cfg["neighbours"])) + loops:
            a, b = stills[i].sift, stills[j].sift
            ia, ib = match_sift(a, b, ratio)
            if len(ia) < min_inl:
                continue
            n_matched += 1
            M = np.c_[ia, ib].astype(np.uint32)
            db.write_matches(ids[i], ids[j], M)
            idx = np.c_[np.arange(len(M)), np.arange(len(M))].astype(np.uint32)
            tvg = pycolmap.estimate_calibrated_two_view_geometry(pc, (a.px[ia] + COLMAP_PIXEL_OFFSET).astype(float), pc,
                                                                 (b.px[ib] + COLMAP_PIXEL_OFFSET).astype(float),
                                                                 idx, tvo)
            inl = tvg.inlier_matches
            if inl is None or len(inl) < min_inl:
                continue
            tvg.inlier_matches = M[np.asarray(inl)[:, 0]]
            db.write_two_view_geometry(ids[i], ids[j], tvg)
            n_verified += 1
            n_loops += int(j - i > int(cfg["neighbours"]))
            inliers.append(len(inl))
        db.close()
        t_match, c_match = time.perf_counter() - t0, time.process_time() - c0
        mo = pycolmap.IncrementalPipelineOptions()
        mo.ba_refine_focal_length = False        # the camera is calibrated: COLMAP only poses and triangulates
        mo.ba_refine_principal_point = False
        mo.ba_refine_extra_params = False
        mo.extract_colors = False                # colours from the stills' keypoints (no image files here)
        mo.random_seed = 0
        mo.num_threads = int(cfg["threads"])
        mo.min_model_size = int(cfg["min_model_size"])
        mo.mapper.abs_pose_min_num_inliers = int(cfg["abs_pose_min_inliers"])
        mo.mapper.init_min_num_inliers = int(cfg["init_min_inliers"])
        sparse = Path(tmp) / "sparse"
        sparse.mkdir()
        recs = pycolmap.incremental_mapping(str(db_path), tmp, str(sparse), mo)
    by_name = {f"{s.index:06d}": k for k, s in enumerate(stills)}
    models = sorted(recs.values(), key=lambda r: -r.num_reg_images())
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
            cw = im.cam_from_world()
            T = np.eye(4)
            T[:3, :3] = cw.rotation.matrix()
            T[:3, 3] = cw.translation
            Twc = np.eye(4)
            Twc[:3, :3] = T[:3, :3].T
            Twc[:3, 3] = -T[:3, :3].T @ T[:3, 3]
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
                xn = fe.normalize(stills[k].sift.px[kp]) if len(kp) else np.zeros((0, 2))
                observations[stills[k].index] = (rows, xn)
        sizes.append(n_here)
        if m_i == 0:
            main_pts = (xyz, rgb, err, nob)
        else:
            other[m_i] = (xyz, rgb, err, nob)
    if main_pts is None:
        main_pts = (np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros(0, np.int64))
    order = np.argsort(np.array(frames, np.int64), kind="stable")
    info = {"stills": len(stills), "pairs_matched": n_matched, "pairs_verified": n_verified,
            "loop_pairs_tried": len(loops), "loop_pairs_verified": n_loops,
            "median_pair_inliers": float(np.median(inliers)) if inliers else 0.0,
            "models": sizes, "registered": int(sum(sizes)),
            "mean_keypoints": round(float(np.mean([len(s.sift.px) for s in stills])), 1) if stills else 0.0,
            "match_wall_s": round(t_match, 2), "match_cpu_s": round(c_match, 2),
            "wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(time.process_time() - c0, 2)}
    return StillsModel(np.array(frames, np.int64)[order], np.array(T_wc, float).reshape(-1, 4, 4)[order],
                       np.array(model, np.int64)[order], np.array(n_obs_frame, np.int64)[order],
                       *main_pts, observations, other, info)


def register_frames(frames: Iterable[Any], cam: Any, fe: Any, cfg: dict[str, Any],
                    workdir: str | Path | None = None) -> StillsModel:
    """``register`` over decoded frames (``.index``, ``.timestamp``, ``.image``: a FrameReader pass)."""
    t0, c0 = time.perf_counter(), time.process_time()
    stills = [still_features(fr.index, fr.timestamp, fr.image, fe, cfg) for fr in frames]
    t_feat, c_feat = time.perf_counter() - t0, time.process_time() - c0
    out = register(stills, cam, fe, cfg, workdir)
    out.info.update({"features_wall_s": round(t_feat, 2), "features_cpu_s": round(c_feat, 2)})
    return out


def main_map_posed(slam: Any) -> int:
    """Frames tracking posed in its largest map (as ``vbm.slam.run._run_data`` will number it 0)."""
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
    return max(segs.values(), default=0)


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
