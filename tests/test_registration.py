"""The final registration pass: frames tracking left without a pose are located in the final map."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from run_ate import run_ate
from test_wide_baseline import _Frames
from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam import track_video
from vbm.slam.synthetic import PlanarClip, default_camera, survey_path


def test_frames_of_a_hover_that_never_initialises_are_registered_afterwards(tmp_path):
    """A dive that starts with the camera hovering (0.25 mm per frame): the initialiser sees no
    parallax and resets its reference every few frames (``initializer.max_frames`` shortened to 5
    here so the hover is short), so the hover's frames are never posed while tracking. After the
    last frame the registration pass locates each of them in the final map (guided by the first
    posed frame's pose) — without the pass they stay ``initializing``."""
    cam = default_camera()
    T = survey_path(40, speed=0.012)
    hover = np.repeat(T[:1], 16, axis=0)
    hover[:, 0, 3] += np.linspace(-0.004, 0.0, 16)
    T = np.concatenate([hover, T[1:]])
    clip = PlanarClip(cam, T, fps=30.0)
    run = tmp_path / "run"
    track_video(_Frames(clip, list(range(len(T)))), cam, {"initializer": {"max_frames": 5}}, run)
    info = json.loads((run / "run.json").read_text())
    reg = info["registration"]
    ate, length, ok, df = run_ate(run, T)
    assert reg["unposed_before"] >= 8, reg                  # the hover was not posed by tracking
    assert reg["registered"] == reg["unposed_before"], reg
    assert ok.all(), df.loc[~ok, "frame"].tolist()
    registered = df[df["frame"].isin(reg["registered_frames"])]
    assert (registered["state"] == "relocalized").all()
    assert reg["new_keyframes"] == 0                         # no parallax: the hover's frames add no points
    # the registered frames are where the camera was: the error after a Sim(3) alignment of the
    # whole run stays that of the tracked frames (~0.3 mm here)
    assert ate < 0.002 * length, f"ATE {ate:.4f} m on a {length:.2f} m path"


def test_the_frames_of_a_small_map_are_registered_into_the_main_map_one_by_one(tmp_path):
    """Two dark stretches cut a survey into three maps; loop closing is off here (so no Sim(3) merge
    by place recognition), relocalisation cannot succeed and the shared-frame bridge is off, so the
    ten frames between the two stretches stay a small map of their own. The main map holds the
    frames before them in time: the registration pass locates each of the small map's frames in it
    (guided by the main map's pose before the gap, then by the small map's own motion from the
    frames already registered, each pose checked against that motion), so those frames end in the
    main map with poses as accurate as its own. Without the pass they keep their own map."""
    cam = default_camera()
    T = survey_path(80, speed=0.008)
    clip = PlanarClip(cam, T, fps=30.0, dark=lambda i: 0.02 if (30 <= i < 38 or 48 <= i < 56) else 1.0)
    run = tmp_path / "run"
    cfg = {"relocalization": {"new_map_after_frames": 8, "min_inliers": 10 ** 6, "bridge": {"enabled": False}},
           "loop_closing": {"enabled": False}}
    track_video(_Frames(clip, list(range(len(T)))), cam, cfg, run)
    info = json.loads((run / "run.json").read_text())
    small = info["registration"]["small_maps"]
    df = pd.read_csv(run / "trajectory.csv")
    assert small["maps"] == 1 and 5 <= small["frames"] <= 10, small          # the small map tracking made
    between = df[(df["frame"] >= 38) & (df["frame"] < 48) & df["x"].notna()]
    assert len(between) >= 5
    assert (between["segment"] == 0).all(), between[["frame", "segment", "state"]]
    assert small["registered"] == len(between) and small["maps_left"] == 0, small
    # the registered frames sit where the camera was, in the main map's frame and scale
    main = df[(df["segment"] == 0) & df["x"].notna()]
    est, gt = main[["x", "y", "z"]].to_numpy(), T[main["frame"].to_numpy(), :3, 3]
    R, t, c = umeyama_alignment(est, gt, with_scale=True)
    err = np.linalg.norm(c * est @ R.T + t - gt, axis=1)
    length = float(np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1)))
    assert np.sqrt(np.mean(err ** 2)) < 0.003 * length
    assert err[main["frame"].isin(between["frame"]).to_numpy()].max() < 0.005 * length
