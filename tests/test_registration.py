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


def test_a_small_map_moves_whole_by_a_frame_registered_from_it():
    """A small map (three frames, its own world: the true one moved by a similarity) of which one
    frame was registered into the main map: ``_bridge_small_maps`` moves the whole map into the
    main map by that frame's two poses, the scale from the depths of both maps' points seen from
    it, so its other frames land where the camera was (none of them has features here: no check
    can refuse). Without the join they keep their own map."""
    from types import SimpleNamespace

    from vbm.geometry.lie import pose_inverse, se3_exp
    from vbm.slam.atlas import Atlas
    from vbm.slam.map import Map
    from vbm.slam.registration import _bridge_small_maps, _Registrar, _sim3_pose
    from vbm.config import load_config
    from vbm.slam.tracking import project

    cfg = load_config("track")
    rng = np.random.default_rng(0)
    m = Map()
    seabed = np.c_[rng.uniform(-2.0, 4.0, (400, 2)), rng.normal(0.0, 0.02, 400)]

    def cam(x):            # 1.5 m above the seabed, looking down, moving along x
        T = np.diag([1.0, -1.0, -1.0, 1.0])
        T[:3, 3] = -T[:3, :3] @ np.array([x, 0.0, 1.5])
        return T

    true = [cam(0.4 * k) for k in range(6)]        # frames 0-2 main map, 3-5 the small map
    S_true = np.diag([0.5, 0.5, 0.5, 1.0]) @ se3_exp(np.array([0.3, -0.2, 0.1, 0.05, 0.1, -0.2]))  # X_L = S X
    desc = np.zeros((400, 32), np.uint8)
    pid_main = m.add_points(seabed, desc, np.zeros((400, 3), np.uint8), 0)
    pid_L = m.add_points(seabed @ S_true[:3, :3].T + S_true[:3, 3], desc, np.zeros((400, 3), np.uint8), 1)
    kfs = []
    for k, T in enumerate(true):
        seg, pids = (0, pid_main) if k < 3 else (1, pid_L)
        Tk = T if k < 3 else _sim3_pose(T, S_true)       # the camera in its own map
        kf = m.new_keyframe(k, float(k), Tk, seg)
        xn, z = project(Tk, m.xyz[pids])
        vis = (z > 0) & (np.abs(xn).max(axis=1) < 0.6)
        m.add_observations(kf, pids[vis], xn[vis])
        kfs.append(kf)
    slam = SimpleNamespace(map=m, cfg=cfg, events=[], fe=SimpleNamespace(f=500.0, w=640, h=480))
    slam.atlas = Atlas(m, cfg, slam.events)
    slam.keyframe_pose = slam.atlas.keyframe_pose
    slam.records = [SimpleNamespace(index=k, timestamp=float(k), inliers=100.0, ref_kf=k, T_c_ref=np.eye(4),
                                    ref_scale=1.0, segment=0 if k < 3 else 1) for k in range(6)]
    slam.voc = SimpleNamespace(ready=False)
    # frame 3 was registered into the main map (a keyframe there at the true pose); the small map
    # keeps its own keyframe of that frame (a twin)
    kf3 = m.new_keyframe(3, 3.0, true[3], 0)
    xn, z = project(true[3], m.xyz[pid_main])
    vis = (z > 0) & (np.abs(xn).max(axis=1) < 0.6)
    m.add_observations(kf3, pid_main[vis], xn[vis])
    slam.records[3].ref_kf = kf3.id
    reg = _Registrar(slam, cfg["registration"])
    small = {3: 1, 4: 1, 5: 1}
    for i in small:
        reg.own[i] = (kfs[i].T_cw.copy(), 1)
    got = _bridge_small_maps(slam, reg, small, 0, {}, cfg["registration"])
    assert len(got) == 1 and got[0]["scale_from"] == "depths", got
    assert abs(got[0]["scale"] - 2.0) < 1e-6
    for k in (4, 5):                  # the small map's other frames: in the main map, where the camera was
        kf = kfs[k]
        assert kf.segment == 0
        C, C_true = pose_inverse(kf.T_cw)[:3, 3], pose_inverse(true[k])[:3, 3]
        assert np.linalg.norm(C - C_true) < 1e-6
    assert slam.atlas.root(1) == 0


def test_a_small_map_registered_at_two_frames_takes_its_scale_from_their_span():
    """Two frames of a small map registered in the main map fix its Sim(3) (the scale from the
    distance between them in both maps, not one step's speed); an anchor its registration put
    elsewhere (10° off) refuses the join."""
    from vbm.geometry.lie import se3_exp
    from vbm.slam.registration import _sim3_pose, _two_anchor_sim3

    def cam(x):
        T = np.diag([1.0, -1.0, -1.0, 1.0])
        T[:3, 3] = -T[:3, :3] @ np.array([x, 0.1 * x, 1.5])
        return T

    S_true = np.diag([0.5, 0.5, 0.5, 1.0]) @ se3_exp(np.array([0.3, -0.2, 0.1, 0.05, 0.1, -0.2]))  # X_small = S X
    true = [cam(0.4 * k) for k in range(4)]
    anchors = [(k, true[k], _sim3_pose(true[k], S_true)) for k in (0, 3)]
    S, s = _two_anchor_sim3(anchors, 2.0, 0.25)
    assert abs(s - 2.0) < 1e-9
    assert np.allclose(S, np.linalg.inv(S_true), atol=1e-9)
    assert _two_anchor_sim3(anchors[:1], 2.0, 0.25) is None
    bad = se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.deg2rad(10.0)])) @ true[3]
    assert _two_anchor_sim3([anchors[0], (3, bad, anchors[1][2]), (1, true[1], _sim3_pose(true[1], S_true))],
                            2.0, 0.25) is False


