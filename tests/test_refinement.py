"""The offline refinement (vbm.slam.refinement): re-matching every frame, one BA, every pose refined."""
from __future__ import annotations

import json

import numpy as np
import pytest

from two_seabeds import TwoSeabeds
from vbm.geometry.lie import pose_inverse, so3_exp
from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam import default_config, track_video
from vbm.slam.synthetic import PlanarClip, default_camera, survey_path


def _ate(est: np.ndarray, gt: np.ndarray) -> float:
    R, t, c = umeyama_alignment(est, gt, with_scale=True)
    return float(np.sqrt(np.mean(np.sum(((c * (R @ est.T)).T + t - gt) ** 2, axis=1))))


def _centres(slam) -> tuple[np.ndarray, np.ndarray]:
    from vbm.slam.refinement import frame_poses
    poses, _ = frame_poses(slam)
    idx = np.array([i for i, T in enumerate(poses) if T is not None])
    return idx, np.array([pose_inverse(poses[i])[:3, 3] for i in idx])


@pytest.fixture(scope="module")
def tracked():
    """A finished SlamSystem on a 60-frame planar survey at 320×240 (no refinement yet) and its clip."""
    return _fresh_track()


def test_refinement_pulls_perturbed_frame_poses_back_and_lengthens_tracks(tracked):
    from vbm.slam.refinement import refine_offline
    slam, clip, cfg = tracked
    gt = clip.T_wc[:, :3, 3]
    idx, c = _centres(slam)
    ate_tracked = _ate(c, gt[idx])
    # knock every non-keyframe pose off by ~2-3 px (within the search radius: refinement is not relocalisation)
    rng = np.random.default_rng(3)
    kf_frames = {kf.frame for kf in slam.map.keyframes.values()}
    for r in slam.records:
        if r.T_c_ref is not None and r.index not in kf_frames:
            D = np.eye(4)
            D[:3, :3] = so3_exp(rng.normal(0, np.radians(0.15), 3))
            D[:3, 3] = rng.normal(0, 0.006, 3)
            r.T_c_ref = D @ r.T_c_ref
    idx, c = _centres(slam)
    ate_perturbed = _ate(c, gt[idx])
    n0 = slam.map.n_points                  # the tracked points (new points start with two observations)
    len0 = slam.map.n_observations()[:n0][slam.map.alive[:n0]].mean()
    rep = refine_offline(slam, clip, cfg["refinement"])
    idx2, c2 = _centres(slam)
    ate_refined = _ate(c2, gt[idx2])
    assert len(idx2) == len(idx)
    assert ate_perturbed > 5 * ate_tracked
    assert ate_refined < 0.2 * ate_perturbed, (ate_tracked, ate_perturbed, ate_refined)
    assert ate_refined < 1.2 * ate_tracked, (ate_tracked, ate_refined)
    b, a = rep["before"], rep["after"]
    assert a["keyframe_observations"] > b["keyframe_observations"]
    alive0 = slam.map.alive[:n0]
    assert slam.map.n_observations()[:n0][alive0].mean() > len0
    assert rep["new_points"] > 0.5 * alive0.sum()
    assert a["frame_observations"] > 20 * len(idx)
    assert rep["frame_poses_refined"] >= 0.95 * len(idx)
    assert a["reprojection_rms_px"] < 1.0
    # poses 2-3 px off: the search with fewer pyramid levels moved them too far, so they were
    # searched again at every level (with one level fewer only: 7.1 mm ATE here)
    n_other = sum(1 for r in slam.records if r.T_c_ref is not None and r.index not in kf_frames)
    assert rep["frames_searched_at_all_levels"] > 0.8 * n_other, (rep["frames_searched_at_all_levels"], n_other)


