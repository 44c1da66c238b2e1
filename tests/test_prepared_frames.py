"""The tracking pass's prepared grey frames serve the offline refinement when they fit in
``frontend.keep_prepared_mb``: the same trajectory as decoding the input a second time."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from vbm.slam import track_video

REPO = Path(__file__).resolve().parent.parent
VIDEO = REPO / "sample_data" / "video.mp4"
CAMERA = REPO / "sample_data" / "camera_true.yaml"
END_S = 2.0   # 60 frames: initialisation, keyframes and the refinement over them


def test_refinement_uses_the_kept_frames_and_gives_the_same_trajectory(tmp_path):
    runs = {}
    for label, mb in (("kept", 256), ("again", 0)):
        track_video(VIDEO, CAMERA, {"frontend": {"keep_prepared_mb": mb}}, tmp_path / label, end=END_S)
        info = json.loads((tmp_path / label / "run.json").read_text())
        assert info["refinement"]["enabled"]
        runs[label] = (info["refinement"]["frames_from"], pd.read_csv(tmp_path / label / "trajectory.csv"))
    assert runs["kept"][0] == "kept from tracking" and runs["again"][0] == "input read again"
    a, b = runs["kept"][1], runs["again"][1]
    assert len(a) == len(b) > 0 and a["x"].notna().all()
    cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    assert np.array_equal(a[cols].to_numpy(), b[cols].to_numpy())   # the same greys: the same refinement


def test_a_long_input_is_read_again(tmp_path):
    """60 greys of 640x480 are 17.6 MB: with 10 MB kept the pass decodes the input again (bounded memory)."""
    track_video(VIDEO, CAMERA, {"frontend": {"keep_prepared_mb": 10}}, tmp_path / "r", end=END_S)
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert info["refinement"]["frames_from"] == "input read again"


def test_adaptive_clip_is_measured_on_every_nth_frame_and_each_pass_prepares_the_same_greys():
    from types import SimpleNamespace

    from vbm.slam import default_config
    from vbm.slam.frontend import Frontend
    from vbm.slam.processing import plan_processing, prepared_frames
    from vbm.slam.synthetic import PlanarClip, default_camera, survey_path
    cfg = default_config()["frontend"]
    cfg = {**cfg, "clahe": {**cfg["clahe"], "adaptive": {**cfg["clahe"]["adaptive"], "every_n_frames": 3}}}
    cam = default_camera()
    clip = PlanarClip(cam, survey_path(8))
    # hazy frames (a low-contrast band, so the measured clip rises above clip_limit and varies)
    frames = [SimpleNamespace(index=i, timestamp=i / 30, image=(clip.render(i).astype(np.float32) * (0.08 + 0.01 * i)
                                                             + 150).astype(np.uint8)) for i in range(8)]
    fe = Frontend(cam, cfg)
    measured = []
    clip_for = fe.clip_for
    fe.clip_for = lambda g: measured.append(clip_for(g)) or measured[-1]
    pf = prepared_frames(frames, plan_processing(cam, None, cfg), fe, 2)
    first = [f.gray for f in pf]
    assert len(measured) == 3                                  # frames 0, 3 and 6
    assert len(set(round(c, 6) for c in measured)) > 1 and max(measured) > fe.clip_limit
    again = [f.gray for f in pf]
    assert len(measured) == 6 and all(np.array_equal(a, b) for a, b in zip(first, again))
    pf.start()                                                 # begun before iterating (track_video's set-up)
    early = [f.gray for f in pf]
    assert len(measured) == 9 and all(np.array_equal(a, b) for a, b in zip(first, early))


def test_search_images_made_during_the_loop_are_the_refinements_own_bytes():
    """``NormalizeAhead`` (refinement.normalize_ahead_mb): the frames it reaches get exactly the
    image the pass would make; frames beyond its memory budget are left to the pass; stop() hands
    over what is done and ends the thread."""
    import time

    from vbm.slam.refinement import NormalizeAhead, _normalize
    rng = np.random.default_rng(3)
    greys = [(rng.random((60, 80)) * 255).astype(np.uint8) for _ in range(6)]
    ahead = NormalizeAhead(10.0, 4 * greys[0].nbytes)          # room for 4 of the 6
    for i, g in enumerate(greys):
        ahead.add(i, g)
    for _ in range(20000):                                     # until the thread has reached the queued frames
        if len(ahead._done) == 4:
            break
        time.sleep(0.005)
    done = ahead.stop()
    assert sorted(done) == [0, 1, 2, 3]
    assert all(np.array_equal(done[i], _normalize(greys[i], 10.0)) for i in done)
    assert not ahead._thread.is_alive() and ahead.stop() is done   # stopping twice is harmless


def test_refinement_with_its_search_images_made_during_the_loop_gives_the_same_trajectory(tmp_path):
    runs = {}
    for label, mb in (("ahead", 256), ("in_pass", 0)):
        track_video(VIDEO, CAMERA, {"refinement": {"normalize_ahead_mb": mb}}, tmp_path / label, end=END_S)
        info = json.loads((tmp_path / label / "run.json").read_text())
        runs[label] = (info["refinement"], pd.read_csv(tmp_path / label / "trajectory.csv"))
    assert runs["in_pass"][0]["frames_normalized_ahead"] == 0 and "normalize_ahead_cpu_s" not in runs["in_pass"][0]
    assert 0 <= runs["ahead"][0]["frames_normalized_ahead"] <= len(runs["ahead"][1])
    a, b = runs["ahead"][1], runs["in_pass"][1]
    assert a.equals(b)   # the same search images, whichever thread made them
