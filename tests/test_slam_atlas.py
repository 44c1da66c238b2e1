"""The atlas of maps end to end, on small (320×240) synthetic clips: a few seconds of CPU each.

A long loss starts a new map; one that overlaps an older map merges into it; one that never
overlaps is kept as a map of its own (never rewritten as lost); a loop is closed.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import pandas as pd

from two_seabeds import TwoSeabeds
from vbm.camera.pinhole import PinholeCamera
from vbm.geometry.umeyama import umeyama_alignment
from vbm.io.ply import read_point_cloud
from vbm.io.trajectory import read_tum
from vbm.slam import track_video
from vbm.slam.synthetic import PlanarClip, loop_path, survey_path

CAM = PinholeCamera(320, 240, 228.5, 228.5, 159.5, 119.5)
FAST_NEW_MAP = {"relocalization": {"new_map_after_frames": 8}}
# the merge path of a new map begun after a long loss (without the bridge, which would begin it at
# once and, while it cannot initialise in the dark, relocalise into the old map instead)
LOSS_THEN_NEW_MAP = {"relocalization": {"new_map_after_frames": 8, "bridge": {"enabled": False}}}


def _ate_per_map(run: Path, T_gt: np.ndarray) -> dict[int, tuple[float, int]]:
    """{segment: (ATE after its own Sim(3) alignment, poses)} from trajectory.csv."""
    df = pd.read_csv(run / "trajectory.csv")
    out = {}
    for k, g in df[df["x"].notna()].groupby("segment"):
        est, gt = g[["x", "y", "z"]].to_numpy(), T_gt[g["frame"].to_numpy(), :3, 3]
        R, t, c = umeyama_alignment(est, gt, with_scale=True)
        out[int(k)] = (float(np.sqrt(np.mean(np.sum(((c * est @ R.T) + t - gt) ** 2, 1)))), len(g))
    return out


def test_a_new_map_after_a_long_loss_merges_into_the_old_one(tmp_path):
    T = survey_path(130, speed=0.008)
    clip = PlanarClip(CAM, T, texture_size=1024, dark=lambda i: 0.02 if 40 <= i < 62 else 1.0)
    track_video(clip, CAM, LOSS_THEN_NEW_MAP, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    kinds = [e["event"] for e in info["events"]]
    assert "new_segment" in kinds and "segment_merged" in kinds
    assert [s["segment"] for s in info["segments"]] == [0] and info["segments"][0]["merged_maps"] == [1]
    assert info["merges"][0]["map"] == 1 and info["merges"][0]["into_segment"] == 0
    ate = _ate_per_map(tmp_path / "run", T)
    assert list(ate) == [0] and ate[0][1] >= 100                 # both maps' frames, in one world frame
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert ate[0][0] < 0.005 * length


def test_maps_that_never_meet_are_each_kept_with_their_own_files(tmp_path):
    T = survey_path(120, speed=0.008)
    track_video(TwoSeabeds(CAM, T, 55, 70), CAM, FAST_NEW_MAP, tmp_path / "run")
    run = tmp_path / "run"
    info = json.loads((run / "run.json").read_text())
    assert [s["segment"] for s in info["segments"]] == [0, 1] and info["merges"] == []
    df = pd.read_csv(run / "trajectory.csv")
    posed = df["x"].notna()
    assert (df.loc[~posed, "segment"].isna()).all() and set(df.loc[posed, "segment"]) == {0, 1}
    assert not ((df["state"] == "lost") & posed).any()
    assert posed.sum() >= 100 and info["counts"]["posed"] == posed.sum()
    # main map (more posed frames) is 0 and fills trajectory.tum / map.ply; the other has its own files
    n0, n1 = int((df["segment"] == 0).sum()), int((df["segment"] == 1).sum())
    assert n0 >= n1 and len(read_tum(run / "trajectory.tum")) == n0
    assert len(read_tum(run / "trajectory_segment_1.tum")) == n1
    assert info["segment_files"] == {"1": ["trajectory_segment_1.tum", "map_segment_1.ply"]}
    assert len(read_point_cloud(run / "map_segment_1.ply")[0]) == info["segments"][1]["map_points"] > 100
    ate = _ate_per_map(run, T)
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert ate[0][0] < 0.005 * length and ate[1][0] < 0.005 * length
    # vbm evaluate takes the main map only (one world frame), and says what it left out
    from vbm.evaluate import evaluate
    gt = tmp_path / "gt.csv"
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv
    write_trajectory_csv(gt, trajectory_table(np.arange(len(T)), np.arange(len(T)) / 30.0, T, ["tracked"] * len(T)))
    res = evaluate(run, gt, None, plots=False)
    assert res.association.n_matched == n0 and res.association.est_other_maps == n1
    assert res.summary()["radius"]["rmse"] < 0.005 * length


def test_a_loop_is_closed_and_the_circle_stays_accurate(tmp_path):
    T = loop_path(150, radius=0.6)
    clip = PlanarClip(CAM, T, texture_size=1024, metres_per_texel=0.003)
    track_video(clip, CAM, {"loop_closing": {"min_keyframe_gap": 8}}, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    loops = [e for e in info["events"] if e["event"] == "loop_closed"]
    assert loops
    kf_frame = pd.read_csv(tmp_path / "run" / "keyframes.csv").set_index("keyframe")["frame"]
    assert kf_frame[loops[0]["loop_keyframe"]] <= 5             # back at the start (keyframe 0 or the init pair's)
    ate = _ate_per_map(tmp_path / "run", T)
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert list(ate) == [0] and ate[0][1] == 150 and ate[0][0] < 0.003 * length   # measured 7.6 mm on 4.3 m


def _force_loss_at_frames_50_51(monkeypatch) -> dict[str, int]:
    """Tracking (and relocalisation, as in haze) fails at frames 50-51 of the clip; returns the
    frame being processed ({"frame": index}, kept current) for other forced events."""
    import vbm.slam.system as system

    real_estimate, real_process = system.estimate_pose, system.SlamSystem.process
    at = {"frame": -1}

    def process(self, index, *a, **k):
        at["frame"] = index
        return real_process(self, index, *a, **k)

    def estimate_pose(*a, **k):
        est = real_estimate(*a, **k)
        if 50 <= at["frame"] < 52:
            est.ok = False
        return est

    monkeypatch.setattr(system.SlamSystem, "process", process)
    monkeypatch.setattr(system, "estimate_pose", estimate_pose)
    monkeypatch.setattr(system, "relocalize", lambda *a, **k: None)
    return at


def test_lost_at_video_rate_a_new_map_starts_at_once_and_merges_by_the_shared_frame(tmp_path, monkeypatch):
    """Tracking fails at frames 50-51 (forced; relocalisation too, as in haze): the new map begins
    from frame 49, the last posed one, and is merged into the old map by that frame as soon as it
    initialises: one world frame, the scale from the two maps' depths in frame 49."""
    _force_loss_at_frames_50_51(monkeypatch)
    T = survey_path(110, speed=0.008)
    cfg = {"wide_baseline": {"enabled": False}, "refinement": {"enabled": False}}
    track_video(PlanarClip(CAM, T, texture_size=1024), CAM, cfg, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    new = [e for e in info["events"] if e["event"] == "new_segment"]
    assert new and new[0]["frame"] == 50 and new[0]["from_frame"] == 49
    assert [m["found"] for m in info["merges"]] == ["shared frame"] and info["merges"][0]["into_segment"] == 0
    assert [s["segment"] for s in info["segments"]] == [0]
    df = pd.read_csv(tmp_path / "run" / "trajectory.csv")
    assert not (df["x"].notna() & (df["state"] == "lost")).any()
    ate = _ate_per_map(tmp_path / "run", T)
    assert list(ate) == [0] and ate[0][1] >= 100                 # both maps' frames, in one world frame
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert ate[0][0] < 0.01 * length


def test_a_frame_that_is_a_keyframe_of_both_maps_becomes_one_keyframe(tmp_path, monkeypatch):
    """As above, with the shared frame 49 a keyframe of the old map too (every frame is one at low
    frame rates): after the last frame the two keyframes of frame 49 are one, their observations
    of the same features fused into one point each, so keyframes.csv and COLMAP's images.txt name
    each frame once and the two parts of the map share points."""
    import vbm.slam.system as system

    at = _force_loss_at_frames_50_51(monkeypatch)
    real_need = system.need_keyframe

    def need_keyframe(*a, **k):
        return True if at["frame"] == 49 else real_need(*a, **k)

    monkeypatch.setattr(system, "need_keyframe", need_keyframe)
    T = survey_path(110, speed=0.008)
    cfg = {"wide_baseline": {"enabled": False}, "refinement": {"enabled": False}}
    track_video(PlanarClip(CAM, T, texture_size=1024), CAM, cfg, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [m["found"] for m in info["merges"]] == ["shared frame"] and info["merges"][0]["frame"] == 49
    twins = info["twin_keyframes_fused"]
    assert [t["frame"] for t in twins] == [49] and twins[0]["fused"] >= 20
    kf = pd.read_csv(tmp_path / "run" / "keyframes.csv")
    assert kf["frame"].is_unique and 49 in set(kf["frame"])
    names = (tmp_path / "run" / "colmap" / "images.txt").read_text().splitlines()[4::2]
    names = [ln.split()[-1] for ln in names]
    assert len(names) == len(set(names)) == len(kf)
    ate = _ate_per_map(tmp_path / "run", T)
    assert list(ate) == [0] and ate[0][1] >= 100
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert ate[0][0] < 0.01 * length


def test_a_refused_shared_frame_merge_is_tried_again_as_the_new_map_grows(tmp_path, monkeypatch):
    """As above, but the merge at the new map's initialisation is refused (forced: in haze a new
    map's first points are too few or too noisy for the depth-ratio scale): it is tried again at
    the new map's next keyframes and joins the two maps then."""
    import vbm.slam.atlas as atlas

    _force_loss_at_frames_50_51(monkeypatch)
    real_try = atlas.Atlas.try_bridge

    def try_bridge(self, p, f, retry=False):
        return False if not retry else real_try(self, p, f, retry=True)

    monkeypatch.setattr(atlas.Atlas, "try_bridge", try_bridge)
    T = survey_path(110, speed=0.008)
    cfg = {"wide_baseline": {"enabled": False}, "refinement": {"enabled": False},
           "loop_closing": {"final_merge": False}}
    track_video(PlanarClip(CAM, T, texture_size=1024), CAM, cfg, tmp_path / "run")
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [m["found"] for m in info["merges"]] == ["shared frame (retried)"]
    assert [s["segment"] for s in info["segments"]] == [0]
    ate = _ate_per_map(tmp_path / "run", T)
    assert list(ate) == [0] and ate[0][1] >= 100
    length = float(np.sum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)))
    assert ate[0][0] < 0.01 * length