def test_frames_with_good_poses_are_searched_at_the_full_resolution_only(monkeypatch):
    """fast_klt_levels 0 (the default): a non-keyframe whose tracked pose is good is searched by
    KLT at the image's own resolution only (no pyramid: each level costs about as much per point),
    not searched again, and its pose is refined as well as the tracked map allows."""
    from vbm.slam.refinement import _Matcher, refine_offline
    levels: list[tuple[int, int]] = []
    klt = _Matcher._klt

    def recording(self, ref, gray, p0, pred, lv):
        levels.append(lv)
        return klt(self, ref, gray, p0, pred, lv)
    monkeypatch.setattr(_Matcher, "_klt", recording)
    slam, clip, cfg = _fresh_track()
    gt = clip.T_wc[:, :3, 3]
    idx, c = _centres(slam)
    ate_tracked = _ate(c, gt[idx])
    rep = refine_offline(slam, clip, cfg["refinement"])
    idx2, c2 = _centres(slam)
    assert cfg["refinement"]["fast_klt_levels"] == 0
    n_other = len(idx) - len(slam.map.keyframes)
    assert rep["frames_searched_at_all_levels"] < 0.1 * n_other, (rep["frames_searched_at_all_levels"], n_other)
    assert levels.count(0) > 0.7 * len(levels), (levels.count(0), len(levels))
    assert len(idx2) == len(idx) and _ate(c2, gt[idx2]) < 1.2 * ate_tracked


def test_refinement_is_on_by_default_refines_each_map_and_no_refine_skips_it(tmp_path):
    import pandas as pd

    from vbm.camera.pinhole import PinholeCamera
    cam = PinholeCamera(320, 240, 228.5, 228.5, 159.5, 119.5)
    T = survey_path(90, speed=0.008)
    track_video(TwoSeabeds(cam, T, 40, 50), cam, {"relocalization": {"new_map_after_frames": 6}}, tmp_path / "on")
    on = json.loads((tmp_path / "on" / "run.json").read_text())
    ref = on["refinement"]
    assert ref["enabled"] and ref["time_s"] > 0 and "refinement" in on["timings_s"]
    for k in ("reprojection_rms_px", "keyframe_observations", "mean_track_length_keyframes"):
        assert k in ref["before"] and k in ref["after"]
    # two maps, each refined against its own points; no posed frame loses its pose
    assert len(on["segments"]) == 2 and ref["maps"] == 2 and ref["maps_with_refined_frames"] == 2
    df = pd.read_csv(tmp_path / "on" / "trajectory.csv")
    posed = df["x"].notna()
    assert posed.sum() == on["counts"]["posed"] == ref["frames_rematched"] >= 70
    assert not ((df["state"] == "lost") & posed).any()
    assert ref["frame_poses_refined"] >= 0.9 * ref["frames_rematched"]
    for k in range(2):
        g = df[posed & (df["segment"] == k)]
        est, gt = g[["x", "y", "z"]].to_numpy(), T[g["frame"].to_numpy(), :3, 3]
        assert _ate(est, gt) < 0.005 * float(np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1)))
    # switched off: recorded as such (a few frames suffice, it is decided before any work)
    few = PlanarClip(cam, T[:8], texture_size=1024)
    track_video(few, cam, {"refinement": {"enabled": False}}, tmp_path / "off")
    off = json.loads((tmp_path / "off" / "run.json").read_text())
    assert off["refinement"]["enabled"] is False and "refinement" not in off["timings_s"]
    # a generator cannot be read twice: tracked, not refined
    track_video((fr for fr in few), cam, {}, tmp_path / "live")
    live = json.loads((tmp_path / "live" / "run.json").read_text())
    assert live["refinement"]["enabled"] is False and "live" in live["refinement"]["reason"]


