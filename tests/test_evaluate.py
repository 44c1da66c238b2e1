"""vbm evaluate: Sim(3) recovery (property tests), degenerate inputs, association reports and hints,
report files, map accuracy, and the CLI's one-line errors."""
from __future__ import annotations

import io
import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings, strategies as st

from vbm.errors import ConfigError, DataError
from vbm.evaluate import evaluate
from vbm.io.numeric_csv import write_numeric_csv
from vbm.evaluate.alignment import fit_alignment, select_fit_pairs, viewing_distance
from vbm.evaluate.association import associate, match_timestamps
from vbm.evaluate import metrics as M
from vbm.geometry.lie import so3_exp, so3_log
from vbm.geometry.quaternion import matrix_to_quat
from vbm.io.trajectory import Trajectory, write_tum


def _random_path(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    p = np.cumsum(rng.normal(size=(n, 3)) * 0.05, axis=0)
    R = so3_exp(np.cumsum(rng.normal(size=(n, 3)) * 0.02, axis=0))
    return p, R


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), log_scale=st.floats(-3.0, 3.0), n=st.integers(3, 300))
def test_random_sim3_is_recovered(seed, log_scale, n):
    rng = np.random.default_rng(seed)
    p, R = _random_path(rng, n)
    if np.linalg.svd(p - p.mean(0), compute_uv=False)[1] < 1e-3:
        return  # (nearly) collinear draw: covered by the degenerate test
    Rs = so3_exp(rng.normal(size=3) * 2.0)
    s = float(np.exp(log_scale))
    t = rng.normal(size=3) * 10.0
    gt_p = s * p @ Rs.T + t
    gt_R = np.einsum("ij,njk->nik", Rs, R)
    al = fit_alignment(p, gt_p, "sim3")
    np.testing.assert_allclose(al.R, Rs, atol=1e-9)
    assert abs(al.scale - s) <= 1e-9 * max(1.0, s)
    np.testing.assert_allclose(al.t, t, atol=1e-9 * max(1.0, s) * 10)
    res = M.ape(gt_p, gt_R, al.apply_points(p), al.apply_rotations(R))
    assert res.radius.max() < 1e-9 * max(1.0, s) * 10
    assert res.rotation_deg.max() < 1e-9


def test_rigid_alignment_recovers_se3_and_scale_only_recovers_scale():
    rng = np.random.default_rng(1)
    p, _ = _random_path(rng, 100)
    Rs = so3_exp(np.array([0.3, -1.0, 2.0]))
    al = fit_alignment(p, p @ Rs.T + [1, 2, 3], "se3")
    assert al.scale == 1.0
    np.testing.assert_allclose(al.R, Rs, atol=1e-12)
    al = fit_alignment(p, 2.5 * p, "scale")
    np.testing.assert_allclose(al.R, np.eye(3))
    assert abs(al.scale - 2.5) < 1e-12
    al = fit_alignment(p, p + 1.0, "none")
    assert al.scale == 1.0 and np.all(al.t == 0)


@pytest.mark.parametrize("method", ["sim3", "se3", "scale"])
def test_degenerate_inputs_raise_data_error(method):
    same = np.tile([1.0, 2.0, 3.0], (50, 1))
    line = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 0.5])
    ok = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(DataError, match="degenerate"):
        fit_alignment(same, ok, method)
    with pytest.raises(DataError, match="degenerate"):
        fit_alignment(line, line * 2, method)
    with pytest.raises(DataError, match="at least 3"):
        fit_alignment(ok[:2], ok[:2], method)
    with pytest.raises(DataError, match="degenerate"):  # ground truth all equal
        fit_alignment(ok, same, method)


def test_alignment_selection():
    t = np.arange(100) * 0.1
    idx, what = select_fit_pairs(100, t, frames=10)
    assert list(idx) == list(range(10)) and "first 10" in what
    idx, _ = select_fit_pairs(100, t, time_window=(1.0, 2.0))
    assert t[idx].min() >= 1.0 and t[idx].max() <= 2.0 and len(idx) == 11
    with pytest.raises(DataError, match="window"):
        select_fit_pairs(100, t, time_window=(50.0, 60.0))
    with pytest.raises(ConfigError):
        select_fit_pairs(100, t, time_window=(2.0, 1.0))
    with pytest.raises(ConfigError):
        select_fit_pairs(100, t, frames=5, time_window=(0.0, 1.0))


