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

Three checks keep wrong geometry out, because a wrong map is worse than a frame without a pose: a
pair counts only in a configuration the known camera explains (``verify_pair``: chance matches of
repetitive tiles fit only a fundamental matrix); the stills where a model's scale collapsed (closer
to the floor and nearer each other by the same large factor) are cut out of it, or the model is
refused where that is most of it (``repair_collapse``); and of two models that contradict each
other on stills both registered, the one explaining fewer of their verified matches is refused
(``refuse_conflicting_models``). Models that verified matches link are then joined
(``merge_all``: a Sim(3) from their 3D-3D matches, then COLMAP's track merging and global BA),
where the joint model still agrees with both parts.

It runs only after tracking, on recorded input whose frame rate is at most ``max_rate_hz`` and of
which tracking's main map posed less than ``min_main_fraction`` (``wanted``), and its result is
kept only if it poses more frames than tracking over all maps and its largest model is no smaller
than tracking's main map (``choose``): on video, and on a low-rate sequence tracking handles (the
1 fps reef survey: every frame posed, in one map or several), nothing changes. run.json's ``stills`` says whether it ran, why, and what it gave.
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


def verify_pair(camera: Any, px_a: np.ndarray, px_b: np.ndarray, options: Any, min_inliers: int,
                refuse_uncalibrated: bool = True) -> tuple[Any, Any]:
    """Geometric verification of one still pair's matches (pixels [M,2] each, OpenCV's convention):
    (pycolmap's TwoViewGeometry or None, the inlier rows or None when the pair is refused).

    ``estimate_calibrated_two_view_geometry`` fits E, F and H; a pair counts only in a configuration
    the known camera explains: CALIBRATED (E), PLANAR (H of a plane), PANORAMIC (a rotation). Where only
    F fits (UNCALIBRATED: fewer E than F inliers), the known camera rules the matches out: these are
    the chance matches of repetitive texture that F's 7 degrees of freedom absorb. On the pool proxy at
    0.5 Hz (seed 1) 161 pairs were UNCALIBRATED (median 16 inliers), 95 of them with less than half of
    their inliers on the true epipolar geometry, against 0 of 318 PLANAR pairs; COLMAP's mapper takes
    them as correspondences, and its largest model was 34 stills at 150 cm ATE with them, 31 at 1.4 cm
    without. The cost: on a plane F is degenerate and also absorbs outliers of true pairs, so some true
    pairs go too (``refuse_uncalibrated: false`` keeps them)."""
    from vbm._pycolmap import pycolmap
    C = pycolmap.TwoViewGeometryConfiguration
    idx = np.c_[np.arange(len(px_a)), np.arange(len(px_a))].astype(np.uint32)
    tvg = pycolmap.estimate_calibrated_two_view_geometry(camera, (px_a + COLMAP_PIXEL_OFFSET).astype(float), camera,
                                                         (px_b + COLMAP_PIXEL_OFFSET).astype(float), idx, options)
    inl = tvg.inlier_matches
    if inl is None or len(inl) < min_inliers:
        return None, None
    if refuse_uncalibrated and int(tvg.config) not in {int(C.CALIBRATED), int(C.PLANAR), int(C.PANORAMIC),
                                                       int(C.PLANAR_OR_PANORAMIC)}:
        return tvg, None
    return tvg, np.asarray(inl)[:, 0].astype(np.int64)


def _poses(rec: Any, by_name: dict[str, int]) -> dict[int, np.ndarray]:
    """{still: camera-to-world [4,4]} of a pycolmap reconstruction's registered images."""
    return {by_name[im.name]: _T_wc(im) for im in rec.images.values() if im.has_pose and im.name in by_name}


