"""Flat-port refraction in tracking: the depth-range central model, exact corrections, metric outputs."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from vbm.camera.flatport import FlatPortCamera, housing_preset
from vbm.camera.pinhole import PinholeCamera
from vbm.slam.synthetic import PlanarClip, look_down_pose


def tube_camera(width: int = 480, height: int = 360, hfov_deg: float = 70.0) -> FlatPortCamera:
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    lens = PinholeCamera(width, height, f, f, (width - 1) / 2, (height - 1) / 2)
    return FlatPortCamera(lens, housing_preset("tube_housing_acrylic"))


class RayPlanarClip(PlanarClip):
    """``PlanarClip`` through any camera's rays (a flat port's exact refraction): every pixel's
    water ray meets the plane z = 0; the texture is read from the mip level that matches the
    pixel footprint there (no aliasing when the camera rises)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        w, h = self.camera.image_size
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        self._o, self._d = self.camera.unproject(np.stack([u.ravel(), v.ravel()], 1))
        self._mips = [self.texture]
        while self._mips[-1].shape[0] > 256:
            self._mips.append(cv2.pyrDown(self._mips[-1]))

    def render(self, i: int) -> np.ndarray:
        T = self.T_wc[i]
        O = self._o @ T[:3, :3].T + T[:3, 3]
        D = self._d @ T[:3, :3].T
        lam = -O[:, 2] / D[:, 2]
        X = O + lam[:, None] * D
        w, h = self.camera.image_size
        # footprint of one pixel at the image centre, in texels -> mip level
        c = (h // 2) * w + w // 2
        foot = np.linalg.norm(X[c + 1] - X[c]) / self.metres_per_texel
        lvl = int(np.clip(np.floor(np.log2(max(foot, 1.0))), 0, len(self._mips) - 1))
        s = self.metres_per_texel * 2 ** lvl
        o = self.texture_size * self.metres_per_texel / 2
        mx = ((X[:, 0] + o) / s - 0.5 * (1 - 1 / 2 ** lvl)).reshape(h, w).astype(np.float32)
        my = ((X[:, 1] + o) / s - 0.5 * (1 - 1 / 2 ** lvl)).reshape(h, w).astype(np.float32)
        img = cv2.remap(self._mips[lvl], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=(60, 50, 20))
        rng = np.random.default_rng(self.seed * 100003 + i)
        out = img.astype(np.float32) + rng.normal(0, self.noise, img.shape).astype(np.float32)
        return np.clip(out, 0, 255).astype(np.uint8)


def rising_path(n: int, h0: float, h1: float, speed: float) -> np.ndarray:
    """Forward along x while the altitude grows from h0 to h1 (smoothly), small wobble."""
    t = np.arange(n) / max(n - 1, 1)
    h = h0 + (h1 - h0) * (3 * t ** 2 - 2 * t ** 3)
    return np.array([look_down_pose(-0.6 + speed * k, 0.05 * np.sin(k / 40), h[k], yaw=0.05 * np.sin(k / 60),
                                    roll=0.02 * np.sin(k / 17), pitch=0.02 * np.cos(k / 23)) for k in range(n)])


def test_depth_range_model_beats_one_plane_and_is_behind_the_lens():
    cam = tube_camera()
    one = cam.central_approximation_range(1.2, 1.2)
    rng = cam.central_approximation_range(0.6, 2.4)
    depths = np.geomspace(0.6, 2.4, 9)
    e_one = cam.range_errors(one.camera, depths, 0.0)
    e_rng = cam.range_errors(rng.camera, depths, rng.axial_offset_m)
    assert one.axial_offset_m == 0.0 and one.rms_px < 1e-3     # exact on its own plane
    e_one, e_rng = e_one[np.isfinite(e_one)], e_rng[np.isfinite(e_rng)]
    assert np.max(e_rng) < 0.2 * np.max(e_one)
    assert rng.max_px == pytest.approx(np.max(e_rng), rel=0.1) and rng.rms_px > 0
    # paraxially the water rays meet (n_w − 1)·d + (1 − n_w/n_g)·t behind the lens centre
    h = cam.housing
    paraxial = -((h.n_water - 1) * h.distance + (1 - h.n_water / h.n_glass) * h.thickness)
    assert rng.axial_offset_m == pytest.approx(paraxial, rel=0.25)


def test_exact_correction_makes_central_residuals_exact():
    from vbm.slam.refraction import ExactRefraction
    cam = tube_camera()
    approx = cam.central_approximation_range(0.6, 2.4)
    ex = ExactRefraction(cam, approx, 1.0)
    rng = np.random.default_rng(0)
    px = rng.uniform([10, 10], [470, 350], (200, 2))
    X, ok = cam.points_at_depth(px, 0.7)
    Xv = X[ok] - [0, 0, approx.axial_offset_m]            # central frame
    xn_obs = approx.camera.undistort(px[ok])                # what the tracker measures
    xn = ex.correct(xn_obs, Xv)
    # the corrected observation is what the central model predicts for the true point
    np.testing.assert_allclose(xn, Xv[:, :2] / Xv[:, 2:3], atol=1e-9)


def test_exact_pipeline_on_an_index_one_port_is_the_lens():
    """A flat port whose indices are all 1 refracts nothing: the depth-range central model must be
    the lens itself (no axial offset), the exact corrections zero and the exact pose refinement the
    pinhole one. The bench's control (bench/track_accuracy.py --housings, exact_n1) relies on it."""
    from vbm.camera.flatport import FlatPortHousing
    from vbm.camera.opencv import OpenCVCamera
    from vbm.slam.refraction import ExactRefraction
    from vbm.slam.synthetic import look_down_pose
    lens = OpenCVCamera(320, 240, 306.2, 306.2, 159.5, 119.5, -0.06, 0.01, 0.0, 0.0, 0.0)
    h = FlatPortHousing.from_dict({"normal": [0.0, 0.0, 1.0], "distance": 0.03, "thickness": 0.01,
                                   "n_air": 1.0, "n_glass": 1.0, "n_water": 1.0})
    cam = FlatPortCamera(lens, h)
    approx = cam.central_approximation_range(0.5, 3.0)
    assert abs(approx.axial_offset_m) < 1e-9 and approx.max_px < 1e-6
    c = approx.camera.to_dict()
    for k in ("fx", "fy", "cx", "cy", "k1", "k2"):
        assert c[k] == pytest.approx(lens.to_dict()[k], abs=1e-7)
    ex = ExactRefraction(cam, approx, 1.0)
    rng = np.random.default_rng(1)
    T = look_down_pose(0.1, -0.2, 1.3, yaw=0.3, roll=0.05)            # camera-to-world
    T_cw = np.linalg.inv(T)
    X = np.c_[rng.uniform(-1, 1, (300, 2)) + [0.1, -0.2], rng.uniform(-0.3, 0.3, 300)]
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    u, ok = lens.project(Xc)
    xn = approx.camera.undistort(u[ok] + rng.normal(0, 0.5, (ok.sum(), 2)))
    np.testing.assert_allclose(ex.correct_keyframe(T_cw, X[ok], xn), xn, atol=1e-10)
    # the exact refinement (passes of corrected LM) from a perturbed pose lands where plain LM does
    T0 = T_cw.copy()
    T0[:3, 3] += [0.01, -0.02, 0.015]
    inl = np.ones(ok.sum(), bool)
    Te = ex.refine_pose(T0, X[ok], xn, inl, 10, 2)
    rv, tv = cv2.solvePnPRefineLM(X[ok], xn, np.eye(3), None, cv2.Rodrigues(T0[:3, :3])[0], T0[:3, 3].reshape(3, 1),
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12))
    np.testing.assert_allclose(Te[:3, :3], cv2.Rodrigues(rv)[0], atol=1e-8)
    np.testing.assert_allclose(Te[:3, 3], tv.ravel(), atol=1e-8)
    assert np.linalg.norm(Te[:3, 3] - T_cw[:3, 3]) < 5e-3


