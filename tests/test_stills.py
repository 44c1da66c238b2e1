"""Stills mode (``vbm.slam.stills``): low-rate stills under moving light registered by SfM."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam.run import default_config
from vbm.slam.stills.mode import choose, frame_rate, wanted
from vbm.slam.synthetic import PlanarClip, look_down_pose


def _light(i: int, shape: tuple[int, int]) -> np.ndarray:
    """A caustic-like light net of still ``i``: bright ridges of a smooth random field, new every still."""
    rng = np.random.default_rng(1000 + i)
    n = cv2.resize(rng.standard_normal((shape[0] // 24, shape[1] // 24)).astype(np.float32), shape[::-1],
                   interpolation=cv2.INTER_CUBIC)
    ridge = np.exp(-(n / 0.25) ** 2)               # thin bright lines where the field crosses zero
    return (0.55 + 0.9 * ridge)[..., None]


def _floor_clip(n: int = 12) -> tuple[Any, np.ndarray, PlanarClip]:
    """``n`` stills 1 s and ~0.22 m apart at 1.1-1.3 m over a textured floor: (camera, T_wc, clip)."""
    from vbm.camera.pinhole import PinholeCamera
    cam = PinholeCamera(480, 320, 330.0, 330.0, 239.5, 159.5)
    T_wc = np.array([look_down_pose(-1.2 + 0.22 * i, 0.08 * np.sin(i / 2.0), 1.2 + 0.1 * np.sin(i / 3.0),
                                    yaw=0.05 * np.sin(i / 4.0), roll=0.04 * np.sin(i / 2.5)) for i in range(n)])
    return cam, T_wc, PlanarClip(cam, T_wc, fps=1.0, texture_size=1024, metres_per_texel=0.004)


def _write_stills(clip: Any, cam: Any, n: int, tmp_path: Path) -> Path:
    """The clip's first ``n`` frames under their own light nets as JPEG stills in tmp_path/stills, and
    tmp_path/camera.yaml; the stills folder."""
    from vbm.io.camera_file import save_camera
    folder = tmp_path / "stills"
    folder.mkdir()
    for i in range(n):
        img = clip.render(i).astype(np.float32) * _light(i, (cam.height, cam.width))
        cv2.imwrite(str(folder / f"IMG_{i:04d}.jpg"), np.clip(img, 0, 255).astype(np.uint8))
    save_camera(tmp_path / "camera.yaml", cam)
    return folder


def test_wanted_only_for_low_rate_input_tracking_posed_too_little_of():
    sc = default_config()["stills"]
    assert not wanted(30.0, 450, 100, sc)[0]                 # video: never
    assert not wanted(1.0, 281, 281, sc)[0]                  # a low-rate survey tracking handles: never
    assert wanted(1.0, 220, 44, sc)[0]                       # the pool sequence: 44 of 220 posed
    assert not wanted(1.0, 220, 44, {**sc, "enabled": False})[0]
    assert abs(frame_rate(np.arange(10) * 1.0) - 1.0) < 1e-9


def test_the_sfm_replaces_tracking_only_where_it_poses_more_and_its_largest_model_is_no_smaller():
    # the 1 fps reef survey seed 0: tracking posed every frame in 9 maps (main 187), the SfM 260 in 5 (largest 246)
    assert not choose([187, 60, 9, 6, 5, 5, 4, 3, 2], [246, 6, 4, 2, 2], 3)[0]
    # the pool proxy: tracking's maps of 2-7 frames, the SfM's two models of every still
    assert choose([7, 5, 4, 3, 2, 2, 2], [122, 98], 3)[0]
    assert choose([2], [31, 23, 18, 15], 3)[0]
    assert not choose([100], [60, 30, 5], 3)[0]          # more frames, but a smaller largest model
    assert not choose([100, 50], [120, 20], 3)[0]        # a larger largest model, but fewer frames
    assert not choose([50, 50], [50, 50], 3)[0]          # ties: tracking
    assert choose([50, 50], [100], 3)[0]                 # as many frames, in one model
    assert choose([2, 2, 2], [3], 3)[0]                  # maps of fewer than min_size frames do not count
    keep, why = choose([187, 60, 9, 6], [246, 6], 3)
    assert not keep and why.startswith("tracking") and "262 in 4 maps" in why


def test_stills_under_moving_light_are_registered_whole(tmp_path):
    """12 stills 1 s apart, 0.22 m apart at 1.1-1.3 m over a textured floor, each under a light net of its
    own: the stills mode registers them all in one model, at their true positions up to a Sim(3); given
    the altitude of the first still (--altitude 1.2), that model is in metres and run.json says so."""
    from vbm.io.trajectory import read_trajectory_table
    from vbm.slam import track_video

    cam, T_wc, clip = _floor_clip()
    n = len(T_wc)
    folder = _write_stills(clip, cam, n, tmp_path)
    # tracking may pose much of this clip: the stills mode is made to run whatever it posed
    cfg = {"stills": {"min_main_fraction": 1.01}, "outputs": {"colmap_images": False}, "scale": {"altitude_m": 1.2}}
    out = tmp_path / "run"
    track_video(str(folder), tmp_path / "camera.yaml", cfg, out, fps=1.0)
    info = json.loads((out / "run.json").read_text())
    assert info["stills"]["ran"] and info["stills"]["used"], info["stills"]
    t = read_trajectory_table(out / "trajectory.csv")
    main = (t["segment"].to_numpy(float) == 0) & t["x"].notna().to_numpy()
    assert main.sum() >= n - 2                  # 10 of 12 with the UNCALIBRATED pairs refused, 12 with them
    est = t[["x", "y", "z"]].to_numpy(float)[main]
    ref = T_wc[t["frame"].to_numpy(int)[main], :3, 3]
    R, tr, s = umeyama_alignment(est, ref, with_scale=True)
    err = np.linalg.norm((s * (R @ est.T)).T + tr - ref, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.02                 # metres, over a 2.4 m path
    sc = info["scale"]
    assert sc["metric"] and sc["source"] == "altitude", sc
    # in metres, where the model's first still (as tracking's first keyframe) is at the given altitude: its true
    # height, over the floor, is 1.2 m for still 0 (the model may start a still or two later, 1.21-1.26 m)
    first = sc["stills_models"][0]["first_frame"]
    assert first == int(t["frame"].to_numpy(int)[main].min())
    assert abs(s * 1.2 / T_wc[first, 2, 3] - 1.0) < 0.03, (s, first)


def _floor_views(T_wc: np.ndarray, f: float, c: np.ndarray, n_pts: int = 400, seed: int = 0):
    """Pixels [n_pts,2] of one random patch of floor (z = 0) in each camera ``T_wc`` [n,4,4]."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2.0, 3.0, n_pts), rng.uniform(-1.0, 1.0, n_pts), np.zeros(n_pts)]
    out = []
    for T in T_wc:
        Xc = (X - T[:3, 3]) @ T[:3, :3]
        out.append(f * Xc[:, :2] / Xc[:, 2:3] + c)
    return out