def overlap_misfit(Ta: np.ndarray, Tb: np.ndarray) -> float:
    """How far two models disagree on the stills both registered (camera-to-world ``Ta``, ``Tb``
    [n,4,4], in time order): the RMS residual of the best Sim(3) b -> a, in units of model a's
    median step between consecutive shared stills.

    Each camera contributes its centre and two points one step ahead along its optical and x axes,
    so that the alignment is defined (orientations too) on a straight run of stills, where centres
    alone leave a rotation about the line free.
    """
    from vbm.geometry.umeyama import umeyama_alignment

    def pts(T: np.ndarray) -> tuple[np.ndarray, float]:
        C = T[:, :3, 3]
        d = float(np.median(np.linalg.norm(np.diff(C, axis=0), axis=1)))
        d = d if d > 1e-12 else max(float(np.sqrt(np.mean(np.sum((C - C.mean(0)) ** 2, 1)))), 1e-12)
        return np.concatenate([C, C + d * T[:, :3, 2], C + d * T[:, :3, 0]]), d
    Xa, da = pts(Ta)
    Xb, _ = pts(Tb)
    R, t, sc = umeyama_alignment(Xb, Xa, with_scale=True)
    return float(np.sqrt(np.mean(np.sum(((sc * (R @ Xb.T)).T + t - Xa) ** 2, 1)))) / da


def pose_consistency(T: dict[int, np.ndarray], stills: list[StillsFeatures],
                     pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], fe: Any, f: float,
                     max_px: float, among: set[int]) -> float:
    """Fraction of the verified pairs' inlier matches among the stills ``among`` that a model's
    relative poses explain: Sampson distance (Hartley & Zisserman eq. 11.9) under E = [t]x R below
    ``max_px`` (f px per normalised unit). A model whose poses are wrong (a wrong homography
    decomposition grown by PnP, a collapse of the scale) no longer explains matches it was built on."""
    ok = tot = 0
    for (i, j), (ia, ib) in pair_inliers.items():
        if i not in among or j not in among or i not in T or j not in T:
            continue
        rel = np.linalg.inv(T[j]) @ T[i]                # cam_j from cam_i
        tn = rel[:3, 3] / max(np.linalg.norm(rel[:3, 3]), 1e-12)
        E = np.array([[0, -tn[2], tn[1]], [tn[2], 0, -tn[0]], [-tn[1], tn[0], 0]]) @ rel[:3, :3]
        x1 = np.c_[fe.normalize(stills[i].sift.px[ia]), np.ones(len(ia))]
        x2 = np.c_[fe.normalize(stills[j].sift.px[ib]), np.ones(len(ib))]
        l2, l1 = x1 @ E.T, x2 @ E
        d = np.abs(np.sum(x2 * l2, 1)) / np.sqrt(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2 + 1e-30)
        ok += int(np.sum(d * f < max_px))
        tot += len(d)
    return ok / tot if tot else float("nan")


def refuse_conflicting_models(poses: list[dict[int, np.ndarray]], stills: list[StillsFeatures],
                              pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], fe: Any, f: float,
                              cfg: dict[str, Any]) -> tuple[list[int], list[dict[str, Any]], list[dict[str, Any]]]:
    """Drop every model that contradicts another on the stills both registered.

    COLMAP's mapper starts a new model where the last one stopped and lets it re-register up to
    ``max_model_overlap`` (20) stills of earlier models. Two models of the same stills must agree up
    to a Sim(3); where they do not (``overlap_misfit`` above ``max_overlap_misfit`` steps), one is
    wrong, and the one whose poses explain fewer of the shared stills' verified matches
    (``pose_consistency``) is refused whole: its stills stay unposed (a wrong map is worse than a
    frame without a pose). ``poses``: per model {still: camera-to-world [4,4]}, largest first.
    Returns (the models kept, by index, in order; every overlap checked; the models refused).
    """
    alive = list(range(len(poses)))
    overlaps, refused = [], []
    max_mis = float(cfg["max_overlap_misfit"])
    err = float(cfg["verify_max_error_px"])
    while True:
        worst = None
        for x, a in enumerate(alive):
            for b in alive[x + 1:]:
                shared = sorted(set(poses[a]) & set(poses[b]))
                if len(shared) < 3:
                    continue
                try:
                    mis = overlap_misfit(np.array([poses[a][k] for k in shared]), np.array([poses[b][k] for k in shared]))
                except Exception:                 # a degenerate set (every shared camera at one place in a model)
                    mis = float("inf")
                rec = {"models": [len(poses[a]), len(poses[b])], "shared": len(shared), "misfit_steps": round(mis, 3)}
                if rec not in overlaps:
                    overlaps.append(rec)
                if mis > max_mis and (worst is None or mis > worst[0]):
                    worst = (mis, a, b, set(shared))
        if worst is None:
            break
        mis, a, b, shared = worst
        ca, cb = (pose_consistency(poses[m], stills, pair_inliers, fe, f, err, shared) for m in (a, b))
        lose = b if not (cb > ca) else a          # a tie keeps the larger model (COLMAP's first)
        alive.remove(lose)
        refused.append({"stills": len(poses[lose]), "misfit_steps": round(mis, 3), "overlap": len(shared),
                        "consistency": round(cb if lose == b else ca, 3),
                        "consistency_kept": round(ca if lose == b else cb, 3)})
    return alive, overlaps, refused


