"""Tracking in haze: the outlier gate follows the residuals' noise, hazy frames get a wider KLT
window, and bright particle specks get no keypoints there (vbm.slam.tracking, vbm.slam.frontend)."""
from __future__ import annotations

import cv2
import numpy as np

from vbm.slam import default_config


def _pose_problem(sigma_px: float, n: int = 300, seed: int = 0):
    """World points 1.5-2.5 m in front of a camera at the origin, observed with Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    f = 500.0
    X = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n), rng.uniform(1.5, 2.5, n)])
    xn = X[:, :2] / X[:, 2:] + rng.normal(0, sigma_px / f, (n, 2))
    return X, xn, f


def test_outlier_gate_widens_with_the_residual_noise_only():
    from vbm.slam.tracking import outlier_gate
    cfg = default_config()["tracking"]
    rng = np.random.default_rng(1)
    clean = np.linalg.norm(rng.normal(0, 0.4, (500, 2)), axis=1)          # clear water: ~0.4 px
    noisy = np.linalg.norm(rng.normal(0, 1.8, (500, 2)), axis=1)          # haze: ~1.8 px per axis
    assert outlier_gate(clean, cfg) == cfg["outlier_px"]                   # clear frames: unchanged
    assert 2.45 * 1.8 * 0.85 < outlier_gate(noisy, cfg) < 2.45 * 1.8 * 1.15   # 95 % of that Gaussian
    gross = np.r_[noisy[:300], rng.uniform(8, 60, 200)]                    # 40 % gross outliers beyond the cap
    assert outlier_gate(gross, cfg) < cfg["max_outlier_px"]
    assert outlier_gate(np.full(100, 30.0), cfg) == cfg["outlier_px"]      # nothing measurable: the base gate


def test_pose_keeps_its_inliers_when_features_are_noisy():
    """With 1.6 px of noise per axis a fixed 2.5 px gate drops ~30 % of correct correspondences
    at every frame (the turbid survey's map starved that way); the gate from the residuals keeps ~95 %."""
    from vbm.slam.tracking import estimate_pose
    cfg = default_config()["tracking"]
    X, xn, f = _pose_problem(1.6)
    T0 = np.eye(4)
    T0[:3, 3] = [0.01, -0.01, 0.02]
    est = estimate_pose(X, xn, T0, f, cfg)
    assert est.ok and est.n_inliers > 0.9 * len(X)
    fixed = estimate_pose(X, xn, T0, f, {**cfg, "max_outlier_px": cfg["outlier_px"]})
    assert fixed.n_inliers < 0.8 * len(X)
    assert np.linalg.norm(est.T_cw[:3, 3]) < 0.01                          # and the pose is right
    Xc, xc, _ = _pose_problem(0.3, seed=2)                                  # clear: the same as before
    a = estimate_pose(Xc, xc, T0, f, cfg)
    b = estimate_pose(Xc, xc, T0, f, {**cfg, "max_outlier_px": cfg["outlier_px"]})
    assert np.array_equal(a.inliers, b.inliers)


def _hazy_pair(shift: np.ndarray, seed: int = 0):
    """A low-contrast texture (~1.5 grey levels) under sensor noise, and the same shifted."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (480, 640)).astype(np.float32), (0, 0), 2.5)
    tex = 1.5 * tex / tex.std()
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved = cv2.warpAffine(tex, M, (640, 480), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    a, b = (np.clip(128 + t + rng.normal(0, 0.7, t.shape), 0, 255) for t in (tex, moved))
    clahe = cv2.createCLAHE(clipLimit=10.0, tileGridSize=(8, 8))     # the boost a hazy frame gets
    return clahe.apply(a.astype(np.uint8)), clahe.apply(b.astype(np.uint8))


def test_hazy_frames_are_tracked_with_the_wider_window_and_more_precisely():
    from vbm.slam.tracking import KLT
    cfg = default_config()["klt"]
    shift = np.array([3.4, -2.2])
    a, b = _hazy_pair(shift)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(60, 580, 300), rng.uniform(60, 420, 300)]).astype(np.float32)
    klt = KLT(cfg)
    errs = {}
    for hazy in (False, True):
        klt.hazy = hazy
        assert klt.window == ((cfg["haze_window"],) * 2 if hazy else (cfg["window"],) * 2)
        p, ok = klt.track(a, b, pts, pts + shift.astype(np.float32))
        errs[hazy] = np.median(np.linalg.norm(p[ok] - (pts[ok] + shift), axis=1))
    assert errs[True] < 0.7 * errs[False]


def test_specks_get_no_keypoints_on_hazy_frames_only():
    """Bright particles over a weak seabed texture: on a hazy frame ORB keeps off them; a clear
    frame (the tracker's ``hazy`` False) is detected as before."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import default_camera
    rng = np.random.default_rng(4)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (480, 640)).astype(np.float32), (0, 0), 2.0)
    img = 128 + 12 * tex / tex.std()
    centres = np.column_stack([rng.uniform(30, 610, 150), rng.uniform(30, 450, 150)])
    for x, y in centres:
        cv2.circle(img, (int(x), int(y)), 2, 255.0, -1)                  # marine snow
    gray = np.clip(img, 0, 255).astype(np.uint8)
    fe = Frontend(default_camera(), default_config()["frontend"])

    def on_specks(px: np.ndarray) -> float:
        d = np.linalg.norm(px[:, None, :] - centres[None], axis=2).min(1)
        return float(np.mean(d < 4.0))

    fe.hazy = False
    clear = fe.detect(gray)[0]
    fe.hazy = True
    hazy = fe.detect(gray)[0]
    assert on_specks(clear) > 0.2                         # specks are strong corners ...
    assert on_specks(hazy) < 0.02 and len(hazy) > 300     # ... left out in haze, the seabed kept