def local_depth_errors(run_dir, T_gt, max_tan: float, scale: str = "keyframe") -> np.ndarray:
    """Relative errors of map points' distances along their rays from each keyframe [M].

    For every keyframe, the map points in its field of view (|x/z|, |y/z| < ``max_tan``) are taken
    to its camera frame; each point's distance along its ray is compared with the distance from
    the true camera to the true plane z = 0 along the same ray, after ``scale``: ``"keyframe"``
    one scale per keyframe (the median ratio: what refraction does is bend the map, whatever the
    scale drift), ``"global"`` one scale for the whole map (a monocular map's unknown unit: its
    drift along the dive counts), ``"metric"`` none (a map in metres must be in metres).
    """
    from vbm.geometry.quaternion import quat_to_matrix
    from vbm.io.ply import read_point_cloud
    import pandas as pd
    kfs = pd.read_csv(run_dir / "keyframes.csv")
    xyz, _, _ = read_point_cloud(run_dir / "map_filtered.ply")
    ratios = []
    for _, r in kfs.iterrows():
        R = quat_to_matrix(np.array([r.qx, r.qy, r.qz, r.qw]))
        X = (xyz - [r.x, r.y, r.z]) @ R                     # camera frame of the keyframe
        sel = (X[:, 2] > 0) & (np.abs(X[:, 0]) < max_tan * X[:, 2]) & (np.abs(X[:, 1]) < max_tan * X[:, 2])
        if sel.sum() < 20:
            continue
        d_est = np.linalg.norm(X[sel], axis=1)
        G = T_gt[int(r.frame)]
        ray = (X[sel] / d_est[:, None]) @ G[:3, :3].T
        d_true = -G[2, 3] / ray[:, 2]
        ratios.append(d_est / d_true)
    if scale == "keyframe":
        return np.concatenate([np.abs(q / np.median(q) - 1) for q in ratios])
    q = np.concatenate(ratios)
    if scale == "ratio":            # the ratios themselves: estimated / true distance
        return q
    return np.abs(q / (np.median(q) if scale == "global" else 1.0) - 1)