def still_name(index: int) -> str:
    """The image name of frame ``index`` in the stills mode's COLMAP database (how its models name it back)."""
    return f"{index:06d}"


def write_images(db: Any, pc: Any, names: list[str], keypoints_px: list[np.ndarray]) -> list[int]:
    """Write to the open COLMAP database ``db`` the camera ``pc``, a rig of that one camera, and per name an
    image with its frame and keypoints (vbm's pixel convention, shifted to COLMAP's); returns the image ids
    in order (pycolmap's mapper reaches each image through its frame and rig rows)."""
    from vbm._pycolmap import pycolmap
    cid = db.write_camera(pc)
    sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid)
    rig = pycolmap.Rig()
    rig.add_ref_sensor(sensor)
    rid = db.write_rig(rig)
    ids = []
    for name, px in zip(names, keypoints_px):
        iid = db.write_image(pycolmap.Image(name=name, camera_id=cid))
        frame = pycolmap.Frame()
        frame.rig_id = rid
        frame.add_data_id(pycolmap.data_t(sensor, iid))
        db.write_frame(frame)
        db.write_keypoints(iid, (np.asarray(px) + COLMAP_PIXEL_OFFSET).astype(np.float32))
        ids.append(iid)
    return ids


def match_and_verify(stills: list[StillsFeatures], pc: Any, cfg: dict[str, Any],
                     db_path: str | Path) -> tuple[dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], dict[str, Any],
                                                   list[int]]:
    """Write a COLMAP database of ``stills`` for the mapper: the camera ``pc`` (``_colmap_camera``),
    one image a still, its keypoints, and every pair in time (``neighbours``) or proposed as a loop
    (``retrieval_pairs``) whose ratio matches ``verify_pair`` accepts, with its two-view geometry.
    Returns ({(i, j): (inlier keypoints in i, in j)}, counts for run.json, each still's image id)."""
    from vbm._pycolmap import pycolmap
    db = pycolmap.Database.open(str(db_path))
    ids = write_images(db, pc, [still_name(s.index) for s in stills], [s.sift.px for s in stills])
    tvo = pycolmap.TwoViewGeometryOptions()
    tvo.ransac.max_error = float(cfg["verify_max_error_px"])
    min_inl = int(cfg["min_pair_inliers"])
    ratio = float(cfg["ratio"])
    tvo.ransac.random_seed = 0               # the same pairs on every run
    n_matched = n_verified = n_loops = n_uncal = 0
    inliers = []
    pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    loops = retrieval_pairs(stills, cfg)
    for i, j in pairs_in_time(len(stills), int(cfg["neighbours"])) + loops:
        a, b = stills[i].sift, stills[j].sift
        ia, ib = match_sift(a, b, ratio)
        if len(ia) < min_inl:
            continue
        n_matched += 1
        M = np.c_[ia, ib].astype(np.uint32)
        db.write_matches(ids[i], ids[j], M)
        tvg, inl = verify_pair(pc, a.px[ia], b.px[ib], tvo, min_inl, bool(cfg["refuse_uncalibrated"]))
        if inl is None:
            n_uncal += int(tvg is not None)
            continue
        tvg.inlier_matches = M[inl]
        pair_inliers[(i, j)] = (ia[inl], ib[inl])
        db.write_two_view_geometry(ids[i], ids[j], tvg)
        n_verified += 1
        n_loops += int(j - i > int(cfg["neighbours"]))
        inliers.append(len(inl))
    db.close()
    return pair_inliers, {"pairs_matched": n_matched, "pairs_verified": n_verified,
                          "loop_pairs_tried": len(loops), "loop_pairs_verified": n_loops,
                          "median_pair_inliers": float(np.median(inliers)) if inliers else 0.0,
                          "pairs_refused_uncalibrated": n_uncal}, ids