def test_seabed_plane_scale_joins_maps_that_see_different_parts_of_the_shared_frame():
    """Low frame rate: two maps seen from one camera cover different image halves (no depth-ratio
    pairs); the planes their points lie on give the scale between them. A scene that is not one
    smooth seabed (a step) or planes that disagree are refused."""
    from vbm.slam.map_scale import plane_scale

    rng = np.random.default_rng(3)
    cfg = {"min_points": 30, "max_residual": 0.08, "max_angle_deg": 8.0}
    n = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])   # a sloping seabed 1.5 m away

    def seabed(x_range, count, d=1.5, relief=0.01):
        xy = np.column_stack([rng.uniform(*x_range, count), rng.uniform(-0.5, 0.5, count)])
        z = (d - n[0] * xy[:, 0] - n[1] * xy[:, 1]) / n[2] + rng.normal(0, relief, count)
        return np.column_stack([xy, z])

    old, new = seabed((-0.8, -0.1), 120), seabed((0.1, 0.8), 90)
    got = plane_scale(old, new / 1.7, cfg)           # the new map's units are 1/1.7 of the old one's
    assert got is not None and abs(got[0] - np.log(1.7)) < 0.02 and got[1] < 0.02
    step = new.copy()
    step[::2, 2] += 0.4                                # half the points on a ledge: no one plane
    assert plane_scale(old, step, cfg) is None
    tilted = new @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]]).T
    assert plane_scale(old, tilted, cfg) is None      # 17° apart: not the same seabed in this camera