def test_search_all_keyframes_finds_a_revisited_point_and_its_duplicate():
    """A place seen again: points of the first pass are found among a later keyframe's ORB
    keypoints by projection + descriptor — a free keypoint becomes an observation, one that is
    already another point (the same place mapped twice) gives a pair to fuse; a keypoint with
    another descriptor or far from the projection, or a point seen once, is left alone."""
    from vbm.slam.map import Map
    from vbm.slam.refinement import search_all_keyframes
    from vbm.slam.tracking import project
    rng = np.random.default_rng(0)
    m = Map()
    X = np.c_[rng.uniform(-0.5, 0.5, (6, 2)), rng.uniform(1.8, 2.2, 6)]
    desc = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    pid = m.add_points(X, desc, np.zeros((6, 3), np.uint8))
    T = [np.eye(4) for _ in range(3)]
    T[1][:3, 3] = [-0.1, 0, 0]
    T[2][:3, 3] = [0.05, 0.02, 0]         # the revisit: no observations of the points yet
    kfs = [m.new_keyframe(i, float(i), T[i]) for i in range(3)]
    for kf in kfs[:2]:
        m.add_observations(kf, pid[:5], project(kf.T_cw, X[:5])[0])
    m.add_observations(kfs[0], pid[5:], project(kfs[0].T_cw, X[5:])[0])
    dup = m.add_points(X[[1]] + 0.001, desc[[1]], np.zeros((1, 3), np.uint8))   # point 1 mapped again
    m.add_observations(kfs[1], dup, project(kfs[1].T_cw, X[[1]])[0])
    m.add_observations(kfs[2], dup, project(kfs[2].T_cw, X[[1]])[0])
    xn2 = project(T[2], X)[0]
    kp_desc = desc.copy()
    kp_desc[3] ^= 0xFF                     # point 3's keypoint looks different
    xn2[4] += 20 / 500                     # point 4's keypoint is 20 px off its projection
    kf2 = kfs[2]
    kf2.kp_xn, kf2.desc = xn2.astype(np.float32), kp_desc
    kf2.kp_pid = np.full(6, -1, np.int64)
    kf2.kp_pid[1] = dup[0]
    cfg = {"all_keyframes_radius_px": 8.0, "all_keyframes_max_hamming": 50, "all_keyframes_ratio": 0.8}
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.frontend import Frontend
    fe = Frontend(PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5), default_config()["frontend"])
    n_added, pairs = search_all_keyframes(m, fe, cfg)
    seen_in_2 = set(kf2.pids.tolist())
    # point 5 has one observation (unconstrained): not searched
    assert seen_in_2 == {0, 2, int(dup[0])}
    assert n_added == 2
    assert pairs == [(int(dup[0]), 1)] or pairs == [(1, int(dup[0]))]
    assert kf2.kp_pid[0] == 0 and kf2.kp_pid[3] == -1


def _fresh_track():
    """The 60-frame planar survey tracked (a new one per call: ``tracked`` is changed by its tests)."""
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.frontend import Frontend
    from vbm.slam.processing import scale_pixel_settings
    from vbm.slam.system import SlamSystem
    cam = PinholeCamera(320, 240, 228.5, 228.5, 159.5, 119.5)
    clip = PlanarClip(cam, survey_path(60, speed=0.008), texture_size=1024)
    cfg = scale_pixel_settings(default_config(), 0.5)     # *_px settings are given at 640 px width
    cfg["mapping"]["async_ba"] = False
    slam = SlamSystem(Frontend(cam, cfg["frontend"]), cfg, None)
    for fr in clip:
        slam.process(fr.index, fr.timestamp, fr.image)
    slam.finish()
    return slam, clip, cfg


def test_new_points_of_a_keyframe_lie_on_the_seabed_away_from_the_tracked_ones():
    """New points from corners of a keyframe found in the one before it: many, triangulated onto
    the (planar) seabed the tracked points lie on, none at a tracked point's observation."""
    from vbm.slam.densify import add_new_points, find_new_points
    from vbm.slam.refinement import _Matcher, search_image
    from vbm.slam.synthetic import SynthFrame
    slam, clip, cfg = _fresh_track()
    m, fe, rc = slam.map, slam.fe, cfg["refinement"]
    ks = sorted(m.keyframes)
    a, b = m.keyframes[ks[-2]], m.keyframes[ks[-1]]
    ga, gb = (search_image(fe, SynthFrame(kf.frame, 0.0, clip.render(kf.frame)), "tracking", 6.0) for kf in (a, b))
    old_px = fe.to_pixels(b.xn[m.alive[b.pids]])
    n0 = m.n_points
    found = find_new_points(m, fe, b, gb, a, ga, clip.render(b.frame), rc, _Matcher(slam, rc)._warped)
    n = add_new_points(m, b, a, found)
    assert n >= 100 and m.n_points == n0 + n
    new = np.arange(n0, m.n_points)
    assert np.all(m.n_observations()[new] == 2)
    # the seabed plane through the tracked points (SVD); the new points on it within 0.5 % of their depth
    X = m.xyz[: n0][m.alive[: n0]]
    c = X.mean(0)
    normal = np.linalg.svd(X - c)[2][2]
    depth = np.linalg.norm(m.xyz[new] - pose_inverse(b.T_cw)[:3, 3], axis=1)
    d_new = np.abs((m.xyz[new] - c) @ normal)
    assert np.median(d_new / depth) < 0.005 and np.mean(d_new / depth < 0.02) > 0.98
    # away from the keyframe's tracked points
    sel = np.isin(b.pids, new)
    gap = np.min(np.linalg.norm(fe.to_pixels(b.xn[sel])[:, None] - old_px[None], axis=2), axis=1)
    assert np.all(gap >= rc["new_points_spacing_px"] - 1.0)      # the mask's discs are drawn at whole pixels