def _dive_checks(res, T_gt, cam, scale: str = "keyframe"):
    assert res.posed_fraction >= 0.99
    rel = local_depth_errors(res.out_dir, T_gt, 0.8 * (cam.width / 2) / (cam.lens.fx * 1.34), scale)
    assert len(rel) > 500
    return rel


def track_tube_dive(root, n: int, size: tuple[int, int], fits: tuple[str, ...]):
    """A dive behind the 30 mm tube housing over a plane, its altitude rising 4x (0.6 -> 2.4 m);
    ``exact``: tracked with the altitude known at initialisation, ``depth_range``: without."""
    from vbm.slam import track_video
    cam = tube_camera(*size)
    T = rising_path(n, 0.6, 2.4, 1.2 / n)
    runs = {}
    for fit in fits:
        cfg = {"camera": {"flatport_working_distance_m": 1.2}}
        if fit == "exact":
            cfg["scale"] = {"altitude_m": 0.6}
            cfg["camera"]["flatport_fit"] = "exact"
        clip = RayPlanarClip(cam, T, fps=30.0, seed=3, metres_per_texel=0.002, texture_size=4096)
        runs[fit] = track_video(clip, cam, cfg, root / fit)
    return cam, T, runs


def check_exact(cam, T, res):
    assert np.median(_dive_checks(res, T, cam)) < 0.01
    # given the lens' altitude, the map is in metres: no scale at all. The tracker's centre (the
    # central model's) lies |c| = 11 mm behind the lens, so a map scaled to put the points at the
    # altitude from it was 1.9 % short at 0.6 m (2.0 % measured: 240 frames, 480x360)
    assert np.median(_dive_checks(res, T, cam, "metric")) < 0.01
    info = json.loads((res.out_dir / "run.json").read_text())
    assert info["scale"]["metric"] and info["scale"]["source"] == "altitude"
    c = info["camera"]
    assert c["flatport_fit"] == "exact" and c["depth_range_m"] == [0.6, 2.4]
    # measured over the range: non-zero for a flat port (a one-plane fit is ~0 on its own plane)
    assert 0.01 < c["central_approximation_rms_px"] <= c["central_approximation_max_px"] < 2.0
    assert c["axial_offset_m"] < 0
    # metric outputs: the first keyframe's lens centre sits |c| in front of the world origin
    # (the central model's centre), and the path has the true length
    kf = np.loadtxt(res.out_dir / "keyframes.csv", delimiter=",", skiprows=1)
    assert kf[0, 5] == pytest.approx(-c["axial_offset_m"], rel=1e-6)
    t = np.genfromtxt(res.out_dir / "trajectory.csv", delimiter=",", names=True)
    ok = np.isfinite(t["x"])
    P = np.stack([t["x"], t["y"], t["z"]], 1)[ok]
    true_len = np.sum(np.linalg.norm(np.diff(T[t["frame"][ok].astype(int), :3, 3], axis=0), axis=1))
    assert np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)) == pytest.approx(true_len, rel=0.05)