def _still(i: int, px: np.ndarray):
    """A still of keypoints ``px`` [K,2] without descriptors (what the checks and the database use)."""
    from vbm.slam.stills.features import StillsFeatures
    return StillsFeatures(i, float(i), np.asarray(px, np.float32), np.zeros((len(px), 128), np.uint8),
                          np.zeros((len(px), 3), np.uint8))


class _Normalise:
    def __init__(self, f: float, c: np.ndarray):
        self.f, self.c = f, c

    def normalize(self, px: np.ndarray) -> np.ndarray:
        return (np.asarray(px, float) - self.c) / self.f


def test_a_pair_only_a_fundamental_matrix_explains_is_refused():
    """Chance matches (random pixels paired at random: repetitive tiles matched to the wrong tile) are
    refused even where RANSAC finds enough F inliers among them; true matches of a floor are kept."""
    from vbm._pycolmap import pycolmap
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.stills.matching import colmap_camera, verify_pair

    cam = PinholeCamera(640, 360, 400.0, 400.0, 319.5, 179.5)
    pc = colmap_camera(cam)
    opt = pycolmap.TwoViewGeometryOptions()
    opt.ransac.random_seed = 0
    T = np.array([look_down_pose(0.0, 0.0, 1.2), look_down_pose(0.3, 0.05, 1.2, yaw=0.1)])
    a, b = _floor_views(T, 400.0, np.array([319.5, 179.5]))
    _, inl = verify_pair(pc, a, b, opt, 15)
    assert inl is not None and len(inl) > 0.95 * len(a)
    rng = np.random.default_rng(3)
    uncal = 0
    for trial in range(6):
        pa = rng.uniform([0, 0], [640, 360], (120, 2))
        pb = rng.uniform([0, 0], [640, 360], (120, 2))
        tvg, inl = verify_pair(pc, pa, pb, opt, 15)
        assert inl is None or len(inl) < 15
        uncal += int(tvg is not None)
    assert uncal >= 1          # RANSAC did find 15+ F inliers among chance matches, and they were refused


