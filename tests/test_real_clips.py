"""End-to-end tracking on the real third-party underwater clips in ``../shared/data/real_underwater_clips``.

Nothing here is rendered by vbm: AQUALOC's deep-sea HEVC clip (968×608, artificial light) and the Girona
Sparus AUV clip (384×288, ~5 frames/s, with the vehicle's navigation). They are tracked with the defaults, as a
user would, and must stay fully posed in one map. The Sparus navigation is dead reckoning, not ground truth, so
its check is loose: after a Sim(3) the camera centres agree with it to a few % of the path, and the turn the
vehicle made (~23° of yaw) is the same turn in vbm's trajectory.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from vbm.geometry.umeyama import umeyama_alignment
from vbm.slam.run import track_video

REPO = Path(__file__).resolve().parent.parent


def _clips(shared_data: Path) -> Path:
    clips = shared_data / "real_underwater_clips"
    if not clips.is_dir():
        pytest.skip(f"{clips} not present")
    return clips


def _one_map_fully_posed(out: Path, n_frames: int) -> pd.DataFrame:
    table = pd.read_csv(out / "trajectory.csv")
    assert len(table) == n_frames
    assert table["x"].notna().all(), table.loc[table["x"].isna(), ["frame", "state"]]
    assert set(table["segment"]) == {0}
    run = json.loads((out / "run.json").read_text())
    assert [s["posed_frames"] for s in run["segments"]] == [n_frames]
    return table


def test_aqualoc_deep_sea_clip_fully_posed_in_one_map(shared_data: Path, tmp_path: Path) -> None:
    clips = _clips(shared_data)
    res = track_video(clips / "aqualoc_snippet.mp4", clips / "aqualoc_camera.yaml", None, tmp_path / "aq")
    assert res.n_frames == 80 and res.n_posed == 80
    table = _one_map_fully_posed(tmp_path / "aq", 80)
    # the clip moves: a trajectory of one repeated pose would also be "posed"
    steps = np.linalg.norm(np.diff(table[["x", "y", "z"]].to_numpy(float), axis=0), axis=1)
    assert np.count_nonzero(steps > 1e-6) >= 70


def test_aqualoc_clip_at_a_low_frame_rate_follows_the_full_rate_path(shared_data: Path, tmp_path: Path) -> None:
    # every 8th frame of the 20 fps clip (2.5 Hz, ~8 cm between frames at ~1 m from the amphorae):
    # the real-footage side of issue 14's low-frame-rate input. 2026-12-18: 10/10 posed in one map,
    # 0.040 % of the path from the full-rate run after Sim(3) (every 4th: 0.042 %, every 13th: 0.062 %)
    clips = _clips(shared_data)
    track_video(clips / "aqualoc_snippet.mp4", clips / "aqualoc_camera.yaml", None, tmp_path / "full")
    res = track_video(clips / "aqualoc_snippet.mp4", clips / "aqualoc_camera.yaml", None, tmp_path / "s8", stride=8)
    assert res.n_frames == 10 and res.n_posed == 10
    low = _one_map_fully_posed(tmp_path / "s8", 10).set_index("frame")
    full = pd.read_csv(tmp_path / "full" / "trajectory.csv").set_index("frame")
    a = low[["x", "y", "z"]].to_numpy(float)
    b = full.loc[low.index, ["x", "y", "z"]].to_numpy(float)
    r, t, s = umeyama_alignment(a, b, with_scale=True)
    err = np.linalg.norm((s * (r @ a.T)).T + t - b, axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(full[["x", "y", "z"]].to_numpy(float), axis=0), axis=1)))
    assert np.sqrt(np.mean(err ** 2)) < 0.005 * path


def _sparus_navigation(clips: Path, times: np.ndarray) -> dict:
    """The navigation's camera centres and camera→world rotations at the frames' times, read by
    bench/real_clips.py's ``navigation`` (one reader of that file for the bench and the test)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("real_clips_bench", REPO / "bench" / "real_clips.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench.navigation(clips, times)


def test_sparus_auv_clip_agrees_with_the_vehicle_navigation(shared_data: Path, tmp_path: Path) -> None:
    clips = _clips(shared_data)
    res = track_video(clips / "sparus_snippet.mp4", clips / "sparus_camera.yaml", None, tmp_path / "sp")
    assert res.n_frames == 22 and res.n_posed == 22
    table = _one_map_fully_posed(tmp_path / "sp", 22)
    nav = _sparus_navigation(clips, table["timestamp"].to_numpy(float))
    nav_c, nav_q = nav["C"], Rotation.from_quat(nav["q"])
    est = table[["x", "y", "z"]].to_numpy(float)
    r, t, s = umeyama_alignment(est, nav_c, with_scale=True)
    err = np.linalg.norm((s * (r @ est.T)).T + t - nav_c, axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(nav_c, axis=0), axis=1)))
    assert path > 0.3                                   # the vehicle moved ~0.5 m in the clip's 4.4 s
    # 2026-12-18: 2.4 cm RMS over 0.48 m (4.9 %); the navigation itself is dead reckoning at ~3 Hz
    assert np.sqrt(np.mean(err ** 2)) < 0.10 * path
    # the turn between the first and last frame, in the camera's own frame (R_wc_i^T R_wc_j), both
    # camera→world (the navigation's world→camera poses inverted); 24.6° vs 23.3° then
    vbm_q = Rotation.from_quat(table[["qx", "qy", "qz", "qw"]].to_numpy(float))
    turn_vbm = (vbm_q[0].inv() * vbm_q[-1]).as_rotvec()
    turn_nav = (nav_q[0].inv() * nav_q[-1]).as_rotvec()
    assert np.degrees(np.linalg.norm(turn_nav)) > 15.0
    assert np.degrees(np.linalg.norm(turn_vbm - turn_nav)) < 5.0
