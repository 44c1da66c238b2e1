"""The final registration pass: frames tracking left without a pose are located in the final map."""
from __future__ import annotations

import json

import numpy as np

from run_ate import run_ate
from test_wide_baseline import _Frames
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