def map_database(db_path: str | Path, workdir: str | Path, cfg: dict[str, Any]) -> list[Any]:
    """pycolmap's incremental mapper over the database ``match_and_verify`` wrote, the camera's
    intrinsics held fixed: its reconstructions, the most stills first."""
    mo = mapper_options(cfg)
    sparse = Path(workdir) / "sparse"
    sparse.mkdir(exist_ok=True)
    from vbm._pycolmap import pycolmap
    recs = pycolmap.incremental_mapping(str(db_path), str(workdir), str(sparse), mo)
    return sorted(recs.values(), key=lambda r: -r.num_reg_images())


def mapper_options(cfg: dict[str, Any]) -> Any:
    """pycolmap's IncrementalPipelineOptions of the stills mode (``stills:`` keys)."""
    from vbm._pycolmap import pycolmap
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
    return mo


def _point_of(rec: Any, image_id: int) -> np.ndarray:
    """[K] the 3D point id of each keypoint of a registered image of ``rec`` (-1: none)."""
    out = []
    for p in rec.image(image_id).points2D:
        out.append(int(p.point3D_id) if p.has_point3D() else -1)
    return np.array(out, np.int64)


def model_correspondences(a: Any, b: Any, image_ids: list[int],
                          pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """3D-3D correspondences between two reconstructions of the same database: [n,2] (point of
    ``a``, point of ``b``), from the stills both registered (one keypoint triangulated in each) and
    from every verified pair with one still in ``a`` and the other in ``b`` (an inlier match whose
    keypoints are triangulated in their models). ``image_ids[k]``: still k's image id."""
    reg_a, reg_b = set(a.reg_image_ids()), set(b.reg_image_ids())
    pa = {k: _point_of(a, iid) for k, iid in enumerate(image_ids) if iid in reg_a}
    pb = {k: _point_of(b, iid) for k, iid in enumerate(image_ids) if iid in reg_b}
    pairs = []
    for k in set(pa) & set(pb):
        ok = (pa[k] >= 0) & (pb[k] >= 0)
        pairs.append(np.c_[pa[k][ok], pb[k][ok]])
    for (i, j), (ki, kj) in pair_inliers.items():
        for (u, ku), (v, kv) in (((i, ki), (j, kj)), ((j, kj), (i, ki))):
            if u in pa and v in pb:
                x, y = pa[u][ku], pb[v][kv]
                ok = (x >= 0) & (y >= 0)
                pairs.append(np.c_[x[ok], y[ok]])
    if not pairs:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(pairs), axis=0)