def test_tube_dive_exact_refraction_short(tmp_path):
    cam, T, runs = track_tube_dive(tmp_path, 120, (320, 240), ("exact",))
    check_exact(cam, T, runs["exact"])


def test_tube_dive_approx_exact_scales_to_the_working_distance(tmp_path):
    """``flatport_fit: approx_exact`` without a metric scale: tracked on the depth-range model, then
    the map scaled so its keyframes' median depth is the working distance and refined on exact
    refraction; run.json says the scale came from the working distance and is not metric."""
    from vbm.slam import track_video
    cam = tube_camera(320, 240)
    T = rising_path(120, 0.6, 2.4, 1.2 / 120)
    clip = RayPlanarClip(cam, T, fps=30.0, seed=3, metres_per_texel=0.002, texture_size=4096)
    wd = 1.3
    res = track_video(clip, cam, {"camera": {"flatport_working_distance_m": wd, "flatport_fit": "approx_exact",
                                             "flatport_depth_range_m": [0.6, 2.4]}}, tmp_path / "ae")
    assert np.median(_dive_checks(res, T, cam, "global")) < 0.01
    info = json.loads((res.out_dir / "run.json").read_text())
    sc = info["scale"]
    assert not sc["metric"] and sc["source"] == "working_distance" and sc["approximate"]
    assert info["camera"]["flatport_fit"] == "approx_exact"
    assert sc["maps"] and all(m["factor"] > 0 for m in sc["maps"])
    # the map is in approximate metres: the frames' median altitude (0.6 -> 2.4 m) is put at wd,
    # so the map's distances are wd / that median times the truth's (without it the first keyframe's
    # depth is 1 unit: ratios near 1 / 0.6)
    q = local_depth_errors(res.out_dir, T, 0.8 * (cam.width / 2) / (cam.lens.fx * 1.34), "ratio")
    assert np.median(q) == pytest.approx(wd / np.median(T[:, 2, 3]), rel=0.1)


@pytest.mark.slow
def test_tube_dive_full(tmp_path):
    cam, T, runs = track_tube_dive(tmp_path, 240, (480, 360), ("exact", "depth_range"))
    check_exact(cam, T, runs["exact"])
    res = runs["depth_range"]
    assert np.median(_dive_checks(res, T, cam)) < 0.01
    assert np.median(_dive_checks(res, T, cam, "global")) < 0.01     # one unit over the 4x climb
    info = json.loads((res.out_dir / "run.json").read_text())
    assert info["camera"]["flatport_fit"] == "depth_range" and not info["scale"]["metric"]


def test_keyframe_refit_after_a_local_ba_lands():
    """Async local BA: keyframe k's BA lands at keyframe k+1, tracked against the points before
    it. Carried over relative to k, k+1 keeps the old scale in the moved map (pixels off);
    ``refit_pose`` locates it against the moved points again (what the sync BA would have given)."""
    from vbm.geometry.lie import pose_inverse
    from vbm.slam.run import default_config
    from vbm.slam.synthetic import look_down_pose
    from vbm.slam.tracking import project, refit_pose
    rng = np.random.default_rng(4)
    f = 300.0
    T_k = pose_inverse(look_down_pose(0.0, 0.0, 1.2))                  # world -> camera
    T_k1 = pose_inverse(look_down_pose(0.09, 0.01, 1.15, yaw=0.02))
    X = np.c_[rng.uniform(-0.6, 0.7, (400, 2)), rng.uniform(-0.1, 0.1, 400)]
    xn1, z = project(T_k1, X)
    xn1 = xn1 + rng.normal(0, 0.3 / f, xn1.shape)
    # the BA shrank the window by 6 % about keyframe k's centre and moved it by 1 cm
    s, C = 0.94, pose_inverse(T_k)[:3, 3]
    X_new = C + s * (X - C) + [0.01, 0.0, 0.0]
    S = np.eye(4)
    S[:3, :3] *= s
    S[:3, 3] = (1 - s) * C + [0.01, 0.0, 0.0]                          # X_new = S · X
    T_k_new = T_k @ np.linalg.inv(S)
    T_k_new[:3, :] /= np.cbrt(np.linalg.det(T_k_new[:3, :3]))          # back to a rigid pose
    carried = T_k1 @ pose_inverse(T_k) @ T_k_new
    refit = refit_pose(carried, X_new, xn1, f, default_config()["tracking"])

    def rms_px(T):
        x, _ = project(T, X_new)
        return float(np.sqrt(np.mean(np.sum((x - xn1) ** 2, 1)))) * f

    assert rms_px(carried) > 1.0                      # the stale pose does not fit the moved map (1.6 px)
    assert rms_px(refit) < 0.5                        # the refit one does, to the noise
    T_true = T_k1 @ np.linalg.inv(S)
    T_true[:3, :] /= np.cbrt(np.linalg.det(T_true[:3, :3]))
    assert np.linalg.norm(pose_inverse(refit)[:3, 3] - pose_inverse(T_true)[:3, 3]) < 2e-3