def test_preprocess_tells_hazy_frames_from_clear_and_dark_ones():
    """``last_hazy`` (what the tracker reads to widen KLT and mask specks): a hazy frame's texture
    contrast is below the target; a clear frame and a dark one are not hazy."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    cam = default_camera()
    img = PlanarClip(cam, survey_path(1), noise=0.5).render(0)
    fe = Frontend(cam, default_config()["frontend"])
    fe.preprocess(img)
    assert not fe.last_hazy
    fe.preprocess((img.astype(np.float32) * 0.08 + 180).astype(np.uint8))     # haze: 1/12 of the contrast
    assert fe.last_hazy and fe.last_clip > fe.clip_limit
    fe.preprocess((img.astype(np.float32) * 0.02).astype(np.uint8))           # a dark frame
    assert not fe.last_hazy


def test_the_outlier_gate_opens_on_hazy_frames_only():
    """The frame's pose settings: the gate may follow the residuals' noise on a hazy frame; on a
    clear one it stays at outlier_px (opened by sensor noise, it let in mismatches: reef_lens
    1.33 -> 1.69 mm ATE)."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    from vbm.slam.system import SlamSystem
    from vbm.slam.tracking import outlier_gate
    cam = default_camera()
    cfg = default_config()
    img = PlanarClip(cam, survey_path(1), noise=0.5).render(0)
    slam = SlamSystem(Frontend(cam, cfg["frontend"]), cfg)
    noisy = np.abs(np.random.default_rng(1).normal(0, 1.8, (500, 2))).sum(1)   # residuals of ~2 px noise
    slam.process(0, 0.0, img)
    assert not slam.fe.hazy and outlier_gate(noisy, slam._pose_cfg) == cfg["tracking"]["outlier_px"]
    slam.process(1, 1 / 15, (img.astype(np.float32) * 0.08 + 180).astype(np.uint8))
    assert slam.fe.hazy and outlier_gate(noisy, slam._pose_cfg) > cfg["tracking"]["outlier_px"]


def test_speck_mask_is_made_once_per_image(monkeypatch):
    """A hazy reference frame is detected twice (its KLT set, the denser descriptor set): the speck
    mask is computed once for it, and again for another image."""
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import default_camera
    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (480, 640)).astype(np.float32), (0, 0), 2.0)
    gray = np.clip(128 + 12 * tex / tex.std(), 0, 255).astype(np.uint8)
    fe = Frontend(default_camera(), default_config()["frontend"])
    fe.hazy = True
    calls = []
    real = fe.speck_free
    monkeypatch.setattr(fe, "speck_free", lambda g: calls.append(1) or real(g))
    a = fe.detect(gray)
    b = fe.detect(gray, wide=True)
    assert len(calls) == 1 and len(a[0]) > 100 and len(b[0]) > len(a[0])
    fe.detect(gray.copy())
    assert len(calls) == 2