def test_ransac_bounded_by_the_ratio_a_pair_needs_gives_the_full_verification_s_outcome():
    """``verify_pair`` bounds RANSAC's trials by the inlier ratio a pair must have to pass
    (min_inliers of its matches): pairs at or near that bound (15 true matches of a 3D scene among
    24, 16 among 28, ...) and chance matches get the outcome, configuration and inliers of pycolmap's
    full 10000-trial verification, and the caller's options are left as they were."""
    from vbm._pycolmap import pycolmap
    from vbm.camera.pinhole import PinholeCamera
    from vbm.io.camera_file import COLMAP_PIXEL_OFFSET
    from vbm.slam.stills.matching import colmap_camera, verify_pair

    cam = PinholeCamera(640, 360, 400.0, 400.0, 319.5, 179.5)
    pc = colmap_camera(cam)
    opt = pycolmap.TwoViewGeometryOptions()
    opt.ransac.random_seed = 0
    rng = np.random.default_rng(5)
    T = [look_down_pose(0.0, 0.0, 1.0), look_down_pose(0.25, 0.05, 1.05, yaw=0.08, roll=0.03)]
    n_passed = 0
    for n, k in ((24, 15), (30, 20), (45, 25), (28, 16), (60, 0)):      # matches, of which true
        X = np.c_[rng.uniform(-0.5, 0.5, k), rng.uniform(-0.3, 0.3, k), rng.uniform(-0.6, 0.2, k)]
        views = []
        for Twc in T:
            Xc = (X - Twc[:3, 3]) @ Twc[:3, :3]
            views.append(400.0 * Xc[:, :2] / Xc[:, 2:3] + np.array([319.5, 179.5]))
        a = np.r_[views[0], rng.uniform([0, 0], [640, 360], (n - k, 2))]
        b = np.r_[views[1], rng.uniform([0, 0], [640, 360], (n - k, 2))]
        tvg, inl = verify_pair(pc, a, b, opt, 15)
        assert opt.ransac.min_inlier_ratio == 0.25          # restored
        idx = np.c_[np.arange(n), np.arange(n)].astype(np.uint32)
        full = pycolmap.estimate_calibrated_two_view_geometry(pc, a + COLMAP_PIXEL_OFFSET, pc, b + COLMAP_PIXEL_OFFSET,
                                                              idx, opt)
        full_inl = full.inlier_matches
        if tvg is None:
            assert full_inl is None or len(full_inl) < 15
            continue
        assert int(tvg.config) == int(full.config)
        np.testing.assert_array_equal(np.asarray(tvg.inlier_matches), np.asarray(full_inl))
        if inl is not None:
            n_passed += 1
            assert set(range(k)) <= set(inl.tolist())
    assert n_passed >= 2          # some pairs at the bound did pass (the test covers the accepted case)


