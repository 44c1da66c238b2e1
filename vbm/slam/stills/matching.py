"""The stills mode's pairs: which stills are matched, their ratio matches, their geometric
verification, and the COLMAP database the mapper reads them from.

Each still is matched to the ``neighbours`` stills after it in time (a diver's stills overlap
with several of their successors) and to its loop candidates (``features.retrieval_pairs``),
every pair geometrically verified (``pycolmap.estimate_calibrated_two_view_geometry``: essential /
homography RANSAC with the camera known) and kept only in a configuration the known camera
explains (``verify_pair``).
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from vbm.io.camera_file import COLMAP_PIXEL_OFFSET, camera_to_colmap
from vbm.slam.sift_pair import match_sift
from vbm.slam.stills.features import StillsFeatures, matchable, retrieval_pairs


def colmap_camera(cam: Any) -> Any:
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
    pairs go too (``refuse_uncalibrated: false`` keeps them).

    RANSAC's trials are bounded by the inlier ratio the pair needs to pass, ``min_inliers`` of its
    matches (COLMAP's a-priori ``ransac.min_inlier_ratio``, raised to that for the call). COLMAP stops
    once its best model's inlier ratio says enough trials were run (confidence 0.999, times its
    ``dyn_num_trials_multiplier`` 3); the bound is that rule at the least ratio a passing pair can
    have. A pair of 25 matches passes only with 60 % inliers, for which ~250 trials of the 5-point
    solver suffice, not 10000: pairs that share nothing (a few dozen chance matches: half the pairs
    of a dive, most loop candidates) stop early, pairs with many matches (where a low ratio is
    possible) keep the full count. Pool proxy seed 0, all 2466 pairs: the same verified pairs,
    configurations and inliers; verification CPU 158 -> 44 s."""
    from vbm._pycolmap import pycolmap
    C = pycolmap.TwoViewGeometryConfiguration
    idx = np.c_[np.arange(len(px_a)), np.arange(len(px_a))].astype(np.uint32)
    ransac = options.ransac
    base = float(ransac.min_inlier_ratio)
    ransac.min_inlier_ratio = max(base, min(1.0, float(min_inliers) / max(len(px_a), 1)))
    try:
        tvg = pycolmap.estimate_calibrated_two_view_geometry(camera, np.asarray(px_a, float) + COLMAP_PIXEL_OFFSET,
                                                             camera, np.asarray(px_b, float) + COLMAP_PIXEL_OFFSET,
                                                             idx, options)
    finally:
        ransac.min_inlier_ratio = base
    inl = tvg.inlier_matches
    if inl is None or len(inl) < min_inliers:
        return None, None
    if refuse_uncalibrated and int(tvg.config) not in {int(C.CALIBRATED), int(C.PLANAR), int(C.PANORAMIC),
                                                       int(C.PLANAR_OR_PANORAMIC)}:
        return tvg, None
    return tvg, np.asarray(inl)[:, 0].astype(np.int64)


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
        db.write_keypoints(iid, (np.asarray(px, float) + COLMAP_PIXEL_OFFSET).astype(np.float32))
        ids.append(iid)
    return ids


def match_and_verify(stills: list[StillsFeatures], pc: Any, cfg: dict[str, Any],
                     db_path: str | Path) -> tuple[dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], dict[str, Any],
                                                   list[int]]:
    """Write a COLMAP database of ``stills`` for the mapper: the camera ``pc`` (``colmap_camera``),
    one image a still, its keypoints, and every pair in time (``neighbours``) or proposed as a loop
    (``retrieval_pairs``) whose ratio matches ``verify_pair`` accepts, with its two-view geometry.
    Returns ({(i, j): (inlier keypoints in i, in j)}, counts for run.json, each still's image id).

    The RootSIFT of a still is made from its uint8 descriptors when it is matched and kept only for
    the ``neighbours`` + 2 stills last used (``_RootsiftCache``): the pairs in time come in order, so
    each still's is made about twice, not once per pair, and memory holds a window, not the dive."""
    from vbm._pycolmap import pycolmap
    db = pycolmap.Database.open(str(db_path))
    ids = write_images(db, pc, [still_name(s.index) for s in stills], [s.px for s in stills])
    tvo = pycolmap.TwoViewGeometryOptions()
    tvo.ransac.max_error = float(cfg["verify_max_error_px"])
    min_inl = int(cfg["min_pair_inliers"])
    ratio = float(cfg["ratio"])
    tvo.ransac.random_seed = 0               # the same pairs on every run
    n_matched = n_verified = n_loops = n_uncal = 0
    inliers = []
    pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    loops = retrieval_pairs(stills, cfg)
    cache = _RootsiftCache(stills, int(cfg["neighbours"]) + 2)
    for i, j in pairs_in_time(len(stills), int(cfg["neighbours"])) + loops:
        a, b = cache.get(i), cache.get(j)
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



class _RootsiftCache:
    """``features.matchable`` of the stills last asked for, at most ``size`` of them."""

    def __init__(self, stills: list[StillsFeatures], size: int):
        self.stills, self.size = stills, max(2, int(size))
        self.kept: OrderedDict[int, Any] = OrderedDict()

    def get(self, k: int) -> Any:
        if k in self.kept:
            self.kept.move_to_end(k)
            return self.kept[k]
        v = self.kept[k] = matchable(self.stills[k])
        if len(self.kept) > self.size:
            self.kept.popitem(last=False)
        return v