def test_normalized_search_image_ignores_a_smooth_gain():
    """klt_image 'normalized' (local mean and contrast removed): vignetting or a darker frame
    leaves the image KLT searches the same, where the plain grey image changes with the gain;
    'tracking_normalized' (the default) removes what tracking's CLAHE leaves of it."""
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.frontend import Frontend
    from vbm.slam.refinement import search_image
    from vbm.slam.synthetic import SynthFrame
    cam = PinholeCamera(320, 240, 228.5, 228.5, 159.5, 119.5)
    clip = PlanarClip(cam, survey_path(2, speed=0.008), texture_size=1024, noise=0.0)
    fe = Frontend(cam, default_config()["frontend"])
    img = clip.render(0).astype(np.float32)
    yy, xx = np.mgrid[:240, :320]
    gain = 1.0 - 0.35 * ((xx - 159.5) ** 2 + (yy - 119.5) ** 2) / (159.5 ** 2 + 119.5 ** 2)   # 35 % vignetting
    dim = np.clip(img * gain[..., None], 0, 255).astype(np.uint8)
    ims = (img.astype(np.uint8), dim)
    a, b = (search_image(fe, SynthFrame(0, 0.0, im), "normalized", 6.0).astype(float) for im in ims)
    ra, rb = (search_image(fe, SynthFrame(0, 0.0, im), "raw", 6.0).astype(float) for im in ims)
    inner = (slice(20, -20), slice(20, -20))
    d_norm, d_raw = np.median(np.abs(a - b)[inner]), np.median(np.abs(ra - rb)[inner])
    assert d_norm < 3.0 and d_raw > 5.0 and d_raw > 2.5 * d_norm, (d_norm, d_raw)
    # tracking's image (CLAHE) keeps part of the gain; normalised, less of it (2 vs 4 grey levels)
    ta, tb = (search_image(fe, SynthFrame(0, 0.0, im), "tracking", 6.0).astype(float) for im in ims)
    na, nb = (search_image(fe, SynthFrame(0, 0.0, im), "tracking_normalized", 6.0).astype(float) for im in ims)
    d_track, d_tn = np.median(np.abs(ta - tb)[inner]), np.median(np.abs(na - nb)[inner])
    assert d_tn < 0.6 * d_track, (d_tn, d_track)


def test_frames_between_keyframes_are_rematched_concurrently_with_the_same_results(monkeypatch):
    """refinement.threads 2: the non-keyframes between two keyframes are matched by two threads
    (one keyframe at a time, in order, since it changes the map), and the poses, points and
    counts are those of one thread."""
    import threading

    from vbm.slam.refinement import _Matcher, frame_poses, refine_offline
    seen: set[int] = set()
    match = _Matcher.match

    def recording(self, item, *a, **k):
        if item.kf < 0:
            seen.add(threading.get_ident())
        return match(self, item, *a, **k)
    monkeypatch.setattr(_Matcher, "match", recording)
    out = []
    for threads in (1, 2):
        slam, clip, cfg = _fresh_track()
        seen.clear()
        rep = refine_offline(slam, clip, {**cfg["refinement"], "threads": threads})
        out.append((len(seen), rep, frame_poses(slam)[0], slam.map.xyz[slam.map.alive].copy()))
    (n1, rep1, poses1, xyz1), (n2, rep2, poses2, xyz2) = out
    assert n1 == 1 and n2 == 2, (n1, n2)
    skip = ("time_s", "cpu_s", "timings_s")
    assert {k: v for k, v in rep1.items() if k not in skip} == {k: v for k, v in rep2.items() if k not in skip}
    assert len(poses1) == len(poses2)
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(poses1, poses2))
    assert np.array_equal(xyz1, xyz2)