def test_a_model_contradicting_another_on_shared_stills_is_refused():
    """Two models of the same 10 stills: the true one, and one whose scale collapses half-way (the
    later stills at one place: what a wrong homography decomposition grown by PnP gave on the pool
    proxy at 0.5 Hz). The collapsed one is refused, whichever comes first; a model that only differs
    by a Sim(3) is kept."""
    from vbm.slam.stills.checks import refuse_conflicting_models

    f, c = 400.0, np.array([319.5, 179.5])
    n = 10
    T = np.array([look_down_pose(0.3 * i, 0.05 * np.sin(i), 1.2, yaw=0.05 * i) for i in range(n)])
    px = _floor_views(T, f, c)
    stills = []
    for i in range(n):
        stills.append(_still(i, px[i]))
    idx = np.arange(len(px[0]))
    pairs = {(i, j): (idx, idx) for i in range(n) for j in range(i + 1, min(n, i + 4))}
    cfg = {"max_overlap_misfit": 0.5, "verify_max_error_px": 4.0}
    S = np.eye(4)
    S[:3, :3] = 2.0 * np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    S[:3, 3] = [5.0, -1.0, 0.5]
    sim = {i: S @ T[i] for i in range(n)}
    for t in sim.values():
        t[:3, :3] /= 2.0                                           # a rotation again, the scale on the centres
    true = {i: T[i] for i in range(n)}
    kept, overlaps, refused = refuse_conflicting_models([true, sim], stills, pairs, _Normalise(f, c), f, cfg)
    assert kept == [0, 1] and not refused and overlaps[0]["misfit_steps"] < 0.01
    collapsed = {i: T[min(i, 5)].copy() for i in range(n)}
    for i in range(6, n):
        collapsed[i][:3, 3] += 0.01 * (i - 5)
    for order in ([true, collapsed], [collapsed, true]):
        kept, overlaps, refused = refuse_conflicting_models(order, stills, pairs, _Normalise(f, c), f, cfg)
        assert [order[k] is true for k in kept] == [True] and len(refused) == 1, (overlaps, refused)


def _synthetic_database(tmp_path, n: int = 14, seed: int = 0):
    """A COLMAP database of ``n`` stills 0.25 m apart at 1.2 m over a floor with 3 cm of relief, each
    still's keypoints the projections (0.3 px noise) of the floor points it sees, every pair within 4
    stills matched and verified by ``match_and_verify``'s own ``verify_pair``: (db path, image ids,
    pair inliers, camera-to-world [n,4,4], the stills, the mapper's config)."""
    from vbm._pycolmap import pycolmap
    from vbm.camera.pinhole import PinholeCamera
    from vbm.slam.stills.matching import colmap_camera, verify_pair, write_images

    rng = np.random.default_rng(seed)
    cam = PinholeCamera(640, 360, 400.0, 400.0, 319.5, 179.5)
    T = np.array([look_down_pose(0.25 * i, 0.1 * np.sin(i / 3.0), 1.2 + 0.1 * np.sin(i / 4.0), yaw=0.04 * np.sin(i),
                                 roll=0.03 * np.cos(i / 2.0)) for i in range(n)])
    X = np.c_[rng.uniform(-1.2, 0.25 * n + 1.0, 6000), rng.uniform(-1.0, 1.2, 6000), rng.uniform(-0.03, 0.03, 6000)]
    seen, px = [], []
    for Twc in T:
        Xc = (X - Twc[:3, 3]) @ Twc[:3, :3]
        p = 400.0 * Xc[:, :2] / Xc[:, 2:3] + np.array([319.5, 179.5])
        ok = np.flatnonzero((p[:, 0] > 5) & (p[:, 0] < 635) & (p[:, 1] > 5) & (p[:, 1] < 355))
        seen.append(ok)
        px.append(p[ok] + rng.normal(0.0, 0.3, (len(ok), 2)))
    pc = colmap_camera(cam)
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(db_path))
    ids = write_images(db, pc, [f"{i:06d}" for i in range(n)], px)
    stills = []
    for i in range(n):
        stills.append(_still(i, px[i]))
    opt = pycolmap.TwoViewGeometryOptions()
    opt.ransac.random_seed = 0
    pairs = {}
    for i in range(n):
        for j in range(i + 1, min(n, i + 5)):
            _, ia, ib = np.intersect1d(seen[i], seen[j], return_indices=True)
            if len(ia) < 30:
                continue
            M = np.c_[ia, ib].astype(np.uint32)
            db.write_matches(ids[i], ids[j], M)
            tvg, inl = verify_pair(pc, px[i][ia], px[j][ib], opt, 15)
            tvg.inlier_matches = M[inl]
            db.write_two_view_geometry(ids[i], ids[j], tvg)
            pairs[(i, j)] = (ia[inl], ib[inl])
    db.close()
    cfg = {**default_config()["stills"], "threads": 1, "merge": True}
    return db_path, ids, pairs, T, stills, cfg, cam