def test_a_new_map_sharing_no_image_places_takes_its_scale_from_the_camera_speed():
    """1 fps over rough ground: the old map (frames 0, 1) and the new one (frames 1, 2, in units
    2.5x smaller) see different halves of the shared frame 1, over a stepped seabed no plane fits:
    no depth-ratio pairs, no plane. The old map's steady speed against the new map's first step
    gives the scale, the new map moves into the old one's frame, and frame 2 lands where it is."""
    from vbm.config import load_config
    from vbm.geometry.lie import pose_inverse
    from vbm.slam.atlas import Atlas
    from vbm.slam.map import Map
    from vbm.slam.synthetic import look_down_pose

    cfg = load_config("track")
    rng = np.random.default_rng(5)
    T_cw = [pose_inverse(look_down_pose(0.5 * i, 0.0, 1.0)) for i in range(3)]   # 0.5 m/s, stills 1 s apart
    m = Map()
    atlas = Atlas(m, cfg)

    def points(x0, x1, count, scale, segment):
        xy = np.column_stack([rng.uniform(x0, x1, count), rng.uniform(-0.5, 0.5, count)])
        z = np.where(xy[:, 0] % 0.2 < 0.1, 0.0, 0.3)           # a stepped reef: no one plane
        X = np.column_stack([xy, z]) * scale
        return m.add_points(X, np.zeros((count, 32), np.uint8), np.zeros((count, 3), np.uint8), segment)

    def keyframe(i, scale, segment, pids):
        T = T_cw[i].copy()
        T[:3, 3] *= scale
        kf = m.new_keyframe(i, float(i), T, segment)
        m.add_observations(kf, pids, np.zeros((len(pids), 2)))
        return kf

    s_new = 1 / 2.5
    old = points(0.1, 0.4, 80, 1.0, 0)                 # seen by frames 0 and 1 (frame 1's one half)
    k0, k1 = keyframe(0, 1.0, 0, old), keyframe(1, 1.0, 0, old)
    seg = atlas.new_segment()
    new = points(0.6, 0.9, 80, s_new, seg)             # seen by frames 1 and 2 (its other half)
    n1, n2 = keyframe(1, s_new, seg, new), keyframe(2, s_new, seg, new)
    bridge = {"segment": 0, "frame": 1, "kf": k1.id, "T_c_kf": np.eye(4), "kf_scale": 1.0,
              "speed": (0.5, 0.5)}                       # the old map's last two speeds (its units / s)
    joined = atlas.start_bridge(bridge, n1.id, 500.0)
    assert joined is not None and joined.moved == seg and joined.into == 0
    assert atlas.merges[0]["found"] == "shared frame, camera speed"
    assert abs(joined.scale - 2.5) < 1e-6
    C2 = pose_inverse(m.keyframes[n2.id].T_cw)[:3, 3]
    assert np.allclose(C2, [1.0, 0.0, 1.0], atol=1e-6)  # frame 2 where it is, in the old map's metres
    # an unsteady camera (its last two speeds 40 % apart) is not trusted: the maps stay apart
    m2 = Map()
    atlas2 = Atlas(m2, cfg)
    m, atlas = m2, atlas2
    old = points(0.1, 0.4, 80, 1.0, 0)
    k0, k1 = keyframe(0, 1.0, 0, old), keyframe(1, 1.0, 0, old)
    seg = atlas.new_segment()
    new = points(0.6, 0.9, 80, s_new, seg)
    n1, n2 = keyframe(1, s_new, seg, new), keyframe(2, s_new, seg, new)
    assert atlas.start_bridge({**bridge, "kf": k1.id, "speed": (0.5, 0.3)}, n1.id, 500.0) is None
    assert not atlas.merges and atlas.pending_bridges