def test_the_global_ba_solved_in_the_local_ba_child_gives_the_same_refinement():
    """``refine_offline(ba_worker=...)`` (``vbm track``: the local-BA child solves the pass's global
    BA, this process's GIL free meanwhile for the keyframe images): the same poses, points and
    figures as solved in this process; the child's CPU is counted in ``cpu_s``."""
    from vbm.slam.optimizer import BAWorker
    from vbm.slam.refinement import frame_poses, refine_offline
    out = []
    for use_child in (False, True):
        slam, clip, cfg = _fresh_track()
        w = BAWorker() if use_child else None
        try:
            rep = refine_offline(slam, clip, cfg["refinement"], ba_worker=w)
        finally:
            if w is not None:
                w.close()
        out.append((rep, frame_poses(slam)[0], slam.map.xyz[slam.map.alive].copy()))
    (rep1, poses1, xyz1), (rep2, poses2, xyz2) = out
    assert rep1["ba_child_cpu_s"] is None and rep2["ba_child_cpu_s"] > 0.0
    assert rep2["cpu_s"] >= rep2["ba_child_cpu_s"]
    skip = ("time_s", "cpu_s", "timings_s", "ba_child_cpu_s")
    assert {k: v for k, v in rep1.items() if k not in skip} == {k: v for k, v in rep2.items() if k not in skip}
    assert rep1["ba_iterations"] >= 1
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(poses1, poses2))
    assert np.array_equal(xyz1, xyz2)


def test_frames_between_keyframes_are_normalised_in_the_rematching_threads(monkeypatch):
    """Frames carrying tracking's grey image (kept or prepared again): a non-keyframe's search
    image is normalised where it is matched, in the re-matching threads beside each other, not by
    the reading thread one after another; the results are those of normalising every frame as it
    is read. The compiled normalisation is within a grey level of numpy's per-pixel formula."""
    import threading
    from typing import NamedTuple

    import cv2

    import vbm.slam.refinement as refinement
    from vbm.slam.refinement import frame_poses, refine_offline

    g = cv2.GaussianBlur((np.random.default_rng(0).random((90, 130)) * 255).astype(np.uint8), (0, 0), 1.5)
    g[:20] = 3
    for sigma in (2.0, 10.0):
        gf = g.astype(np.float32)
        s = int(2 ** max(0, np.floor(np.log2(sigma / 3.0))))

        def smooth(a):
            if s == 1:
                return cv2.GaussianBlur(a, (0, 0), sigma)
            small = cv2.resize(a, (130 // s, 90 // s), interpolation=cv2.INTER_AREA)
            return cv2.resize(cv2.GaussianBlur(small, (0, 0), sigma / s), (130, 90), interpolation=cv2.INTER_LINEAR)
        d = gf - smooth(gf)
        want = np.clip(128.0 + 40.0 * d / np.sqrt(np.maximum(smooth(d * d), 0.0) + 4.0), 0, 255).astype(np.uint8)
        # the gain is taken at the blur's size and interpolated (one square root per s² pixels)
        diff = np.abs(refinement._normalize(g, sigma).astype(int) - want)
        assert diff.max() <= 1 and diff.mean() < 0.1, (sigma, diff.max(), diff.mean())

    class Prepared(NamedTuple):
        index: int
        timestamp: float
        image: np.ndarray
        gray: np.ndarray

    where: list[str] = []
    normalize = refinement._normalize

    def recording(*a, **k):
        where.append(threading.current_thread().name)
        return normalize(*a, **k)
    monkeypatch.setattr(refinement, "_normalize", recording)
    out = []
    for prepared in (False, True):
        slam, clip, cfg = _fresh_track()
        frames = [Prepared(fr.index, fr.timestamp, fr.image, slam.fe.preprocess(fr.image)) if prepared else fr
                  for fr in clip]
        where.clear()
        rep = refine_offline(slam, frames, {**cfg["refinement"], "threads": 2})
        out.append((list(where), rep, frame_poses(slam)[0]))
    (w_read, rep_read, poses_read), (w_pool, rep_pool, poses_pool) = out
    assert set(w_read) == {threading.main_thread().name}
    n_main = sum(1 for name in w_pool if name == threading.main_thread().name)    # keyframes (and a lone frame)
    assert n_main >= len(slam.map.keyframes) and len(w_pool) == len(w_read), (n_main, len(w_pool), len(w_read))
    assert any(name.startswith("vbm-refine") for name in w_pool)
    skip = ("time_s", "cpu_s", "timings_s")
    assert {k: v for k, v in rep_read.items() if k not in skip} == {k: v for k, v in rep_pool.items() if k not in skip}
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(poses_read, poses_pool))


def test_a_keyframe_is_searched_from_its_reference_images_by_the_idle_threads(monkeypatch):
    """A keyframe is re-matched alone (it changes the map): its searches from the several
    reference images run on the re-matching threads, which would be idle, not one after another
    on the reading thread; the results are those of one thread."""
    import threading

    from vbm.slam.refinement import _Matcher, frame_poses, refine_offline
    in_keyframe = threading.Event()
    where: list[str] = []
    match, klt = _Matcher.match, _Matcher._klt

    def matching(self, item, *a, **k):
        if item.kf >= 0:
            in_keyframe.set()
        try:
            return match(self, item, *a, **k)
        finally:
            in_keyframe.clear()

    def searching(self, *a, **k):
        if in_keyframe.is_set():
            where.append(threading.current_thread().name)
        return klt(self, *a, **k)
    monkeypatch.setattr(_Matcher, "match", matching)
    monkeypatch.setattr(_Matcher, "_klt", searching)
    out = []
    for threads in (1, 2):
        slam, clip, cfg = _fresh_track()
        where.clear()
        rep = refine_offline(slam, clip, {**cfg["refinement"], "threads": threads})
        out.append((list(where), rep, frame_poses(slam)[0], slam.map.xyz[slam.map.alive].copy()))
    (w1, rep1, poses1, xyz1), (w2, rep2, poses2, xyz2) = out
    assert w1 and set(w1) == {threading.main_thread().name}
    assert len(w2) == len(w1) and sum(name.startswith("vbm-refine") for name in w2) > 0.5 * len(w2)
    skip = ("time_s", "cpu_s", "timings_s")
    assert {k: v for k, v in rep1.items() if k not in skip} == {k: v for k, v in rep2.items() if k not in skip}
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(poses1, poses2))
    assert np.array_equal(xyz1, xyz2)


