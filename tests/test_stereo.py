"""RT-3DP (vbm.stereo): fitness peak, GA convergence, pose chain, tracker end to end on rendered stereo pairs."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vbm.config import load_yaml, configs_dir
from vbm.errors import ConfigError
from vbm.stereo import chain_poses, rig_to_left, synthetic as syn, track_stereo
from vbm.stereo import fitness as fit
from vbm.stereo.ga import GAParams, GeneticSearch, compose4, invert4, pose4_matrix
from vbm.stereo.rig_frame import RigGeometry, hand_frame
from vbm.stereo.search_model import build_search_model, grid_offsets


# RT-3DP runs its kernels on one thread (configs/rt3dp.yaml threads: 1); so do these tests
pytestmark = pytest.mark.usefixtures("one_numba_thread")


@pytest.fixture(scope="module")
def cfg() -> dict:
    return load_yaml(configs_dir() / "rt3dp.yaml")


@pytest.fixture(scope="module")
def scene():
    rig, T_HL, _ = syn.paper_rig()
    texture = syn.seabed_texture(np.random.default_rng(3), 1600, 1200)
    return rig, T_HL, syn.PlaneScene(texture, 0.0006, 0.8)


def _fitness_fn(geo, model, images, cfg):
    fc = cfg["fitness"]

    def F(genes):
        return fit.population_fitness(np.atleast_2d(genes), model.points, model.hue, model.bright,
                                      model.hue_weight, geo.R_LH, geo.t_LH, geo.R_RL, geo.t_RL, geo.code_l,
                                      geo.p_l, geo.code_r, geo.p_r, images.left_hue, images.left_bright,
                                      images.right_hue, images.right_bright, fc["hue_scale"],
                                      fc["brightness_scale"], fc["brightness_zero_mean"], fc["margin_px"])[0]
    return F


def _model_and_frame(scene, cfg, true_phi, depth=0.8, noise=1.5):
    rig, T_HL, sc = scene
    geo = RigGeometry.from_rig(rig)
    rng = np.random.default_rng(5)
    l0, r0 = sc.render_pair(rig, T_HL, np.eye(4), noise, rng)
    im0 = fit.prepare_stereo(l0, r0, cfg["fitness"]["blur_sigma_px"])
    model = build_search_model(im0, geo, depth, 0, cfg["search_model"])
    l1, r1 = sc.render_pair(rig, T_HL, syn.rig_pose(*true_phi), noise, rng, right_gain=1.1)
    im1 = fit.prepare_stereo(l1, r1, cfg["fitness"]["blur_sigma_px"])
    return geo, model, im0, im1


def test_hand_frame_is_the_rig_centre(scene):
    rig, T_HL, _ = scene
    # the synthetic rig was built from Σ_H: hand_frame must give the same frame back
    assert np.allclose(hand_frame(rig) @ T_HL, np.eye(4), atol=1e-12)


def test_grid_matches_the_paper(cfg):
    off = grid_offsets(cfg["search_model"])
    e1, e2 = cfg["search_model"]["e1_px"], cfg["search_model"]["e2_px"]
    # eq. 6: −120 + i·e1, −110 + j·e2, as far as the ±120 × ±110 px window reaches
    assert off[:, 0].min() == -120 and 120 - e1 < off[:, 0].max() <= 120
    assert off[:, 1].min() == -110 and 110 - e2 < off[:, 1].max() <= 110
    assert np.allclose(np.diff(np.unique(off[:, 0])), e1) and np.allclose(np.diff(np.unique(off[:, 1])), e2)
    assert len(off) == len(np.arange(-120, 121, cfg["search_model"]["e1_px"])) * len(np.arange(-110, 111, cfg["search_model"]["e2_px"]))


def test_fitness_peaks_at_the_true_pose(scene, cfg):
    true = np.array([0.012, -0.007, 0.015, np.radians(2.5)])
    geo, model, _, im1 = _model_and_frame(scene, cfg, true)
    F = _fitness_fn(geo, model, im1, cfg)
    f_true = F(true)[0]
    # one-axis sweeps: every axis peaks within one sample of the truth
    steps = {0: 0.001, 1: 0.001, 2: 0.002, 3: np.radians(0.2)}
    for axis, h in steps.items():
        offs = np.arange(-10, 11) * h
        g = np.tile(true, (len(offs), 1))
        g[:, axis] += offs
        f = F(g)
        assert abs(offs[int(np.argmax(f))]) <= h + 1e-12, (axis, f)
    # and the truth beats a cloud of random poses around it
    rng = np.random.default_rng(0)
    cloud = true + rng.uniform(-1, 1, (500, 4)) * [0.02, 0.02, 0.03, np.radians(4)]
    far = np.linalg.norm((cloud - true) / [0.002, 0.002, 0.004, np.radians(0.4)], axis=1) > 1
    assert f_true > F(cloud)[far].max()
    assert 0 < f_true <= 1


def test_fitness_hue_is_circular():
    # a hue of 250 against 5 (of 256) is 11 apart, not 245
    img = np.full((4, 4), 250, np.uint8)
    v, ok = fit.sample_hue(img, 1.5, 1.5)
    assert ok and v == pytest.approx(250.0)
    img[:, 2:] = 5
    v, _ = fit.sample_hue(img, 1.5, 1.0)  # halfway between 250 and 5 (= 261) on the circle
    assert v == pytest.approx((250.0 + 11.0 / 2) % 256)


def test_depth_measurement_by_stereo(scene, cfg):
    from vbm.stereo.tracker import RT3DPTracker, Settings
    rig, T_HL, sc = scene
    tr = RT3DPTracker(rig, Settings.from_config(cfg))
    l0, r0 = sc.render_pair(rig, T_HL, syn.rig_pose(0, 0, 0.03, 0), 1.0, np.random.default_rng(1))
    tr.step(0, l0, r0)
    assert tr.depths[0] == pytest.approx(0.77, abs=0.002)
    # the per-point plane sweep puts (nearly) every model point on that plane too
    pd_ = tr.model.point_depth
    assert pd_ is not None and np.median(np.abs(pd_ - 0.77)) < 0.002
    assert np.mean(np.abs(pd_ - 0.77) < 0.005) > 0.9


def test_ga_converges_to_a_known_offset(scene, cfg):
    true = np.array([0.008, 0.005, -0.01, np.radians(-1.5)])
    geo, model, _, im1 = _model_and_frame(scene, cfg, true)
    F = _fitness_fn(geo, model, im1, cfg)
    params = GAParams.from_config(cfg["ga"])
    ga = GeneticSearch(params, np.random.default_rng(11))
    ga.reset(np.zeros(4))
    for _ in range(40):  # 40 video frames' worth of generations on the same pair
        best = ga.evolve(F)
    err = best - true
    assert np.all(np.abs(err[:3]) < [0.0015, 0.0015, 0.003]), err
    assert abs(np.degrees(err[3])) < 0.25
    # deterministic: the same seed gives the same population
    runs = []
    for _ in range(2):
        g = GeneticSearch(params, np.random.default_rng(11))
        g.reset(np.zeros(4))
        for _ in range(5):
            g.evolve(F)
        runs.append(g.genes.copy())
    assert np.array_equal(runs[0], runs[1])


def test_pose_chain_eq5_matches_direct_composition():
    rng = np.random.default_rng(2)
    phis = np.column_stack([rng.normal(0, 0.05, (30, 3)), rng.normal(0, 0.2, 30)])
    rel = [pose4_matrix(p) for p in phis]
    chained = chain_poses(rel)
    # direct composition of the same motions, left to right
    T = np.eye(4)
    for k, p in enumerate(phis):
        T = T @ pose4_matrix(p)
        assert np.allclose(chained[k + 1], T, atol=1e-12)
    # and the 4-DOF group law the GA uses agrees with the matrices
    acc = np.zeros(4)
    for p in phis:
        acc = compose4(acc, p)
    assert np.allclose(pose4_matrix(acc), chained[-1], atol=1e-10)
    assert np.allclose(compose4(invert4(phis[0]), phis[0]), 0, atol=1e-12)
    # relative motions recovered from absolute poses chain back to them (eq. 4 then eq. 5)
    T_abs = chained
    rel2 = [np.linalg.inv(a) @ b for a, b in zip(T_abs[:-1], T_abs[1:])]
    assert np.allclose(chain_poses(rel2, T_abs[0]), T_abs, atol=1e-10)


def test_rig_to_left_maps_hand_poses_to_camera_poses(scene):
    rig, T_HL, _ = scene
    T_wh = np.stack([np.eye(4), syn.rig_pose(0.1, -0.05, 0.02, 0.3)])
    T_wc = rig_to_left(T_wh, np.linalg.inv(T_HL))
    # world = first left camera: T_wc = T_LH · T_wh · T_HL, and the first pose is the identity
    assert np.allclose(T_wc[0], np.eye(4), atol=1e-12)
    assert np.allclose(T_wc[1], np.linalg.inv(T_HL) @ T_wh[1] @ T_HL, atol=1e-12)


def _path(n: int, step: float, turn: float = 0.0) -> np.ndarray:
    k = np.arange(n)
    return np.column_stack([k * step, 0.4 * k * step, 0.1 * k * step * 0, k * turn])


def test_track_stereo_follows_a_rendered_path(scene, cfg, tmp_path):
    rig, T_HL, sc = scene
    path = _path(45, 0.002, np.radians(0.2))
    rng = np.random.default_rng(4)
    pairs = [sc.render_pair(rig, T_HL, syn.rig_pose(*p), 1.5, rng) for p in path]
    res = track_stereo([p[0] for p in pairs], [p[1] for p in pairs], rig, cfg, tmp_path)
    assert all(s == "tracked" for s in res.state)
    err = res.phi_world - (path - path[0])
    assert np.abs(err[:, :3]).max() < 0.004
    assert np.degrees(np.abs(err[:, 3]).max()) < 0.5
    assert len(res.model_frames) >= 2          # the model was regenerated on the way
    for name in ("trajectory.csv", "trajectory.tum", "rig_trajectory.csv", "map2d.png", "map.ply",
                 "map_filtered.ply", "keyframes.csv", "colmap/images.txt", "run.json"):
        assert (tmp_path / name).is_file(), name
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["counts"]["frames"] == 45 and run["tracker"] == "rt3dp"
    # colmap/images/ holds every image images.txt names: the left frame undistorted to cameras.txt
    lines = [ln for ln in (tmp_path / "colmap" / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    names = [ln.split()[-1] for ln in lines[0::2]]
    assert len(names) == len(res.model_frames)
    assert sorted(names) == sorted(p.name for p in (tmp_path / "colmap" / "images").iterdir())
    import cv2
    fx, fy, cx, cy = (float(v) for v in (tmp_path / "colmap" / "cameras.txt").read_text().splitlines()[-1].split()[4:8])
    left = rig.left
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    dist = np.array([getattr(left, k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])   # the paper rig: pinhole
    frame = int(names[-1][6:12])
    expected = cv2.undistort(pairs[frame][0], K, dist, None, K)
    mine = cv2.imread(str(tmp_path / "colmap" / "images" / names[-1]))
    inside = cv2.erode(((expected.sum(axis=2) > 0) & (mine.sum(axis=2) > 0)).astype(np.uint8), np.ones((5, 5))) > 0
    diff = np.abs(expected.astype(float) - mine.astype(float))[inside]
    assert inside.mean() > 0.7 and np.median(diff) <= 2.0, (inside.mean(), np.median(diff))
    from vbm.io.trajectory import read_trajectory
    traj = read_trajectory(tmp_path / "trajectory.tum")
    assert np.allclose(traj.poses(), res.T_wc, atol=1e-9)
    # same input, same seed: the same trajectory, bit for bit
    res2 = track_stereo([p[0] for p in pairs], [p[1] for p in pairs], rig, cfg, tmp_path / "again")
    assert (tmp_path / "trajectory.csv").read_bytes() == (tmp_path / "again" / "trajectory.csv").read_bytes()
    assert np.array_equal(res.T_wc, res2.T_wc)


def test_bad_config_raises_config_error(scene, cfg):
    rig, _, _ = scene
    bad = json.loads(json.dumps(cfg))
    bad["ga"]["population"] = 2
    with pytest.raises(ConfigError):
        track_stereo([np.zeros((480, 640, 3), np.uint8)], [np.zeros((480, 640, 3), np.uint8)], rig, bad, "/nonexistent")
    bad = json.loads(json.dumps(cfg))
    del bad["fitness"]
    with pytest.raises(ConfigError):
        track_stereo([], [], rig, bad, "/nonexistent")


def test_tracker_survives_blank_frames(scene, cfg, tmp_path):
    # a few black frames (a camera dropout) mid-run: 'lost' with no pose, then tracking resumes
    rig, T_HL, sc = scene
    path = _path(30, 0.0015)
    rng = np.random.default_rng(6)
    pairs = [sc.render_pair(rig, T_HL, syn.rig_pose(*p), 1.5, rng) for p in path]
    for k in (12, 13, 14):
        pairs[k] = (np.zeros_like(pairs[k][0]), np.zeros_like(pairs[k][1]))
    res = track_stereo([p[0] for p in pairs], [p[1] for p in pairs], rig, cfg, tmp_path)
    assert [res.state[k] for k in (12, 13, 14)] == ["lost"] * 3
    assert np.all(np.isnan(res.T_wc[12:15]))
    assert all(s == "tracked" for s in res.state[15:])
    err = res.phi_world[15:] - (path[15:] - path[0])
    assert np.abs(err[:, :3]).max() < 0.004
    table = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert table[13 + 1].split(",")[2] == ""     # frame 13: empty pose fields, never a made-up pose


@pytest.mark.slow
def test_seafloor_scenario_within_the_papers_table(tmp_path):
    """The first 75 frames (1 s still, then moving +x) of `vbm simulate seafloor`, errors vs Table 1 (A)."""
    from vbm.io.camera_file import load_rig
    from vbm.io.trajectory import read_trajectory
    from vbm.simulate import generate_dataset

    data = generate_dataset("seafloor", tmp_path / "data", seed=0, frames=75)
    rig = load_rig(data / "rig_true.yaml")
    res = track_stereo(data / "video.mp4", data / "right.mp4", rig, load_yaml(configs_dir() / "rt3dp.yaml"),
                       tmp_path / "run")
    T_LH = hand_frame(rig)
    T_wh = read_trajectory(data / "ground_truth.csv").poses() @ T_LH
    T = np.linalg.inv(T_wh[0]) @ T_wh
    truth = np.column_stack([T[:, :3, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])])
    err = np.abs(res.phi_world - truth[:len(res.phi_world)])
    mean = err.mean(axis=0) * [1e3, 1e3, 1e3, np.degrees(1)]
    assert np.all(mean <= [15.5, 10.6, 20.7, 2.9]), mean
    # a video input is read a second time for colmap/images/: one image per model update
    assert len(list((tmp_path / "run" / "colmap" / "images").glob("frame_*.png"))) == len(res.model_frames) > 0


def test_interrupted_rerun_keeps_the_complete_run_and_a_second_interrupt_still_saves(scene, cfg, tmp_path,
                                                                                     monkeypatch):
    """Ctrl-C on a re-run: the earlier complete run stays as it was (every file, RT-3DP's own too)
    and the partial run goes to interrupted/; a second Ctrl-C during that save waits for run.json."""
    from second_interrupt import interrupt_again_while_saving

    rig, T_HL, sc = scene
    rng = np.random.default_rng(5)
    pairs = [sc.render_pair(rig, T_HL, syn.rig_pose(*p), 1.5, rng) for p in _path(8, 0.002)]
    run = tmp_path / "run"
    track_stereo([p[0] for p in pairs], [p[1] for p in pairs], rig, cfg, run)
    complete = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert Path("rig_trajectory.csv") in complete and Path("map2d.png") in complete

    def ctrl_c(frame, state, n):
        if frame == 3:
            raise KeyboardInterrupt   # the first Ctrl-C

    interrupt_again_while_saving(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        track_stereo([p[0] for p in pairs], [p[1] for p in pairs], rig, cfg, run, progress=ctrl_c)
    after = {p.relative_to(run): p.read_bytes() for p in run.rglob("*")
             if p.is_file() and p.parts[len(run.parts)] != "interrupted"}
    assert after == complete
    partial = json.loads((run / "interrupted" / "run.json").read_text())
    assert partial["interrupted"] is True and partial["counts"]["frames"] == 4
    assert (run / "interrupted" / "rig_trajectory.csv").read_text().count("\n") == 5
    assert not (run / "interrupted" / "colmap" / "images").exists()   # not re-read after a Ctrl-C