def test_a_shared_frame_join_keeps_its_own_gauge_only_until_points_connect_it():
    """A map joined by a shared frame shares no points with the old one: global BA holds one of its
    keyframes fixed as well (its gauge). Once points connect the two parts (a merge or loop fused
    them), that second fixed keyframe would hold the join's scale error in place: it is released."""
    from vbm.config import load_config
    from vbm.slam.atlas import Atlas
    from vbm.slam.map import Map

    m = Map()
    atlas = Atlas(m, load_config("track"))
    rng = np.random.default_rng(0)
    a = m.add_points(rng.normal(size=(60, 3)), np.zeros((60, 32), np.uint8), np.zeros((60, 3), np.uint8))
    b = m.add_points(rng.normal(size=(60, 3)), np.zeros((60, 32), np.uint8), np.zeros((60, 3), np.uint8))
    k = [m.new_keyframe(i, float(i), np.eye(4)) for i in range(4)]
    for kf, p in zip(k, [a, a, b, b]):
        m.add_observations(kf, p, np.zeros((len(p), 2)))
    atlas.gauge_kfs[0] = [k[2].id]                     # frames 2-3: a map bridged in by a shared frame
    assert atlas.gauges(0, k[0].id, 30) == [k[0].id, k[2].id]
    m.add_observations(k[2], a[:40], np.zeros((40, 2)))   # 40 of the old part's points found again there
    assert atlas.gauges(0, k[0].id, 30) == [k[0].id]
    assert atlas.gauges(0, k[0].id, 50) == [k[0].id, k[2].id]   # too few to count as connected