def _deep_glass_320():
    """A 320x240 lens behind the deep glass port, its depth-range central approximation (0.5-3 m)
    and ``shift``: the lens frame to that model's centre (its axial offset)."""
    from vbm.camera.opencv import OpenCVCamera
    lens = OpenCVCamera(320, 240, 228.5, 228.5, 159.5, 119.5, -0.06, 0.01, 0.0, 0.0, 0.0)
    cam = FlatPortCamera(lens, housing_preset("deep_glass_port"))
    approx = cam.central_approximation_range(0.5, 3.0)
    shift = np.eye(4)
    shift[2, 3] = -approx.axial_offset_m                       # X_central = X_lens − c·e_z
    return cam, approx, shift


def test_exact_initial_ba_removes_the_central_models_bias_of_the_first_pair():
    """The first two views are found and bundle-adjusted through the central model (no metres
    yet); behind a thick port that biases a short baseline's relative rotation, and local BA then
    holds the pair fixed. Once metric, the pair is adjusted again on exact residuals (noise-free
    here, so the truth is its optimum): the bias must go, the median depth (the scale) stay."""
    from vbm.slam.initializer import initialize
    from vbm.slam.map import Map
    from vbm.slam.optimizer import bundle_adjust
    from vbm.slam.refraction import ExactRefraction, exact_initial_ba
    from vbm.slam.run import default_config
    from vbm.slam.tracking import project

    cfg = default_config()
    cam, approx, shift = _deep_glass_320()
    C, c = approx.camera, approx.axial_offset_m
    T0 = shift @ np.linalg.inv(look_down_pose(0.0, 0.0, 0.6))   # world -> central frame
    T1 = shift @ np.linalg.inv(look_down_pose(0.0, 0.03, 0.59, pitch=0.002))
    rng = np.random.default_rng(3)
    X = np.c_[rng.uniform(-0.3, 0.3, (1500, 2)), rng.uniform(-0.05, 0.05, 1500)]   # seabed with relief

    def observe(T):
        Xc = X @ T[:3, :3].T + T[:3, 3] + [0.0, 0.0, c]          # lens frame
        u, ok = cam.project(Xc)
        ok &= np.all((u > 2) & (u < [317, 237]), axis=1)
        xn = np.full((len(X), 2), np.nan)
        xn[ok] = C.undistort(u[ok])
        return xn, ok

    (x0, ok0), (x1, ok1) = observe(T0), observe(T1)
    ok = ok0 & ok1
    res = initialize(x0[ok], x1[ok], 0.5 * (C.fx + C.fy), cfg["initializer"])
    assert res.ok
    m = Map()
    k0, k1 = m.new_keyframe(0, 0.0, np.eye(4)), m.new_keyframe(1, 0.1, res.T_cw.copy())
    g = res.good
    pids = m.add_points(res.X[g], np.zeros((g.sum(), 32), np.uint8), np.zeros((g.sum(), 3), np.uint8))
    m.add_observations(k0, pids, x0[ok][g])
    m.add_observations(k1, pids, x1[ok][g])
    mc = cfg["mapping"]
    bundle_adjust(m, [k0.id, k1.id], C.fx, C.fy, C.cx, C.cy, 320, 240, float(mc["huber_px"]), 20,
                  float(mc["ba_outlier_px"]), [k0.id], 1)
    z_true = float(np.median(project(T0, X[ok][g])[1]))
    s = z_true / float(np.median(project(np.eye(4), m.xyz[pids])[1]))     # the metric scale (altitude)
    m.xyz[pids] *= s
    k1.T_cw[:3, 3] *= s
    T_rel = T1 @ np.linalg.inv(T0)

    def rot_err_deg() -> float:
        return float(np.degrees(np.linalg.norm(cv2.Rodrigues(k1.T_cw[:3, :3] @ T_rel[:3, :3].T)[0])))

    before = rot_err_deg()
    exact_initial_ba(m, k0, k1, pids, C, ExactRefraction(cam, approx, 1.0), 2, float(mc["huber_px"]), 20,
                     float(mc["ba_outlier_px"]))
    after = rot_err_deg()
    print("rotation error of the pair (deg): central", before, "exact", after)
    assert before > 0.05 and after < 0.2 * before, (before, after)
    alive = pids[m.alive[pids]]
    assert float(np.median(project(np.eye(4), m.xyz[alive])[1])) == pytest.approx(z_true, rel=1e-3)
    np.testing.assert_allclose(k1.T_cw[:3, 3], T_rel[:3, 3], atol=2e-4)


