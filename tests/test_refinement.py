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


def test_densify_keyframe_adds_points_on_the_seabed_away_from_the_tracked_ones():
    """New points from corners of a keyframe found in the one before it: many, triangulated onto
    the (planar) seabed the tracked points lie on, none at a tracked point's observation."""
    from vbm.slam.densify import densify_keyframe
    from vbm.slam.refinement import _Matcher, search_image
    from vbm.slam.synthetic import SynthFrame
    slam, clip, cfg = _fresh_track()
    m, fe, rc = slam.map, slam.fe, cfg["refinement"]
    ks = sorted(m.keyframes)
    a, b = m.keyframes[ks[-2]], m.keyframes[ks[-1]]
    ga, gb = (search_image(fe, SynthFrame(kf.frame, 0.0, clip.render(kf.frame)), "tracking", 6.0) for kf in (a, b))
    old_px = fe.to_pixels(b.xn[m.alive[b.pids]])
    n0 = m.n_points
    n = densify_keyframe(m, fe, b, gb, a, ga, clip.render(b.frame), rc, _Matcher(slam, rc)._warped)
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
    leaves the image KLT searches the same, where the plain grey image changes with the gain."""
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