def test_a_keyframe_culled_twice_follows_every_rescale_of_its_chain():
    """Frames tracked against a keyframe culled into another that was culled in turn take the pose
    through both links; a map rescaled after tracking (approx_exact's working distance, the final
    marker scale) must rescale both links. Before, the first link kept the scale it had when culled:
    the 30 mm tube survey's frames of such a keyframe sat up to 0.09 map units off, and the
    refinement, searching from there, found a few dozen of their ~900 points and turned them by 11.5°."""
    from vbm.config import load_config
    from vbm.geometry.lie import pose_inverse
    from vbm.slam.atlas import Atlas
    from vbm.slam.map import Map

    def pose(c: np.ndarray, yaw: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        T[:3, 3] = -T[:3, :3] @ c
        return T

    m = Map()
    atlas = Atlas(m, load_config("track"))
    true = [pose(np.array([0.3 * i, 0.1 * i * i, 1.0]), 0.2 * i) for i in range(3)]
    k = [m.new_keyframe(i, float(i), t.copy()) for i, t in enumerate(true)]

    def cull(child: int, parent: int) -> None:
        atlas.keyframe_removed(k[child].id, k[parent].id, m.keyframes[k[child].id].T_cw
                               @ pose_inverse(m.keyframes[k[parent].id].T_cw))
        m.remove_keyframe(k[child].id)

    cull(2, 1)
    atlas.rescale(0, 2.0)          # the world doubled: k1 (alive) gains the scale, k2's link was made before
    cull(1, 0)
    atlas.rescale(0, 0.25)         # net scale 0.5
    T, seg, s = atlas.keyframe_pose(k[2].id)
    expect = true[2].copy()
    expect[:3, 3] *= 0.5
    assert seg == 0 and s == pytest.approx(0.5)   # a frame recorded against k2 (ref_scale 1) scales by 0.5 too
    assert np.allclose(T, expect, atol=1e-12)
    T1, _, s1 = atlas.keyframe_pose(k[1].id)
    assert s1 == pytest.approx(0.5) and np.allclose(T1[:3, 3], 0.5 * true[1][:3, 3], atol=1e-12)