def merge_models(a: Any, b: Any, db_path: str | Path, image_ids: list[int],
                 pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], mo: Any,
                 cfg: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """Join model ``b`` into ``a`` where verified matches link them: (the joint model or None, a
    record for run.json).

    The Sim(3) a <- b is estimated robustly (LO-RANSAC, ``pycolmap.estimate_sim3d_robust``) from the
    3D-3D correspondences ``model_correspondences`` gives, with an inlier threshold of
    ``merge_max_error`` of ``a``'s median camera-to-point depth; it needs ``merge_min_inliers`` of
    them. ``b``'s stills that ``a`` lacks are then registered in a copy of ``a`` at their mapped
    poses and COLMAP's mapper joins the two as its own models are grown: each such still's
    correspondences triangulated or continued into ``a``'s tracks (``triangulate_image``), tracks
    completed and merged where they reproject within the triangulation's 4 px, and the iterative
    global BA (with its point filtering) over every still (``iterative_global_refinement``).
    """
    from vbm._pycolmap import pycolmap
    rec: dict[str, Any] = {"models": [a.num_reg_images(), b.num_reg_images()]}
    corr = model_correspondences(a, b, image_ids, pair_inliers)
    rec["correspondences"] = int(len(corr))
    min_inl = int(cfg["merge_min_inliers"])
    if len(corr) < min_inl:
        return None, rec
    Xa = np.array([a.points3D[int(p)].xyz for p in corr[:, 0]])
    Xb = np.array([b.points3D[int(p)].xyz for p in corr[:, 1]])
    depths = []
    for iid in a.reg_image_ids():
        d = _median_depth(a, a.image(iid))
        if np.isfinite(d):
            depths.append(d)
    ro = pycolmap.RANSACOptions()
    ro.max_error = float(cfg["merge_max_error"]) * float(np.median(depths))
    ro.random_seed = 0
    ro.min_inlier_ratio = 0.05
    sim = pycolmap.estimate_sim3d_robust(Xb, Xa, ro)
    if sim is None:
        return None, rec
    tb = sim["tgt_from_src"] if isinstance(sim, dict) else sim
    res = np.linalg.norm((tb.matrix()[:, :3] @ Xb.T).T + tb.matrix()[:, 3] - Xa, axis=1)
    n_in = int(np.sum(res < ro.max_error))
    rec["sim3_inliers"] = n_in
    if n_in < min_inl:
        return None, rec
    b2 = pycolmap.Reconstruction(b)
    b2.transform(tb)
    db = pycolmap.Database.open(str(db_path))
    cache_opts = pycolmap.DatabaseCacheOptions()
    cache_opts.min_num_matches = int(mo.min_num_matches)
    cache = pycolmap.DatabaseCache.create(db, cache_opts)
    db.close()
    m = pycolmap.Reconstruction(a)
    m.load(cache)                              # the stills the mapper tore down (unregistered in a) back
    reg_a = set(a.reg_image_ids())
    added = []
    for iid in b2.reg_image_ids():
        if iid in reg_a:
            continue
        fid = b2.image(iid).frame_id
        m.frame(fid).rig_from_world = b2.frame(fid).rig_from_world
        m.register_frame(fid)
        added.append(iid)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(m)
    tri = mo.get_triangulation()
    for iid in added:
        mapper.triangulate_image(tri, iid)
    mapper.complete_and_merge_tracks(tri)
    mapper.iterative_global_refinement(int(mo.ba_global_max_refinements), float(mo.ba_global_max_refinement_change),
                                       mo.get_mapper(), mo.get_global_bundle_adjustment(), tri, False)
    mapper.end_reconstruction(False)
    rec["added_stills"] = len(added)
    return m, rec


def merge_all(models: list[Any], db_path: str | Path, image_ids: list[int],
              pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
              cfg: dict[str, Any]) -> tuple[list[Any], list[dict[str, Any]]]:
    """Join the models (largest first) wherever ``merge_models`` can, the largest first, until no
    pair joins: (the models, largest first; a record per join tried). A join is kept only if the
    joint model still agrees with both of its parts (``overlap_misfit`` of the joint model's poses
    against each part's on that part's stills within ``max_overlap_misfit`` median steps): a Sim(3)
    from wrong 3D-3D matches, or a BA that had to bend one part to fit the other, is undone."""
    models = list(models)
    tried: list[dict[str, Any]] = []
    if not bool(cfg["merge"]) or len(models) < 2:
        return models, tried
    mo = mapper_options(cfg)
    max_mis = float(cfg["max_overlap_misfit"])
    by_id = {iid: k for k, iid in enumerate(image_ids)}
    failed: set[tuple[int, int]] = set()

    def poses(r: Any) -> dict[int, np.ndarray]:
        return {by_id[i]: _T_wc(r.image(i)) for i in r.reg_image_ids() if i in by_id}
    while True:
        joined = False
        for x in range(len(models)):
            for y in range(x + 1, len(models)):
                key = (id(models[x]), id(models[y]))
                if key in failed:
                    continue
                m, rec = merge_models(models[x], models[y], db_path, image_ids, pair_inliers, mo, cfg)
                if m is not None:
                    pm = poses(m)
                    mis = []
                    for part in (models[x], models[y]):
                        pp = poses(part)
                        shared = sorted(set(pp) & set(pm))
                        try:
                            mis.append(overlap_misfit(np.array([pm[k] for k in shared]),
                                                      np.array([pp[k] for k in shared])))
                        except Exception:
                            mis.append(float("inf"))
                    rec["misfit_steps"] = [round(v, 3) for v in mis]
                    rec["joined"] = bool(max(mis) <= max_mis)
                    if not rec["joined"]:
                        m = None
                else:
                    rec["joined"] = False
                tried.append(rec)
                if m is None:
                    failed.add(key)
                    continue
                models = [mm for k, mm in enumerate(models) if k not in (x, y)] + [m]
                models.sort(key=lambda r: -r.num_reg_images())
                joined = True
                break
            if joined:
                break
        if not joined:
            return models, tried


