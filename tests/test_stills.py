"""Stills mode (``vbm.slam.stills``): low-rate stills under moving light registered by SfM."""
from __future__ import annotations

import json

import cv2
import numpy as np

from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam.run import default_config
from vbm.slam.stills import frame_rate, wanted
from vbm.slam.synthetic import PlanarClip, look_down_pose


def _light(i: int, shape: tuple[int, int]) -> np.ndarray:
    """A caustic-like light net of still ``i``: bright ridges of a smooth random field, new every still."""
    rng = np.random.default_rng(1000 + i)
    n = cv2.resize(rng.standard_normal((shape[0] // 24, shape[1] // 24)).astype(np.float32), shape[::-1],
                   interpolation=cv2.INTER_CUBIC)
    ridge = np.exp(-(n / 0.25) ** 2)               # thin bright lines where the field crosses zero
    return (0.55 + 0.9 * ridge)[..., None]


def test_wanted_only_for_low_rate_input_tracking_posed_too_little_of():
    sc = default_config()["stills"]
    assert not wanted(30.0, 450, 100, sc)[0]                 # video: never
    assert not wanted(1.0, 281, 281, sc)[0]                  # a low-rate survey tracking handles: never
    assert wanted(1.0, 220, 44, sc)[0]                       # the pool sequence: 44 of 220 posed
    assert not wanted(1.0, 220, 44, {**sc, "enabled": False})[0]
    assert abs(frame_rate(np.arange(10) * 1.0) - 1.0) < 1e-9


def test_stills_under_moving_light_are_registered_whole(tmp_path):
    """12 stills 1 s apart, 0.22 m apart at 1.1-1.3 m over a textured floor, each under a light net of its
    own: the stills mode registers them all in one model, at their true positions up to a Sim(3)."""
    from vbm.camera.pinhole import PinholeCamera
    from vbm.io.camera_file import save_camera
    from vbm.slam import track_video
    from vbm.io.trajectory import read_trajectory_table

    cam = PinholeCamera(480, 320, 330.0, 330.0, 239.5, 159.5)
    n = 12
    T_wc = np.array([look_down_pose(-1.2 + 0.22 * i, 0.08 * np.sin(i / 2.0), 1.2 + 0.1 * np.sin(i / 3.0),
                                    yaw=0.05 * np.sin(i / 4.0), roll=0.04 * np.sin(i / 2.5)) for i in range(n)])
    clip = PlanarClip(cam, T_wc, fps=1.0, texture_size=1024, metres_per_texel=0.004)
    folder = tmp_path / "stills"
    folder.mkdir()
    for i in range(n):
        img = clip.render(i).astype(np.float32) * _light(i, (cam.height, cam.width))
        cv2.imwrite(str(folder / f"IMG_{i:04d}.jpg"), np.clip(img, 0, 255).astype(np.uint8))
    save_camera(tmp_path / "camera.yaml", cam)
    # tracking may pose much of this clip: the stills mode is made to run whatever it posed
    cfg = {"stills": {"min_main_fraction": 1.01}, "outputs": {"colmap_images": False}}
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


def _floor_views(T_wc: np.ndarray, f: float, c: np.ndarray, n_pts: int = 400, seed: int = 0):
    """Pixels [n_pts,2] of one random patch of floor (z = 0) in each camera ``T_wc`` [n,4,4]."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2.0, 3.0, n_pts), rng.uniform(-1.0, 1.0, n_pts), np.zeros(n_pts)]
    out = []
    for T in T_wc:
        Xc = (X - T[:3, 3]) @ T[:3, :3]
        out.append(f * Xc[:, :2] / Xc[:, 2:3] + c)
    return out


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
    from vbm.slam.stills import _colmap_camera, verify_pair

    cam = PinholeCamera(640, 360, 400.0, 400.0, 319.5, 179.5)
    pc = _colmap_camera(cam)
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


def test_a_model_contradicting_another_on_shared_stills_is_refused():
    """Two models of the same 10 stills: the true one, and one whose scale collapses half-way (the
    later stills at one place: what a wrong homography decomposition grown by PnP gave on the pool
    proxy at 0.5 Hz). The collapsed one is refused, whichever comes first; a model that only differs
    by a Sim(3) is kept."""
    from vbm.slam.sift_pair import SiftFeatures
    from vbm.slam.stills import StillsFeatures, refuse_conflicting_models

    f, c = 400.0, np.array([319.5, 179.5])
    n = 10
    T = np.array([look_down_pose(0.3 * i, 0.05 * np.sin(i), 1.2, yaw=0.05 * i) for i in range(n)])
    px = _floor_views(T, f, c)
    stills = []
    for i in range(n):
        s = SiftFeatures.__new__(SiftFeatures)
        s.px, s.desc = px[i], np.zeros((len(px[i]), 128), np.float32)
        stills.append(StillsFeatures(i, float(i), s, np.zeros((len(px[i]), 3), np.uint8)))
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