def _deep_glass_map(perturb: bool):
    """A metric map behind the deep glass port (noise-free exact observations) for the refinement's
    global BA: 6 keyframes over a seabed at 0.55-0.7 m, its points and poses knocked off the truth."""
    from vbm.slam.map import Map
    from vbm.slam.refraction import ExactRefraction
    cam, approx, shift = _deep_glass_320()
    C, c = approx.camera, approx.axial_offset_m
    rng = np.random.default_rng(5)
    X = np.c_[rng.uniform([-0.3, -0.2], [0.6, 0.25], (1500, 2)), rng.uniform(-0.08, 0.08, 1500)]
    m = Map()
    pids = m.add_points(X + (rng.normal(0, 0.01, X.shape) if perturb else 0), np.zeros((len(X), 32), np.uint8),
                        np.zeros((len(X), 3), np.uint8))
    truth = []
    for k in range(6):
        T = shift @ np.linalg.inv(look_down_pose(0.06 * k, 0.01 * k, 0.55 + 0.03 * k, yaw=0.02 * k, roll=0.01))
        truth.append(T)
        Xc = X @ T[:3, :3].T + T[:3, 3] + [0.0, 0.0, c]          # lens frame
        u, ok = cam.project(Xc)
        ok &= np.all((u > 2) & (u < [317, 237]), axis=1)
        T0 = T.copy()
        if perturb and k > 0:
            T0[:3, 3] += rng.normal(0, 0.005, 3)
        m.add_observations(m.new_keyframe(k, 0.1 * k, T0), pids[ok], C.undistort(u[ok]))
    return m, C, ExactRefraction(cam, approx, 1.0), truth


def test_refinement_global_ba_passes_reach_the_exact_optimum():
    """The refinement's global BA solves on observations corrected at the estimate it starts from;
    the corrections depend on where the points are (in metres), so one solve stops short of the
    exact optimum (here the truth: noise-free) and each further pass, corrected again at the last
    solution, closes on it (``refinement.ba_refraction_passes``)."""
    from types import SimpleNamespace
    from vbm.slam.refinement import _global_ba
    from vbm.slam.run import default_config
    from vbm.slam.tracking import project

    def exact_rms_px(m, C, rf) -> float:
        r = []
        for kf in m.keyframes.values():
            a = m.alive[kf.pids] & (m.n_observations()[kf.pids] >= 2)     # the points the BA adjusts
            x = rf.correct_keyframe(kf.T_cw, m.xyz[kf.pids[a]], kf.xn[a])
            r.append(x - project(kf.T_cw, m.xyz[kf.pids[a]])[0])
        return float(np.sqrt(np.mean(np.concatenate(r) ** 2))) * C.fx

    m0, C, rf, _ = _deep_glass_map(False)
    assert exact_rms_px(m0, C, rf) < 1e-6                  # the truth fits exactly
    rms = {}
    for passes in (1, 3):
        m, C, rf, _ = _deep_glass_map(True)
        cfg = {**default_config()["refinement"], "ba_refraction_passes": passes, "ba_iterations": 30}
        slam = SimpleNamespace(map=m, fe=SimpleNamespace(camera=C, refraction=rf),
                               atlas=SimpleNamespace(segment_first_kf={0: 0}))
        _global_ba(slam, {}, {}, cfg)
        rms[passes] = exact_rms_px(m, C, rf)
    print("exact residual RMS px after the global BA, passes 1 / 3:", rms)
    assert rms[3] < 0.3 * rms[1], rms