def _ate(rec, T_true) -> tuple[int, float]:
    from vbm.slam.stills.mapping import camera_to_world
    ims = [rec.image(i) for i in rec.reg_image_ids()]
    est = np.array([camera_to_world(im)[:3, 3] for im in ims])
    ref = T_true[[int(im.name) for im in ims], :3, 3]
    R, tr, s = umeyama_alignment(est, ref, with_scale=True)
    return len(ims), float(np.sqrt(np.mean(np.sum(((s * (R @ est.T)).T + tr - ref) ** 2, 1))))


def test_two_models_linked_by_verified_pairs_are_joined(tmp_path):
    """The stills' first and second halves mapped apart (each model in its own frame and scale, as
    the mapper leaves them where a still fails to register) and joined by ``merge_models``: one
    model of every still at its true place up to a Sim(3); with no pair between the halves, none."""
    from vbm._pycolmap import pycolmap
    from vbm.slam.stills.mapping import mapper_options
    from vbm.slam.stills.merge import merge_all, merge_models

    db_path, ids, pairs, T, stills, cfg, _ = _synthetic_database(tmp_path)
    n = len(ids)
    halves = []
    for names in ([f"{i:06d}" for i in range(8)], [f"{i:06d}" for i in range(7, n)], [f"{i:06d}" for i in range(8, n)]):
        mo = mapper_options(cfg)
        mo.image_names = names
        out = tmp_path / f"sparse_{len(halves)}"
        out.mkdir()
        recs = pycolmap.incremental_mapping(str(db_path), str(tmp_path), str(out), mo)
        halves.append(max(recs.values(), key=lambda r: r.num_reg_images()))
    assert [h.num_reg_images() for h in halves] == [8, n - 7, n - 8]
    for b in halves[1:]:                                          # linked by still 7, or by pairs only
        m, rec = merge_models(halves[0], b, db_path, ids, pairs, mapper_options(cfg), cfg)
        assert m is not None and rec["sim3_inliers"] >= 30, rec
        k, ate = _ate(m, T)
        assert k == n and ate < 0.01, (k, ate)                     # metres, over a 3.3 m path
    models, tried = merge_all(halves[:2], db_path, ids, pairs, cfg)
    assert len(models) == 1 and models[0].num_reg_images() == n and tried[0]["joined"], tried
    apart = {p: v for p, v in pairs.items() if p[1] < 8 or p[0] >= 8}  # no pair across the halves
    assert merge_models(halves[0], halves[2], db_path, ids, apart, mapper_options(cfg), cfg)[0] is None


def _reconstruction(T_wc: np.ndarray, X: np.ndarray, shrink_from: int | None = None, scale: float = 0.1):
    """A pycolmap reconstruction of cameras ``T_wc`` [n,4,4] over floor points ``X`` [M,3], each
    camera observing the points in its view; with ``shrink_from`` the cameras from that index on,
    and copies of the points they see, shrunk by ``scale`` about the camera before: a model whose
    scale collapsed (self-consistent, as the mapper leaves one)."""
    from vbm._pycolmap import pycolmap
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=360, params=[400.0, 400.0, 320.0, 180.0], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    P = T_wc[shrink_from - 1, :3, 3] if shrink_from is not None else None
    tracks: dict[tuple[int, bool], list[tuple[int, int]]] = {}
    for i, T in enumerate(T_wc):
        Xc = (X - T[:3, 3]) @ T[:3, :3]
        uv = 400.0 * Xc[:, :2] / Xc[:, 2:3] + np.array([320.0, 180.0])
        vis = np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 360))
        late = shrink_from is not None and i >= shrink_from
        C = P + scale * (T[:3, 3] - P) if late else T[:3, 3]
        R = T[:3, :3]
        im = pycolmap.Image(name=f"{i:06d}", keypoints=uv[vis], camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ C))
        for k, p in enumerate(vis):
            tracks.setdefault((int(p), late), []).append((i + 1, k))
    for (p, late), els in tracks.items():
        if len(els) < 2:
            continue
        xyz = P + scale * (X[p] - P) if late else X[p]
        tr = pycolmap.Track()
        for iid, k in els:
            tr.add_element(iid, k)
        rec.add_point3D(xyz, tr)
    return rec


