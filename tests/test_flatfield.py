"""Flat field (vbm.slam.flatfield): the video's radial falloff measured on moving texture and removed."""
import numpy as np
import pytest

from vbm.slam.flatfield import estimate_flat_field, fit_radial_falloff, gain_map

W, H = 320, 240
CENTRE = ((W - 1) / 2, (H - 1) / 2)
CFG = {"max_gain": 2.0, "min_corner_gain": 1.05, "degree": 3}


def _falloff(corner: float) -> np.ndarray:
    """cos⁴-like falloff: 1 at the centre, ``corner`` at the image corners."""
    yy, xx = np.mgrid[0:H, 0:W]
    s = ((xx - CENTRE[0]) ** 2 + (yy - CENTRE[1]) ** 2) / (CENTRE[0] ** 2 + CENTRE[1] ** 2)
    return (1.0 + (corner ** -0.5 - 1.0) * s) ** -2


def _frames(corner: float, n: int = 20, seed: int = 0) -> list[np.ndarray]:
    """Textured frames of a scene sliding under the camera, times the falloff; a bright rock stays in view."""
    rng = np.random.default_rng(seed)
    big = rng.uniform(60, 200, (H + 4 * n, W + 8 * n))
    big = np.kron(big[::4, ::4], np.ones((4, 4)))[: H + 4 * n, : W + 8 * n]   # blocky texture
    out = []
    for k in range(n):
        img = big[2 * k: 2 * k + H, 6 * k: 6 * k + W].copy()
        img[40:90, 30:100] = 250.0          # a bright patch that does not move (a lamp's glint, a fixed rock)
        out.append(np.clip(img * _falloff(corner) + rng.normal(0, 2, (H, W)), 0, 255).astype(np.uint8))
    return out


@pytest.mark.parametrize("corner", [0.55, 0.8])
def test_falloff_is_recovered_on_moving_texture(corner):
    c = fit_radial_falloff(_frames(corner), CENTRE)
    g = gain_map(c, (W, H), CENTRE, 3.0)
    truth = 1.0 / _falloff(corner)
    # the gain is within 4 % of 1 / falloff everywhere, rim included (the static patch does not bend it)
    assert np.max(np.abs(g / truth - 1.0)) < 0.04
    assert abs(g[0, 0] - 1.0 / corner) < 0.04 / corner


def test_flat_video_gets_no_gain_and_flattened_rim_matches_centre():
    ff, info = estimate_flat_field(_frames(1.0), CENTRE, (W, H), CENTRE, CFG)
    assert ff is None and not info["used"] and info["corner_gain"] < 1.05
    frames = _frames(0.55, seed=1)
    ff, info = estimate_flat_field(frames, CENTRE, (W, H), CENTRE, CFG)
    assert info["used"] and 1.7 < info["corner_gain"] < 1.9
    flat = np.median(np.stack([ff.apply(f) for f in frames]).astype(float), axis=0)
    rim = np.median(flat[:20, -60:])      # a corner away from the static patch
    centre = np.median(flat[H // 2 - 20: H // 2 + 20, W // 2 - 20: W // 2 + 20])
    raw = np.median(np.stack(frames).astype(float), axis=0)
    assert np.median(raw[:20, -60:]) / centre < 0.75     # the rim was dark
    assert abs(rim / centre - 1.0) < 0.08                 # and is no longer


def test_black_or_short_video_is_left_alone():
    ff, info = estimate_flat_field([np.zeros((H, W), np.uint8)] * 10, CENTRE, (W, H), CENTRE, CFG)
    assert ff is None and not info["used"]
    assert fit_radial_falloff(_frames(0.6)[:2], CENTRE) is None


def test_frontend_applies_the_flat_field_before_clahe():
    """Frontend.preprocess: the gain is applied to the grey frame, then CLAHE; the default run has none."""
    from vbm.slam import default_config
    from vbm.slam.clahe import Clahe
    from vbm.slam.frontend import Frontend
    from vbm.slam.synthetic import default_camera

    cfg = default_config()["frontend"]
    assert not cfg["flat_field"]["enabled"]          # opt-in (see configs/track.yaml for why)
    cam = default_camera()
    frames = [np.kron(f, np.ones((2, 2), np.uint8)) for f in _frames(0.55, seed=2)]   # 640x480
    assert (frames[0].shape[1], frames[0].shape[0]) == (cam.width, cam.height)
    centre = (cam.cx, cam.cy)
    ff, _ = estimate_flat_field(frames, centre, (cam.width, cam.height), centre, {**CFG, "max_gain": 2.0})
    cfg = {**cfg, "clahe": {**cfg["clahe"], "adaptive": {"enabled": False}}}
    fe = Frontend(cam, cfg)
    plain = fe.preprocess(frames[0])
    fe.flat_field = ff
    flat = fe.preprocess(frames[0])
    clahe = Clahe(float(cfg["clahe"]["clip_limit"]), int(cfg["clahe"]["tiles"]))
    assert np.array_equal(flat, clahe.apply(ff.apply(frames[0])))
    assert np.array_equal(plain, clahe.apply(frames[0])) and not np.array_equal(flat, plain)