def _T_wc(im: Any) -> np.ndarray:
    """Camera-to-world [4,4] of a registered pycolmap image."""
    cw = im.cam_from_world()
    T = np.eye(4)
    T[:3, :3] = cw.rotation.matrix().T
    T[:3, 3] = -T[:3, :3] @ np.asarray(cw.translation)
    return T


def _median_depth(rec: Any, im: Any) -> float:
    """Median depth (along the optical axis) of the 3D points a registered image of ``rec`` observes; NaN
    when it observes none."""
    X = np.array([rec.points3D[int(q.point3D_id)].xyz for q in im.points2D if q.has_point3D()]).reshape(-1, 3)
    if not len(X):
        return float("nan")
    cw = im.cam_from_world()
    return float(np.median((cw.rotation.matrix() @ X.T)[2] + cw.translation[2]))


def register(stills: list[StillsFeatures], cam: Any, fe: Any, cfg: dict[str, Any],
             workdir: str | Path | None = None) -> StillsModel:
    """Match, verify and register ``stills`` with pycolmap's incremental mapper; ``cam`` is the
    tracking camera (processing size), ``fe`` the front end (its ``normalize`` gives the
    observations' normalised coordinates)."""
    t0, c0 = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory(prefix="vbm_stills_", dir=workdir) as tmp:
        db_path = Path(tmp) / "database.db"
        pair_inliers, counts, image_ids = match_and_verify(stills, _colmap_camera(cam), cfg, db_path)
        t_match, c_match = time.perf_counter() - t0, time.process_time() - c0
        models = map_database(db_path, tmp, cfg)
        models, checks = check_models(models, stills, pair_inliers, cam, fe, cfg)
        models, merges = merge_all(models, db_path, image_ids, pair_inliers, cfg)
    return model_from_reconstructions(models, stills, {**counts, **checks, "merges": merges}, fe, t0, c0,
                                      t_match, c_match)