def test_a_model_whose_scale_collapsed_is_cut_where_it_did():
    """14 stills 0.25 m apart at 1.2 m: a model whose last 5 stills (and what they see) shrank to a
    tenth has those 5 cut out, the true model keeps every still; a diver who stops (steps ~0 at the
    same height) or swims down to 0.3 m at the same pace is not a collapse; a model mostly collapsed
    is refused whole."""
    from vbm.slam.stills.checks import collapsed_stills, repair_collapse

    rng = np.random.default_rng(0)
    n = 14
    X = np.c_[rng.uniform(-1.5, 0.25 * n + 1.2, 4000), rng.uniform(-1.0, 1.2, 4000), np.zeros(4000)]
    T = np.array([look_down_pose(0.25 * i, 0.1 * np.sin(i / 3.0), 1.2, yaw=0.04 * np.sin(i)) for i in range(n)])
    cfg = {**default_config()["stills"]}
    assert collapsed_stills(_reconstruction(T, X), cfg)[:2] == ([], [])
    bad = _reconstruction(T, X, shrink_from=9)
    ids, high, ratios = collapsed_stills(bad, cfg)
    assert sorted(ids) == [10, 11, 12, 13, 14] and not high, ratios                  # image ids = still + 1
    cut, rec = repair_collapse(bad, cfg)
    assert rec["action"] == "cut" and sorted(cut.reg_image_ids()) == list(range(1, 10))
    stop = T.copy()
    stop[9:, :3, 3] = T[8, :3, 3] + 0.01 * np.arange(1, n - 8)[:, None] * np.array([1.0, 0, 0])
    assert collapsed_stills(_reconstruction(stop, X), cfg)[:2] == ([], [])
    down = T.copy()
    down[9:, 2, 3] = 0.3
    assert collapsed_stills(_reconstruction(down, X), cfg)[:2] == ([], [])
    m, rec = repair_collapse(_reconstruction(T, X, shrink_from=4), cfg)
    assert m is None and rec["action"] == "refused", rec


def test_models_are_scaled_by_the_altitude_or_by_fiducials_seen_in_their_stills():
    """A model in map units (the true one shrunk by 0.37) is put back in metres by the altitude of its
    first still (its median depth), or by a 20 cm marker on the floor seen in its stills
    (``vbm.slam.marker_scale.map_scale``); a model whose stills saw no fiducial stays in map units and
    run.json's ``scale`` then says the result is not metric."""
    from vbm.markers.detection import Observations
    from vbm.slam.stills.mapping import camera_to_world
    from vbm.slam.stills.scale import scale_info, scale_models

    rng = np.random.default_rng(0)
    n, c_true = 10, 0.37
    f, c = 400.0, np.array([320.0, 180.0])
    X = np.c_[rng.uniform(-1.5, 0.25 * n + 1.2, 3000), rng.uniform(-1.0, 1.2, 3000), np.zeros(3000)]
    T = np.array([look_down_pose(0.25 * i, 0.1 * np.sin(i / 3.0), 1.2 + 0.1 * np.sin(i / 2.0), yaw=0.04 * i)
                  for i in range(n)])
    Tu = T.copy()
    Tu[:, :3, 3] *= c_true                                     # metres -> map units: x 0.37
    corners = np.array([[-0.1, 0.1, 0], [0.1, 0.1, 0], [0.1, -0.1, 0], [-0.1, -0.1, 0]]) + [1.1, 0.05, 0.0]
    layout = corners - corners.mean(0)                         # its size, not its place, counts
    stills = []
    for i in range(n):
        Xc = (corners - T[i, :3, 3]) @ T[i, :3, :3]
        px = f * Xc[:, :2] / Xc[:, 2:3] + c
        seen = bool(np.all((px > 0) & (px < [640, 360])))
        stills.append(_still(i, np.zeros((0, 2))))
        stills[-1].fiducials = Observations(px, layout, [("DICT_4X4_50:3", 0, 4)], 1) if seen else None
    assert sum(s.fiducials is not None for s in stills) >= 3
    fe = _Normalise(f, c)

    def model():
        return _reconstruction(Tu, X * c_true)

    def centres(rec):
        return np.array([camera_to_world(rec.image(i + 1))[:3, 3] for i in range(n)])
    for kind in ("altitude", "markers"):
        rec = model()
        out = scale_models([rec], stills, fe, 1.2 if kind == "altitude" else None, kind == "markers")
        assert len(out) == 1 and "metres_per_unit" in out[0], out
        assert np.allclose(centres(rec), T[:, :3, 3], atol=1e-3 if kind == "altitude" else 1e-6), kind
    for s_ in stills:
        s_.fiducials = None
    rec = model()
    out = scale_models([rec], stills, fe, None, True)
    assert out[0]["without_markers"] and np.allclose(centres(rec), Tu[:, :3, 3])
    cfg = default_config()
    info = scale_info({**cfg, "scale": {**cfg["scale"], "markers_layout": "layout.yaml"}}, out)
    assert info["metric"] is False and info["source"] == "markers"
    assert scale_info(cfg, [])["metric"] is False


