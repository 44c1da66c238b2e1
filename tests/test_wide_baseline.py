"""Wide-baseline tracking: low frame rates / stills, and recovery after a gap KLT cannot bridge."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from run_ate import run_ate
from vbm.slam import track_video
from vbm.slam.synthetic import PlanarClip, SynthFrame, default_camera, look_down_pose, survey_path


class _Frames:
    """The frames ``indices`` of a planar clip (a strided video, or one with a gap)."""

    def __init__(self, clip: PlanarClip, indices: list[int]):
        self.clip, self.indices, self.failed = clip, indices, []

    def __iter__(self):
        for i in self.indices:
            yield SynthFrame(i, i / self.clip.fps, self.clip.render(i))


def _ate(run, T_gt):
    return run_ate(run, T_gt, length_of="posed")


def _stills_path(n: int = 24, step: float = 0.22, height: float = 1.5) -> np.ndarray:
    """Photo-mode stills along a curving line: ``step`` m apart (~70 px of image motion), wobbling."""
    k = np.arange(n)
    return np.array([look_down_pose(-2.5 + step * i, 0.4 * np.sin(i / 6.0), height + 0.1 * np.sin(i / 5.0),
                                    yaw=0.15 * np.sin(i / 7.0), roll=0.04 * np.sin(i / 3.0),
                                    pitch=0.04 * np.cos(i / 4.0)) for i in k])


def test_stills_initialise_and_stay_tracked(tmp_path):
    cam = default_camera()
    T = _stills_path()
    clip = PlanarClip(cam, T, fps=1.0)
    track_video(_Frames(clip, list(range(len(T)))), cam, {}, tmp_path / "run")
    ate, length, ok, df = _ate(tmp_path / "run", T)
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert info["wide_baseline"]["init_by_descriptors"] == 1     # KLT could not initialise on its own
    # (afterwards KLT guided by the predicted pose follows: the initial pair's motion is the first
    # velocity; descriptor tracking of frames is tested after a gap, below)
    assert ok.mean() >= 0.95, df["state"].tolist()
    assert (df["state"] != "lost").all()
    assert ate < 0.005 * length, f"ATE {ate:.4f} m on a {length:.2f} m path"
    # the same stills without descriptor tracking never get going: what this test guards (the stills
    # mode, SfM after tracking for low-rate input tracking posed little of, is off for the control)
    track_video(_Frames(clip, list(range(len(T)))), cam, {"wide_baseline": {"enabled": False},
                                                          "stills": {"enabled": False}}, tmp_path / "klt")
    assert pd.read_csv(tmp_path / "klt" / "trajectory.csv")["x"].notna().mean() < 0.5


def test_descriptor_tracking_recovers_after_a_klt_gap(tmp_path):
    cam = default_camera()
    T = survey_path(150)
    clip = PlanarClip(cam, T)
    gap = (60, 100)         # 40 frames (0.4 m, ~120 px) missing: KLT cannot bridge it
    idx = [i for i in range(len(T)) if not gap[0] <= i < gap[1]]
    track_video(_Frames(clip, idx), cam, {}, tmp_path / "run")
    ate, length, ok, df = _ate(tmp_path / "run", T)
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    after = df[df["frame"] == gap[1]].iloc[0]
    assert after["state"] == "tracked" and np.isfinite(after["x"])    # not lost: found by descriptors
    assert info["wide_baseline"]["frames"] >= 1
    assert not [e for e in info["events"] if e["event"] == "lost"]
    assert ok.mean() >= 0.99
    assert ate < 0.003 * length, f"ATE {ate:.4f} m on a {length:.2f} m path"


def test_stills_too_far_apart_for_one_map_start_new_maps_at_once(tmp_path):
    """Two stills 0.75 m apart at 1 m height (half the view each): the frame after them shares no
    point with the map seen two frames before, so no pose in that map is possible; the pair
    (last frame, this frame) still initialises a new map at once, and every frame keeps a pose.
    The new map shares that last frame with the old one, which merges the two (scale from the
    depth ratios or the seabed plane); whether merged or not, each map is right on its own."""
    cam = default_camera()
    x = -2.6 + np.r_[np.arange(8) * 0.3, 2.1 + 0.75 * np.arange(1, 3), 3.6 + 0.3 * np.arange(1, 9)]
    T = np.array([look_down_pose(float(xi), 0.15 * np.sin(i / 4.0), 1.0 + 0.05 * np.sin(i / 3.0),
                                 roll=0.03 * np.sin(i / 2.0)) for i, xi in enumerate(x)])
    clip = PlanarClip(cam, T, fps=1.0)
    track_video(_Frames(clip, list(range(len(T)))), cam, {}, tmp_path / "run")
    df = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    restarts = [e for e in info["events"] if e.get("reason") == "lost at a wide baseline"]
    assert restarts, info["events"]
    assert df["x"].notna().mean() >= 0.9, df["state"].tolist()
    info_maps = info["segments"]
    # the jump cannot be tracked in one map: new maps, kept apart or merged by their shared frame
    assert len(info_maps) + sum(len(m.get("merged_maps", [])) for m in info_maps) >= 2, info_maps
    for k, g in df[df["x"].notna()].groupby("segment"):  # each map is right on its own
        if len(g) >= 4:
            ate, length, _, _ = run_ate_frames(tmp_path / "run", T, g["frame"].to_numpy())
            assert ate < 0.01 * length, f"map {k}: ATE {ate:.4f} m on {length:.2f} m"


def run_ate_frames(run, T_gt, frames):
    """ATE (Sim(3)-aligned) and true path length over the given frames of a run."""
    from vbm.geometry.umeyama import umeyama_alignment
    df = pd.read_csv(run / "trajectory.csv").set_index("frame").loc[frames]
    est, gt = df[["x", "y", "z"]].to_numpy(), T_gt[frames, :3, 3]
    R, t, c = umeyama_alignment(est, gt, with_scale=True)
    err = np.linalg.norm((c * (R @ est.T)).T + t - gt, axis=1)
    return float(np.sqrt(np.mean(err ** 2))), float(np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1))), None, df