def collapsed_stills(rec: Any, cfg: dict[str, Any]) -> tuple[list[int], list[int], dict[int, tuple[float, float]]]:
    """Registered images of ``rec`` where the model's scale has collapsed: (their image ids; the
    ids of images at a scale as much above the model's median, which means most of the model
    collapsed; per image (depth ratio, step ratio)).

    Monocular SfM fixes its scale only through the scene it has triangulated; grown by PnP on few
    inliers (15-29 on the pool proxy at 0.5 Hz) from a weak pair, a model can drift into a smaller
    copy of itself: the stills it adds keep their baselines in proportion to the floor they see,
    but both shrink together (seed 1, ``--stride 2``: 12 of a 27-still model at 0.03-0.21 of its
    median camera-to-point depth and 0.02-0.18 of its median step; its ATE 88 cm, the 15 other
    stills alone 1.0 cm). The model is self-consistent there (its reprojection errors and the
    Sampson errors of the verified matches stay small), so the evidence is the scale itself: a
    still whose median depth (over the points it observes) is below ``collapse_ratio`` of the
    model's median AND whose step to its nearer neighbour in time (of the stills the model
    registered) is below ``collapse_ratio`` of the model's median step. Either alone is a diver
    descending to the floor or stopping; both at once (closer and slower by the same factor) is
    the signature of a shrinking scale. On the proxy the correct models' stills never fall below
    0.43 (depth) where the collapsed ones are all below 0.22. Where most of a model collapsed, its
    medians are the collapsed scale and the stills it registered first stand out above it by as
    much (depth and step above 1 / ``collapse_ratio`` of the medians)."""
    c = float(cfg["collapse_ratio"])
    ims = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
    if len(ims) < 3 or c <= 0:
        return [], [], {}
    d = np.array([_median_depth(rec, im) for im in ims])
    C = np.array([im.projection_center() for im in ims])
    steps = np.linalg.norm(np.diff(C, axis=0), axis=1)
    near = np.minimum(np.r_[np.inf, steps], np.r_[steps, np.inf])
    d_med, s_med = float(np.nanmedian(d)), float(np.median(steps))
    if not (d_med > 0 and s_med > 0):
        return [], [], {}
    rd, rs = d / d_med, near / s_med
    low = [int(im.image_id) for im, a, b in zip(ims, rd, rs) if a < c and b < c]
    high = [int(im.image_id) for im, a, b in zip(ims, rd, rs) if a * c > 1 and b * c > 1]
    return low, high, {int(im.image_id): (float(a), float(b)) for im, a, b in zip(ims, rd, rs)}


def repair_collapse(rec: Any, cfg: dict[str, Any]) -> tuple[Any, dict[str, Any] | None]:
    """``rec`` with its collapsed stills (``collapsed_stills``) taken out, or None when they are
    most of it (then the model as a whole is refused; its stills stay unposed): (the model or None,
    a record for run.json, None where nothing collapsed). The stills left are bundle-adjusted again
    (pycolmap's global BA, intrinsics fixed) once the collapsed ones' observations are gone."""
    from vbm._pycolmap import pycolmap
    bad, high, ratios = collapsed_stills(rec, cfg)
    if not bad and not high:
        return rec, None
    n = rec.num_reg_images()
    info = {"stills": n, "collapsed": len(bad) if not high else n - len(high)}
    if bad:
        info.update({"min_depth_ratio": round(min(ratios[i][0] for i in bad), 3),
                     "min_step_ratio": round(min(ratios[i][1] for i in bad), 3)})
    if high or n - len(bad) < max(int(cfg["min_model_size"]), n - n // 2):
        info["action"] = "refused"
        return None, info
    m = pycolmap.Reconstruction(rec)
    for iid in bad:
        m.deregister_frame(m.image(iid).frame_id)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    ba.print_summary = False
    pycolmap.bundle_adjustment(m, ba)
    info["action"] = "cut"
    return m, info


def check_models(models: list[Any], stills: list[StillsFeatures],
                 pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], cam: Any, fe: Any,
                 cfg: dict[str, Any]) -> tuple[list[Any], dict[str, Any]]:
    """The mapper's reconstructions (largest first) that pass the checks: each one's collapsed
    stills cut out or the model refused (``repair_collapse``), then models contradicting another on
    shared stills refused (``refuse_conflicting_models``). Returns (the models kept, largest first;
    run.json's record of the checks)."""
    by_name = {still_name(s.index): k for k, s in enumerate(stills)}
    collapses = []
    fixed = []
    for r in models:
        m, rec = repair_collapse(r, cfg)
        if rec is not None:
            collapses.append(rec)
        if m is not None:
            fixed.append(m)
    models = sorted(fixed, key=lambda r: -r.num_reg_images())
    kept, overlaps, refused = refuse_conflicting_models([_poses(r, by_name) for r in models], stills, pair_inliers,
                                                        fe, cam.fx, cfg)
    return [models[m] for m in kept], {"scale_collapses": collapses, "model_overlaps": overlaps,
                                       "models_refused": refused}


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
            Twc = _T_wc(im)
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
    info = {"stills": len(stills), **counts, "models": sizes, "registered": int(sum(sizes)),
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