@pytest.mark.slow
def test_stills_with_a_fiducial_of_known_size_are_in_metres(tmp_path):
    """The 12 stills under moving light over a floor with a 20 cm ArUco marker in the middle of the path
    (seen in ~7 of them), tracked with --scale-markers: the stills mode's model is scaled by the marker's
    size (every still that saw it, ``map_scale``) and is in metres within 3 %."""
    import yaml

    from vbm.io.trajectory import read_trajectory_table
    from vbm.slam import track_video

    cam, T_wc, clip = _floor_clip()
    n = len(T_wc)
    size, x0, y0 = 0.2, 0.1, -0.1                       # metres: the marker's side and its corner of least x, y
    k = int(round(size / clip.metres_per_texel))
    pattern = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), 3, k)
    o = clip.texture_size * clip.metres_per_texel / 2
    u0, v0 = int(round((x0 + o) / clip.metres_per_texel)), int(round((y0 + o) / clip.metres_per_texel))
    m = 8                                               # white quiet zone, texels
    clip.texture[v0 - m:v0 + k + m, u0 - m:u0 + k + m] = 235
    # texture rows run along +y, which the look-down camera shows upwards: the pattern's first row at +y
    clip.texture[v0:v0 + k, u0:u0 + k] = pattern[::-1, :, None]
    corners = [[x0, y0 + size, 0.0], [x0 + size, y0 + size, 0.0], [x0 + size, y0, 0.0], [x0, y0, 0.0]]
    layout = tmp_path / "markers_layout.yaml"
    layout.write_text(yaml.safe_dump({"dictionary": "DICT_4X4_50", "markers": [{"id": 3, "size": size,
                                                                                "corners": corners}]}))
    folder = _write_stills(clip, cam, n, tmp_path)
    cfg = {"stills": {"min_main_fraction": 1.01}, "outputs": {"colmap_images": False},
           "scale": {"markers_layout": str(layout)}}
    out = tmp_path / "run"
    track_video(str(folder), tmp_path / "camera.yaml", cfg, out, fps=1.0)
    info = json.loads((out / "run.json").read_text())
    assert info["stills"]["used"], info["stills"]
    sc = info["scale"]
    assert sc["metric"] and sc["source"] == "markers" and sc["stills_models"][0]["stills_with_fiducials"] >= 3, sc
    t = read_trajectory_table(out / "trajectory.csv")
    main = (t["segment"].to_numpy(float) == 0) & t["x"].notna().to_numpy()
    est = t[["x", "y", "z"]].to_numpy(float)[main]
    ref = T_wc[t["frame"].to_numpy(int)[main], :3, 3]
    s = umeyama_alignment(est, ref, with_scale=True)[2]
    assert abs(s - 1.0) < 0.03, (s, sc)