def test_fit_on_first_poses_is_applied_to_all():
    """Fitted on the first 20 poses of a path that drifts later: the late error stays visible."""
    rng = np.random.default_rng(3)
    p, R = _random_path(rng, 200)
    est = p.copy()
    est[100:] += np.linspace(0, 0.5, 100)[:, None] * [1, 0, 0]  # drift after pose 100
    al = fit_alignment(est, p, "sim3", np.arange(20))
    res = M.ape(p, R, al.apply_points(est), al.apply_rotations(R))
    assert res.radius[:100].max() < 1e-9
    assert res.radius[-1] == pytest.approx(0.5, abs=1e-9)


def test_statistics_are_evos():
    e = np.array([1.0, -2.0, 3.0, 4.0])
    s = M.statistics(e)
    assert s == {"max": 4.0, "min": -2.0, "mean": 1.5, "rmse": np.sqrt(30 / 4), "std": float(np.std(e)),
                 "median": 2.0, "n": 4}


def test_rpe_path_windows_pick_nearest_length():
    # a straight line at 1 m per pose: a 10 m window pairs i with i + 10
    n = 50
    p = np.column_stack([np.arange(n, dtype=float), np.sin(np.arange(n)) * 0.0, np.zeros(n)])
    R = np.tile(np.eye(3), (n, 1, 1))
    r = M.rpe_path(p, R, p * 1.01, R, 10.0, 0.1)
    assert np.all(r.j - r.i == 10) and len(r.i) == n - 10
    np.testing.assert_allclose(r.trans_pct, 1.0, atol=1e-9)  # 1 % scale drift
    np.testing.assert_allclose(r.scale_pct, 1.0, atol=1e-9)
    np.testing.assert_allclose(r.rot_deg_per_m, 0.0, atol=1e-12)
    # rpg's brute-force definition on an irregular path
    rng = np.random.default_rng(5)
    q = np.cumsum(np.abs(rng.normal(size=(300, 3))) * 0.1, axis=0)
    q[50:60] = q[50]  # standing still: ties go to the earliest pose
    acc = M.path_lengths(q)
    i, j = M.pairs_at_path_length(acc, 3.0, 0.3)
    brute = {}
    for a in range(len(acc)):
        best, err = -1, 0.3
        for b in range(a, len(acc)):
            if abs(acc[b] - (acc[a] + 3.0)) < err:
                best, err = b, abs(acc[b] - (acc[a] + 3.0))
        if best >= 0:
            brute[a] = best
    assert dict(zip(i.tolist(), j.tolist())) == brute
    # thinned windows (max_pairs) are a subset of the full set, spread over the path
    R = np.tile(np.eye(3), (len(q), 1, 1))
    thin = M.rpe_path(q, R, q, R, 3.0, 0.1, max_pairs=20, accum=acc)
    assert 15 <= len(thin.i) <= 20 and all(brute[a] == b for a, b in zip(thin.i.tolist(), thin.j.tolist()))
    assert thin.i.max() > 0.8 * max(brute)


def test_rpe_too_few_poses():
    p = np.zeros((3, 3))
    R = np.tile(np.eye(3), (3, 1, 1))
    with pytest.raises(DataError):
        M.rpe_frames(p, R, p, R, 5)


def test_association_reasons_and_offset():
    gt = np.arange(0.0, 10.0, 0.1)
    est = np.concatenate([[-5.0], np.arange(2.0, 4.0, 0.1) + 0.003, [4.55], [20.0]])
    a = associate(est, gt, 0.01)
    assert a.n_matched == 20
    assert a.unmatched["before the other trajectory starts"] == 1
    assert a.unmatched["after the other trajectory ends"] == 1
    assert a.unmatched["in a gap (nearest pose further than t_max_diff)"] == 1
    assert "matched 20 of 23" in a.describe()
    b = associate(gt[20:40] + 100.0, gt, 0.01, t_offset=-100.0)
    np.testing.assert_array_equal(b.gt_idx, np.arange(20, 40))
    # unsorted stamps give the same pairs
    perm = np.random.default_rng(0).permutation(len(gt))
    i1, i2, _ = match_timestamps(est, gt[perm], 0.01)
    np.testing.assert_allclose(gt[perm][i2], gt[a.gt_idx])