def test_revisit_links_a_survey_line_to_the_one_beside_it():
    """Two overlapping survey lines 0.5 m apart: the second line's frames are searched from the
    first line's keyframe images too (``revisit_keyframes``), beyond the one keyframe kept around
    a frame in time here, so the points mapped again on the second line are fused with their
    twins of the first and most of the second line's points are the first line's
    (without it: 41 fused, 56 % shared)."""
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.frontend import Frontend
    from vbm.slam.processing import scale_pixel_settings
    from vbm.slam.refinement import refine_offline
    from vbm.slam.synthetic import lawnmower_path
    from vbm.slam.system import SlamSystem
    cam = PinholeCamera(320, 240, 228.5, 228.5, 159.5, 119.5)
    speed, line_m, spacing_m = 0.025, 1.0, 0.5
    clip = PlanarClip(cam, lawnmower_path(100, speed=speed, line_m=line_m, spacing_m=spacing_m, lines=2),
                      texture_size=1024)
    cfg = scale_pixel_settings(default_config(), 0.5)
    cfg["mapping"]["async_ba"] = False
    slam = SlamSystem(Frontend(cam, cfg["frontend"]), cfg, None)
    for fr in clip:
        slam.process(fr.index, fr.timestamp, fr.image)
    slam.finish()
    rc = dict(cfg["refinement"], reference_keyframes=1)
    rep = refine_offline(slam, clip, rc)
    m = slam.map
    first, second = set(), set()
    for kf in m.keyframes.values():
        p = set(kf.pids[m.alive[kf.pids]].tolist())
        if kf.frame < line_m / speed:
            first |= p
        elif kf.frame > (line_m + spacing_m) / speed:
            second |= p
    assert len(first & second) > 0.66 * len(second), (len(first & second), len(second))
    assert rep["points_fused"] > 300, rep["points_fused"]
    assert rep["revisit_searches"] > 0


