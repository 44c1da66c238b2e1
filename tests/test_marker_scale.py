"""--scale-markers: the metric scale from the sizes of fiducials seen in the initialisation views
(vbm.slam.marker_scale), and end to end on sample_data behind its flat port."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vbm.markers.detection import Observations
from vbm.slam.marker_scale import map_scale, marker_scale

SAMPLE = Path(__file__).resolve().parent.parent / "sample_data"


def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    import cv2
    return cv2.Rodrigues(np.array([ax, ay, az], float))[0]


def _marker(size: float, T_wm: np.ndarray) -> np.ndarray:
    h = size / 2
    c = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], float)
    return c @ T_wm[:3, :3].T + T_wm[:3, 3]


def _observe(T_cw: np.ndarray, X: np.ndarray, W: np.ndarray, label: str, noise: float, rng) -> Observations:
    """Normalised image points (the 'pixels' of an identity camera) of world points X."""
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    xn = Xc[:, :2] / Xc[:, 2:3] + rng.normal(0, noise, (len(X), 2))
    return Observations(xn, W, [(label, 0, len(X))], 1)


def _scene(metres_per_unit: float, baseline_m: float, seed: int = 0):
    """A 4 cm marker 0.5 m in front of view 0; view 1 moved sideways; poses in map units."""
    rng = np.random.default_rng(seed)
    T_wm = np.eye(4)
    T_wm[:3, :3] = _rot(*rng.uniform(-0.3, 0.3, 3))
    T_wm[:3, 3] = [0.02, -0.01, 0.5]
    X = _marker(0.04, T_wm)                         # metres, view-0 frame = world
    layout = _marker(0.04, np.eye(4)) + [3.0, 1.0, 0.0]   # the layout places it elsewhere: only its size counts
    T1 = np.eye(4)
    T1[:3, :3] = _rot(0.0, -0.05, 0.01)
    T1[:3, 3] = [-baseline_m, 0.003, 0.001]
    T1_units = T1.copy()
    T1_units[:3, 3] /= metres_per_unit
    return X, layout, T1, T1_units, rng


@settings(max_examples=25, deadline=None)
@given(st.floats(0.05, 20.0), st.floats(0.03, 0.12))
def test_scale_of_a_noise_free_marker_pair_is_exact(metres_per_unit, baseline_m):
    X, layout, T1, T1u, rng = _scene(metres_per_unit, baseline_m)
    o0 = _observe(np.eye(4), X, layout, "DICT_4X4_50:7", 0.0, rng)
    o1 = _observe(T1, X, layout, "DICT_4X4_50:7", 0.0, rng)
    found = marker_scale(o0, o1, lambda p: p, T1u)
    assert found is not None and found.fiducials == ["DICT_4X4_50:7"]
    assert found.metres_per_unit == pytest.approx(metres_per_unit, rel=1e-6)


def test_noise_and_too_little_parallax():
    X, layout, T1, T1u, rng = _scene(0.2, 0.08)
    noise = 0.3 / 800.0    # 0.3 px at f = 800 px
    est = [marker_scale(_observe(np.eye(4), X, layout, "m", noise, rng), _observe(T1, X, layout, "m", noise, rng),
                        lambda p: p, T1u).metres_per_unit for _ in range(30)]
    assert abs(np.median(est) / 0.2 - 1) < 0.02 and np.std(est) / 0.2 < 0.05
    X, layout, T1, T1u, rng = _scene(0.2, 0.004)    # 0.5 deg between the rays: no trustworthy depth
    assert marker_scale(_observe(np.eye(4), X, layout, "m", 0, rng), _observe(T1, X, layout, "m", 0, rng),
                        lambda p: p, T1u) is None
    other = _observe(T1, X, layout, "another marker", 0, rng)
    assert marker_scale(_observe(np.eye(4), X, layout, "m", 0, rng), other, lambda p: p, T1u) is None


def test_map_scale_from_many_keyframes():
    X, layout, _, _, rng = _scene(1.0, 0.0)
    c = 0.37
    views = []
    for k in range(6):
        T = np.eye(4)
        T[:3, :3] = _rot(0.02 * k, -0.04 * k, 0.0)
        T[:3, 3] = [-0.03 * k, 0.01 * k, 0.0]
        obs = _observe(T, X, layout, "m", 0.0, rng)
        Tu = T.copy()
        Tu[:3, 3] /= c
        views.append((Tu, obs))
    assert map_scale(views, lambda p: p).metres_per_unit == pytest.approx(c, rel=1e-6)
    assert map_scale(views[:2], lambda p: p) is None    # fewer than 3 views of each corner


def test_track_with_scale_markers_is_metric(tmp_path):
    """sample_data behind its flat port: a 4 cm marker at initialisation makes the run metric; with
    exact refraction the trajectory's scale is within 1 % of the truth (vbm evaluate's Sim(3))."""
    from cli.main import main

    run, rep = tmp_path / "run", tmp_path / "rep"
    assert main(["-q", "track", str(SAMPLE / "video.mp4"), "--camera", str(SAMPLE / "camera_true.yaml"),
                 "--scale-markers", str(SAMPLE / "markers_layout.yaml"), "--working-distance", "0.16",
                 "--refraction", "exact", "--end", "8", "--no-refine", "--no-colmap-images", "-o", str(run)]) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["scale"]["metric"] is True and info["scale"]["source"] == "markers"
    assert info["camera"]["flatport_fit"] == "exact"
    assert info["scale"]["initialisations"][0]["fiducials"]
    assert main(["-q", "evaluate", str(run), "-g", str(SAMPLE / "ground_truth.csv"), "-o", str(rep)]) == 0
    assert abs(json.loads((rep / "alignment.json").read_text())["scale_error_pct"]) < 1.0