@pytest.mark.parametrize("est_stamps,gt_stamps,expect", [
    (np.arange(100) * 0.033 * 1e9 + 1.3e18, np.arange(300) * 0.01 + 1.3e9, "nanoseconds"),
    (np.arange(100) * 33.0 + 5.0, np.arange(300) * 0.01, "milliseconds"),
    (np.arange(100) * 0.033 + 500.0, np.arange(300) * 0.01, "--t-offset -500"),
    (np.arange(100) * 1.0 + 0.5, np.arange(100) * 1.0, "--t-max-diff"),
])
def test_no_match_gives_a_hint(est_stamps, gt_stamps, expect):
    with pytest.raises(DataError) as err:
        associate(est_stamps, gt_stamps, 0.02)
    assert "no matching timestamps" in str(err.value) and expect in str(err.value)


def _write_pair(tmp_path, n=400, scale=0.5, seed=0, noise=0.0):
    rng = np.random.default_rng(seed)
    p, R = _random_path(rng, n)
    t = np.arange(n) / 30.0
    gt = Trajectory(t, p, matrix_to_quat(R))
    Rs = so3_exp(np.array([0.1, 0.2, -0.3]))
    # estimate = inverse similarity of the truth (plus optional noise)
    est_p = ((p - [1.0, 2.0, 3.0]) @ Rs) / scale + rng.normal(size=p.shape) * noise
    est = Trajectory(t + 0.001, est_p, matrix_to_quat(np.einsum("ji,njk->nik", Rs, R)))
    write_tum(tmp_path / "gt.tum", gt)
    run = tmp_path / "run"
    run.mkdir()
    write_tum(run / "trajectory.tum", est)
    return run, tmp_path / "gt.tum", Rs


def test_evaluate_writes_the_report(tmp_path):
    run, gt, Rs = _write_pair(tmp_path, noise=0.002)
    res = evaluate(run, gt, tmp_path / "report")
    rep = tmp_path / "report"
    for f in ("summary.csv", "errors.csv", "rpe.csv", "alignment.json", "report.md", "trajectory_top.png",
              "trajectory_3d.png", "error_over_time.png", "error_histogram.png"):
        assert (rep / f).is_file(), f
    s = pd.read_csv(rep / "summary.csv", index_col=0)
    assert list(s.index) == ["x", "y", "z", "radius", "rotation_deg"]
    assert list(s.columns) == ["max", "min", "mean", "rmse", "std", "median", "n"]
    assert s.loc["radius", "n"] == 400
    # noise 2 mm per axis in the estimate, scaled by 0.5 into the truth: radius RMSE about sqrt(3) mm
    assert 0.0013 < s.loc["radius", "rmse"] < 0.0022
    al = json.loads((rep / "alignment.json").read_text())
    assert al["scale"] == pytest.approx(0.5, rel=1e-3) and al["poses_used"] == 400
    np.testing.assert_allclose(np.array(al["R"]), Rs, atol=1e-3)
    e = pd.read_csv(rep / "errors.csv")
    assert len(e) == 400
    np.testing.assert_allclose(e["radius"], res.ape.radius, atol=1e-9)
    assert "| radius (mm) |" in (rep / "report.md").read_text()


def test_evaluate_no_match_keeps_existing_report(tmp_path):
    run, gt, _ = _write_pair(tmp_path)
    evaluate(run, gt, tmp_path / "report", plots=False)
    before = (tmp_path / "report" / "summary.csv").read_bytes()
    with pytest.raises(DataError, match="--t-offset"):
        evaluate(run, gt, tmp_path / "report", t_offset=1000.0, plots=False)
    assert (tmp_path / "report" / "summary.csv").read_bytes() == before


