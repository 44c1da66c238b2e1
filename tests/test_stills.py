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
    assert main.sum() >= n - 1
    est = t[["x", "y", "z"]].to_numpy(float)[main]
    ref = T_wc[t["frame"].to_numpy(int)[main], :3, 3]
    R, tr, s = umeyama_alignment(est, ref, with_scale=True)
    err = np.linalg.norm((s * (R @ est.T)).T + tr - ref, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.02                 # metres, over a 2.4 m path