def test_a_flat_port_tracked_through_its_central_model_is_warped_too():
    """``refine_offline(approximated=True)`` (a flat port on its depth-range central model) warps the
    keyframe images as for a central camera: on the housings survey (640x480, seeds 0 1) the GoPro
    port's depth-range RPE went 0.54 / 0.60 -> 0.44 / 0.46 % with the warp (the deep glass port's
    3.46 / 2.36 -> 3.45 / 2.33 %); it was off by default (``warp_central_approximation``)."""
    from vbm.slam.refinement import refine_offline
    slam, clip, cfg = _fresh_track()
    rep = refine_offline(slam, clip, cfg["refinement"], approximated=True)
    assert rep["keyframe_images_warped"] > 0


def test_refine_pose_reaches_the_least_squares_pose_and_drops_outliers():
    """The compiled Gauss–Newton (``_gauss_newton``): from a pose ~2 cm / 0.6° off, the pose on
    the inliers is their least-squares minimum (its cost at most the true pose's, on noisy
    observations) and lies within the noise of the truth; refine_pose drops the observations
    moved 20 px away and ends near it (its second pass fits the inliers of the first)."""
    from vbm.slam.refinement import _pose_gauss_newton
    from vbm.slam.refinement import refine_pose
    rng = np.random.default_rng(5)
    X = np.c_[rng.uniform(-1, 1, (800, 2)), rng.uniform(1.5, 2.5, 800)]
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.05, -0.1, 0.2]))
    T[:3, 3] = [0.1, -0.05, 0.3]
    P = X @ T[:3, :3].T + T[:3, 3]
    xn = P[:, :2] / P[:, 2:] + rng.normal(0, 0.3 / 460, (800, 2))
    xn[:40] += 20 / 460
    T0 = np.eye(4)
    T0[:3, :3] = so3_exp(np.radians([0.4, -0.3, 0.3])) @ T[:3, :3]
    T0[:3, 3] = T[:3, 3] + [0.02, -0.01, 0.015]

    def cost(T_cw):
        Q = X[40:] @ T_cw[:3, :3].T + T_cw[:3, 3]
        return float(np.sum((Q[:, :2] / Q[:, 2:] - xn[40:]) ** 2))
    Tg = _pose_gauss_newton(T0, np.ascontiguousarray(X[40:]), np.ascontiguousarray(xn[40:]), 10)
    assert cost(Tg) <= cost(T) < 0.01 * cost(T0)
    Te, inl = refine_pose(T0, X, xn, 460.0, 2.0)
    assert not inl[:40].any() and inl[40:].mean() > 0.99
    assert cost(Te) < 1.05 * cost(Tg)
    for T_ in (Tg, Te):
        assert np.abs(T_[:3, :3] - T[:3, :3]).max() < 1e-3 and np.abs(T_[:3, 3] - T[:3, 3]).max() < 2e-3


def test_frames_whose_tracked_pose_is_good_are_searched_with_fewer_pyramid_levels():
    """``fast_klt_levels``: a non-keyframe whose tracked pose is good needs no coarse pyramid
    levels (its seeds are within the points' own error), so most frames are not searched again at
    every level, and the refined poses are as good as with every level for every frame."""
    from vbm.slam.refinement import refine_offline
    ates, reps = [], []
    for fast in (1, -1):
        slam, clip, cfg = _fresh_track()
        reps.append(refine_offline(slam, clip, {**cfg["refinement"], "fast_klt_levels": fast}))
        idx, c = _centres(slam)
        ates.append(_ate(c, clip.T_wc[idx, :3, 3]))
    n_other = reps[0]["frames_rematched"] - len(slam.map.keyframes)
    assert reps[0]["frames_searched_at_all_levels"] < 0.5 * n_other, (reps[0]["frames_searched_at_all_levels"], n_other)
    assert reps[1]["frames_searched_at_all_levels"] == 0
    assert ates[0] < 1.2 * ates[1], ates