def test_map_accuracy_against_a_plane(tmp_path):
    """Map points 5 mm above a z = 0 plane mesh, in the estimate's frame: distance 5 mm after alignment."""
    import open3d as o3d

    from vbm.io.ply import write_point_cloud

    run, gt, Rs = _write_pair(tmp_path, scale=0.5)
    mesh = o3d.geometry.TriangleMesh.create_box(20.0, 20.0, 1e-6)
    mesh.translate([-10.0, -10.0, -1e-6])  # top face at z = 0
    o3d.io.write_triangle_mesh(str(tmp_path / "scene.ply"), mesh)
    rng = np.random.default_rng(2)
    world = np.column_stack([rng.uniform(-5, 5, 1000), rng.uniform(-5, 5, 1000), np.full(1000, 0.005)])
    world[:100, 2] = 0.05  # 10 % outliers 5 cm off
    est_pts = ((world - [1.0, 2.0, 3.0]) @ Rs) / 0.5
    write_point_cloud(run / "map.ply", est_pts)
    write_point_cloud(run / "map_filtered.ply", est_pts[100:])
    res = evaluate(run, gt, tmp_path / "report", reference_surface=tmp_path / "scene.ply")
    assert [m.name for m in res.maps] == ["map.ply", "map_filtered.ply"]
    full, filt = (m.summary() for m in res.maps)
    assert filt["mean"] == pytest.approx(0.005, abs=1e-5) and filt["within"] == 1.0
    assert full["within"] == pytest.approx(0.9) and full["max"] == pytest.approx(0.05, abs=1e-5)
    assert (tmp_path / "report" / "map_error.png").is_file()
    assert (tmp_path / "report" / "map_accuracy.csv").is_file()


def test_fast_csv_round_trip():
    rng = np.random.default_rng(0)
    cols = [rng.normal(size=1000) * 10.0 ** rng.integers(-6, 6, 1000), np.arange(1000.0),
            np.where(rng.random(1000) < 0.1, np.nan, rng.normal(size=1000)), 1.4e9 + rng.random(1000)]
    buf = io.BytesIO()
    write_numeric_csv(buf, ["a", "b", "c", "d"], cols, [9, 0, 9, 9])
    buf.seek(0)
    df = pd.read_csv(buf)
    for k, c in zip("abcd", cols):
        np.testing.assert_allclose(df[k], c, rtol=0, atol=5.1e-10, equal_nan=True)