def test_a_small_map_with_the_main_map_on_both_sides_is_left_to_gap_closure():
    """``_between_main_frames``: a small map's run (past unposed records and other small maps)
    with main-map frames on both sides is closed at both ends (gap closure places it by both);
    at the start of the dive, or beside another large map, it is not (one frame moves it)."""
    from vbm.slam.registration import _between_main_frames

    T = np.eye(4)
    # records: 0 main, 1 unposed, 2-3 small map 5, 4 small map 6, 5 main, 6 map 7 (not small)
    poses = [(T, 0, 0), None, (T, 5, 1), (T, 5, 2), (T, 6, 3), (T, 0, 4), (T, 7, 5)]
    small = {2: 5, 3: 5, 4: 6}
    assert _between_main_frames([2, 3], poses, small, 0)
    assert _between_main_frames([4], poses, small, 0)
    start = [None, (T, 5, 1), (T, 5, 2), (T, 0, 3)]           # the dive's first frames: one end only
    assert not _between_main_frames([1, 2], start, {1: 5, 2: 5}, 0)
    beside = [(T, 7, 0), (T, 5, 1), (T, 0, 2)]                 # another map (not small) before it
    assert not _between_main_frames([1], beside, {1: 5}, 0)
    moved = [(T, 0, 0), (T, 0, 1), (T, 0, 2)]                  # its own frames already moved into the main map
    assert _between_main_frames([1], moved, {1: 5}, 0)


def test_a_velocity_scaled_two_view_pose_no_map_point_checks_is_left_to_gap_closure():
    """A leftover frame's two-view pose from its neighbour keyframe (real essential matrix on a
    seabed) whose scale only the camera's speed guesses (no matched map point, no plane) is taken
    at the dive's end, where nothing else would place the frame, but refused when main-map frames
    lie on both sides of it (gap closure places such a run by both ends and checks that they meet:
    the 1 fps survey's frames registered this way landed 1-1.5 m off). Without the deferral the
    guess is taken there too."""
    from types import SimpleNamespace

    from vbm.config import load_config
    from vbm.slam.map import Map
    from vbm.slam.registration import _Registrar
    from vbm.slam.tracking import project

    cfg = load_config("track")
    rng = np.random.default_rng(1)
    seabed = np.c_[rng.uniform(-1.0, 2.0, (600, 2)), rng.normal(0.0, 0.05, 600)]

    def cam(x):            # 1.5 m above the seabed, looking down, 0.3 m a record along x
        T = np.diag([1.0, -1.0, -1.0, 1.0])
        T[:3, 3] = -T[:3, :3] @ np.array([x, 0.0, 1.5])
        return T

    true = [cam(0.3 * k) for k in range(5)]
    desc_all = rng.integers(0, 256, (600, 32), dtype=np.uint8)

    def seen(T):
        xn, z = project(T, seabed)
        vis = np.flatnonzero((z > 0) & (np.abs(xn).max(axis=1) < 0.5))
        return xn[vis], desc_all[vis]

    m = Map()
    kfs = [m.new_keyframe(k, float(k), true[k], 0) for k in (0, 1, 4)]
    xn1, d1 = seen(true[1])
    kfs[1].kp_xn, kfs[1].desc, kfs[1].kp_pid = xn1.astype(np.float32), d1, np.full(len(xn1), -1, np.int64)
    f = 500.0
    fe = SimpleNamespace(f=f, w=640, h=480, normalize=lambda px: (np.asarray(px, float) - 320.0) / f)
    slam = SimpleNamespace(map=m, fe=fe, cfg=cfg, records=[SimpleNamespace(index=k, timestamp=float(k)) for k in range(5)])
    xn2, d2 = seen(true[2])
    px2 = xn2 * f + 320.0
    # records 0, 1 and 4 posed in the main map (map 0), 2 (the frame) and 3 without a pose
    poses = [(true[0], 0, kfs[0].id), (true[1], 0, kfs[1].id), None, None, (true[4], 0, kfs[2].id)]
    reg = _Registrar(slam, cfg["registration"])
    reg.main = 0
    assert reg.two_view(2, px2, d2, poses, seed=2) is None           # main map on both sides: gap closure's
    assert reg.deferred == {2}
    # a record the pass registered into a small map (3: map 7, whose frame 4 is a small map's) is of
    # the run gap closure places too: the main map still lies on both sides
    reg.small = {4: 7}
    I = np.eye(4)
    assert reg._left_to_gap_closure(2, [(I, 0, 0), (I, 0, 1), None, (I, 7, 2), (I, 7, 3), (I, 0, 4)])
    assert not reg._left_to_gap_closure(2, [(I, 0, 0), (I, 0, 1), None, (I, 7, 2), (I, 7, 3), (I, 9, 4)])
    reg.small = {}
    ends = poses[:4] + [None]                                        # the dive ends: nothing else places it
    out = reg.two_view(2, px2, d2, ends, seed=2)
    assert out is not None and out.scale_from == "velocity" and len(out.pids) == 0
    C = -out.T_cw[:3, :3].T @ out.T_cw[:3, 3]
    assert np.linalg.norm(C - np.array([0.6, 0.0, 1.5])) < 0.02      # constant speed: the guess is right here
    off = _Registrar(slam, {**cfg["registration"],
                            "two_view": {**cfg["registration"]["two_view"], "defer_unchecked_velocity": False}})
    off.main = 0
    assert off.two_view(2, px2, d2, poses, seed=2) is not None