def test_views_that_need_no_warp_are_decided_without_a_homography_fit(monkeypatch):
    """``_Matcher._homography``: the points' least-squares affine map decides the views that turn
    or scale by well under ``warp_min_change`` (most of a video's), so OpenCV's homography fit (3/4
    of those fits were discarded) runs only near or past the limit; the decisions are the fit's."""
    import cv2
    from vbm.slam import refinement as R

    rng = np.random.default_rng(3)
    p0 = rng.uniform(20, 620, (400, 2))

    def view(deg: float, scale: float) -> np.ndarray:
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        return (p0 - 320) @ (scale * np.array([[c, -s], [s, c]])).T + 320 + [4.0, -3.0]

    m = R._Matcher.__new__(R._Matcher)
    m.warp_min_change = 0.03
    calls = []
    fit = cv2.findHomography
    monkeypatch.setattr(R.cv2, "findHomography", lambda *a: calls.append(1) or fit(*a))
    assert m._homography(p0, view(0.3, 1.002)) is None and not calls      # a video's next view: no fit
    assert m._homography(p0, view(4.0, 1.0)) is not None and calls        # a survey's turn: fitted and warped
    # the affine measure is the linear part of the least-squares map, as numpy's solve gives it
    q = view(1.2, 1.01) + rng.normal(0, 0.05, p0.shape)
    P, Q = p0 - p0.mean(0), q - q.mean(0)
    A = np.linalg.solve(P.T @ P, P.T @ Q).T
    assert abs(R._affine_change(p0, q) - np.linalg.norm(A - np.eye(2), 2)) < 1e-9
    assert R._affine_change(np.zeros((5, 2)), np.zeros((5, 2))) == np.inf   # no spread: the fit decides



def test_frames_outside_the_ba_are_searched_beside_it_and_the_ba_is_unchanged(monkeypatch):
    """``defer_mb``: a non-keyframe outside the global BA (its observations serve its own pose
    only) is searched after the pass while the local-BA child solves the BA, from the keyframe
    images it would have been searched from in its turn. The BA's problem does not change, so the
    keyframes and points are those of ``defer_mb: 0`` to the bit; the frames searched later are
    located as well (they see the map as the pass left it) and none is lost."""
    from vbm.slam.optimizer import BAWorker
    from vbm.slam.refinement import _Matcher, frame_poses, refine_offline
    in_flight: list[bool] = []
    match = _Matcher.match
    worker: list[BAWorker] = []

    def recording(self, item, *a, **k):
        if item.kf < 0 and worker:
            in_flight.append(worker[0].pending is not None)
        return match(self, item, *a, **k)
    monkeypatch.setattr(_Matcher, "match", recording)
    out = []
    for defer_mb in (0, 256):
        slam, clip, cfg = _fresh_track()
        gt = clip.T_wc[:, :3, 3]
        w = BAWorker()
        worker[:] = [w]
        in_flight.clear()
        try:
            rep = refine_offline(slam, clip, {**cfg["refinement"], "ba_max_frames": 10, "defer_mb": defer_mb},
                                 ba_worker=w)
        finally:
            w.close()
        idx, C = _centres(slam)
        kf_T = {k: kf.T_cw.copy() for k, kf in slam.map.keyframes.items()}
        out.append((rep, frame_poses(slam)[0], kf_T, slam.map.xyz[slam.map.alive].copy(), _ate(C, gt[idx]),
                    sum(in_flight)))
    (rep0, poses0, kf0, xyz0, ate0, fl0), (rep1, poses1, kf1, xyz1, ate1, fl1) = out
    assert rep0["frames_rematched_beside_ba"] == 0 and fl0 == 0
    n = rep1["frames_rematched_beside_ba"]
    assert n >= 20 and fl1 >= n, (n, fl1)          # each searched while the child held the BA
    assert rep0["ba_observations"] == rep1["ba_observations"] and rep0["frames_in_ba"] == rep1["frames_in_ba"]
    assert kf0.keys() == kf1.keys() and all(np.array_equal(kf0[k], kf1[k]) for k in kf0)
    assert np.array_equal(xyz0, xyz1)
    assert rep1["frame_poses_refined"] == rep0["frame_poses_refined"]
    assert sum(p is not None for p in poses1) == sum(p is not None for p in poses0)
    assert ate1 < 1.1 * ate0 + 1e-4, (ate0, ate1)