def test_cli_prints_summary_and_fails_in_one_line(tmp_path, capsys):
    from cli.main import main

    run, gt, _ = _write_pair(tmp_path)
    rc = main(["-q", "evaluate", str(run), "--ground-truth", str(gt), "-o", str(tmp_path / "rep"),
               "--align-frames", "150", "--no-plots"])
    out = capsys.readouterr()
    assert rc == 0
    assert "matched 400 of 400" in out.out and "radius (mm)" in out.out and "rotation (deg)" in out.out
    assert "first 150 matched poses" in out.out
    rc = main(["-q", "evaluate", str(run), "--ground-truth", str(gt), "-o", str(tmp_path / "rep_t"),
               "--align-time", "1:5", "--align", "se3", "--no-plots"])
    out = capsys.readouterr()
    assert rc == 0 and "alignment se3 on 120 matched poses in 1..5 s" in out.out
    rc = main(["-q", "evaluate", str(run), "--ground-truth", str(gt), "-o", str(tmp_path / "rep_t"),
               "--align-time", "5-1"])
    assert rc == 2 and "T0:T1" in capsys.readouterr().err
    rc = main(["-q", "evaluate", str(run), "--ground-truth", str(gt), "-o", str(tmp_path / "rep2"),
               "--t-offset", "3600"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no matching timestamps" in err[0] and "--t-offset -0.001" in err[0]


def test_kitti_ground_truth_pairs_by_frame(tmp_path):
    """KITTI has no times: an estimate at 30 fps must pair frame k with KITTI row k, not second k."""
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv

    rng = np.random.default_rng(4)
    p, R = _random_path(rng, 120)
    T = np.tile(np.eye(4), (120, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, p
    np.savetxt(tmp_path / "gt.txt", T[:, :3, :].reshape(120, 12))
    keep = np.arange(10, 120, 2)  # the estimate has poses for every other frame from 10 on
    Te = np.full((120, 4, 4), np.nan)
    Te[keep] = T[keep]
    write_trajectory_csv(tmp_path / "trajectory.csv",
                         trajectory_table(np.arange(120), np.arange(120) / 30.0, Te, ["tracked"] * 120))
    res = evaluate(tmp_path / "trajectory.csv", tmp_path / "gt.txt", None, align="none")
    assert res.association.n_matched == len(keep) and res.association.by_frame
    assert res.summary()["radius"]["max"] < 1e-6
    np.savetxt(tmp_path / "gt_short.txt", T[:50, :3, :].reshape(50, 12))
    write_tum(tmp_path / "est.tum", Trajectory(np.arange(120) / 30.0, p, matrix_to_quat(R)))
    with pytest.raises(DataError, match="--gt-times"):
        evaluate(tmp_path / "est.tum", tmp_path / "gt_short.txt", None)


@pytest.mark.parametrize("kind", ["equal", "collinear", "two"])
def test_degenerate_estimate_end_to_end(tmp_path, kind, capsys):
    from cli.main import main

    n = 2 if kind == "two" else 50
    t = np.arange(n) / 30.0
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    gt_p = np.random.default_rng(0).normal(size=(n, 3))
    est_p = {"equal": np.zeros((n, 3)), "collinear": np.outer(t, [1.0, 0.5, 0.0]), "two": gt_p}[kind]
    write_tum(tmp_path / "gt.tum", Trajectory(t, gt_p, q))
    write_tum(tmp_path / "est.tum", Trajectory(t, est_p, q))
    with pytest.raises(DataError, match="degenerate|at least 3"):
        evaluate(tmp_path / "est.tum", tmp_path / "gt.tum", tmp_path / "rep")
    assert not (tmp_path / "rep" / "summary.csv").exists()  # no half report, no wrong number
    rc = main(["-q", "evaluate", str(tmp_path / "est.tum"), "-g", str(tmp_path / "gt.tum"), "-o", str(tmp_path / "rep")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "alignment" in err[0]


def _survey_line(rng: np.random.Generator, n: int = 300, altitude: float = 1.5):
    """Down-looking cameras along a straight line (x), altitude varying by ±0.3 m: the roll about
    the line is fixed by the positions only through the altitude changes."""
    x = np.linspace(0.0, 10.0, n)
    p = np.column_stack([x, np.zeros(n), altitude + 0.3 * np.sin(x)])
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])   # camera z axis points at the seabed
    R = np.einsum("nij,jk->nik", so3_exp(rng.normal(size=(n, 3)) * 0.002), down)
    return p, R


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sim3_view_keeps_the_roll_that_positions_alone_lose(seed):
    """A lateral position error that follows the altitude (y off by 1 % of the altitude change: a
    camera rolled by θ and one shifted by θ·h look alike from altitude h, and tracking trades one
    for the other) tilts a positions-only Sim(3) about the line by ~0.6°; fitted with the points the
    cameras view, the tilt follows the (accurate) orientations."""
    rng = np.random.default_rng(seed)
    p, R = _survey_line(rng)
    Rs = so3_exp(np.array([0.1, -0.4, 1.2]))
    s, t = 0.7, np.array([3.0, -2.0, 0.5])
    # estimate = the truth in another similarity frame, lateral (y) noise on its positions only
    lateral = 0.01 * (p[:, 2] - p[:, 2].mean()) + rng.normal(size=len(p)) * 0.002
    noisy = p + np.column_stack([np.zeros(len(p)), lateral, np.zeros(len(p))])
    est_p = ((noisy - t) @ Rs) / s
    est_R = np.einsum("ji,njk->nik", Rs, R)
    pts = np.column_stack([rng.uniform(-1, 11, 4000), rng.uniform(-1, 1, 4000), np.zeros(4000)])
    L = viewing_distance(est_p, est_R[:, :, 2], ((pts - t) @ Rs) / s)
    assert L * s == pytest.approx(np.median(p[:, 2]), rel=0.01)   # the median altitude, in the estimate's units
    tilt = {}
    for method in ("sim3", "sim3_view"):
        al = fit_alignment(est_p, p, method, est_axes=est_R[:, :, 2], gt_axes=R[:, :, 2], view_distance=L)
        tilt[method] = np.degrees(np.linalg.norm(so3_log(al.R @ Rs.T)))
        assert al.scale == pytest.approx(s, rel=5e-3)
    assert tilt["sim3"] > 0.4 and tilt["sim3_view"] < 0.3 * tilt["sim3"]
    with pytest.raises(DataError, match="viewing distance"):
        fit_alignment(est_p, p, "sim3_view")


def test_evaluate_sim3_view_reads_the_viewing_distance_from_the_runs_map(tmp_path):
    from vbm.errors import InputError
    from vbm.io.ply import write_point_cloud

    run, gt, Rs = _write_pair(tmp_path, scale=0.5)
    with pytest.raises(InputError, match="map.ply"):
        evaluate(run, gt, None, align="sim3_view", plots=False)
    est = evaluate(run, gt, None, plots=False)   # exact similarity: both fits give it
    rng = np.random.default_rng(3)
    write_point_cloud(run / "map.ply", rng.normal(size=(5000, 3)) * 3.0)
    res = evaluate(run, gt, None, align="sim3_view", plots=False)
    assert res.alignment.method == "sim3_view" and "view" in res.alignment.selection
    np.testing.assert_allclose(res.alignment.matrix(), est.alignment.matrix(), atol=1e-9)


def test_aligned_trajectory_keeps_unix_times_and_lands_on_the_truth(tmp_path):
    """trajectory_aligned.tum / .csv: every estimated pose in the truth's frame, sub-second times kept.

    pandas' ``float_format="%.9g"`` printed a Unix timestamp as 1.6e+09; a noiseless estimate
    aligned by the fitted Sim(3) must land on the ground truth."""
    from vbm.io.trajectory import read_trajectory_csv, read_tum

    run, gt_file, _ = _write_pair(tmp_path)
    t0 = 1.6e9 + 0.123456  # the same pair at Unix times
    for f in (gt_file, run / "trajectory.tum"):
        tr = read_tum(f)
        write_tum(f, Trajectory(tr.timestamps + t0, tr.positions, tr.quaternions))
    evaluate(run, gt_file, tmp_path / "rep", plots=False)
    gt, est = read_tum(gt_file), read_tum(run / "trajectory.tum")
    for aligned in (read_tum(tmp_path / "rep" / "trajectory_aligned.tum"),
                    read_trajectory_csv(tmp_path / "rep" / "trajectory_aligned.csv")):
        np.testing.assert_allclose(aligned.timestamps, est.timestamps, rtol=0, atol=1e-6)
        np.testing.assert_allclose(aligned.positions, gt.positions, rtol=0, atol=1e-6)
        dots = np.abs(np.sum(aligned.quaternions * gt.quaternions, axis=1))
        assert np.all(dots > 1 - 1e-9)


def test_ortho_registration_measures_a_shift_and_counts_a_featureless_tile_as_unmatched(tmp_path):
    """A mosaic shifted by (1.5, -0.75) px is measured tile by tile. One tile is featureless
    (its mean plus sensor noise: a smeared spot of the mosaic): its phase-correlation peak is
    noise (15.5 px for this seed with the old threshold of 0.05) and is counted as unmatched, not averaged."""
    import cv2

    from vbm.evaluate.ortho import register_orthophoto
    from vbm.io.raster import RasterGrid, write_geotiff

    rng = np.random.default_rng(4)
    H, W = 256, 320
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (H + 16, W + 16)).astype(np.float32), (0, 0), 1.5)
    ref = np.repeat(np.clip(tex[8:-8, 8:-8], 0, 255).astype(np.uint8)[:, :, None], 3, 2)
    M = np.float32([[1, 0, 1.5], [0, 1, -0.75]])                          # est(x) = ref(x - d)
    est = cv2.warpAffine(tex, M, (W + 16, H + 16), flags=cv2.INTER_CUBIC)[8:-8, 8:-8]
    est[96:160, 128:192] = est[96:160, 128:192].mean() + rng.normal(0, 3, (64, 64))
    est = np.clip(est, 0, 255).astype(np.uint8)
    rgba = np.dstack([np.repeat(est[:, :, None], 3, 2), np.full((H, W), 255, np.uint8)])
    grid = RasterGrid(0.0, 0.0, 0.001, W, H)
    summary = register_orthophoto(write_geotiff(tmp_path / "est.tif", rgba, grid, "est"),
                                  write_geotiff(tmp_path / "ref.tif", ref, grid, "ref")).summary()
    assert summary["unmatched_tiles"] == 1 and summary["tiles"] == 62, summary
    # OpenCV's sub-pixel peak is biased by up to ~0.2 px here (-0.58 for -0.75)
    assert summary["median_dx_px"] == pytest.approx(1.5, abs=0.25)
    assert summary["median_dy_px"] == pytest.approx(-0.75, abs=0.25)
    assert summary["rms_px"] < 1.1 * np.hypot(1.5, 0.75), summary     # with the noise tile averaged: 2.37
