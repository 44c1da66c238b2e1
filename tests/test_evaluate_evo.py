"""vbm evaluate against evo as the oracle, on evo's own test trajectories, to 1e-9.

Both tools read the same files (vbm with ``vbm.io.trajectory.read_trajectory``, evo with its
``file_interface``); association, alignment, APE (translation and angle, with ``-a`` = SE(3)
and ``-as`` = Sim(3)) and RPE (translation and angle, frame deltas) must agree.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest

from evo_data import require_evo_data

evo_metrics = pytest.importorskip("evo.core.metrics")
from evo.core import sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402

from vbm.evaluate import evaluate  # noqa: E402
from vbm.evaluate.alignment import fit_alignment  # noqa: E402
from vbm.evaluate.association import associate  # noqa: E402
from vbm.evaluate import metrics as M  # noqa: E402
from vbm.geometry.quaternion import quat_to_matrix  # noqa: E402
from vbm.io.trajectory import read_trajectory  # noqa: E402

TOL = 1e-9
PR = evo_metrics.PoseRelation

# (ground truth, estimate, how evo reads them)
PAIRS = [
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "tum"),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "tum"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "tum"),
    ("V102_groundtruth.csv", "V102.txt", "euroc"),
    ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "kitti"),
    ("KITTI_00_gt.txt", "KITTI_00_SPTAM.txt", "kitti"),
]


def _evo_read(path, kind):
    if kind == "tum":
        return file_interface.read_tum_trajectory_file(path)
    if kind == "euroc":
        return file_interface.read_euroc_csv_trajectory(path)
    return file_interface.read_kitti_poses_file(path)


def _load(gt_name, est_name, kind):
    d = require_evo_data()
    gt_e = _evo_read(d / gt_name, kind)
    est_e = file_interface.read_tum_trajectory_file(d / est_name) if kind == "euroc" else _evo_read(d / est_name, kind)
    gt_v, est_v = read_trajectory(d / gt_name), read_trajectory(d / est_name)
    if kind == "kitti":
        # KITTI files store 9-digit rotation matrices that are orthonormal only to ~1e-7, which
        # evo keeps raw and vbm's reader re-orthonormalises through a quaternion. To compare
        # the metrics (not the parsers) to 1e-9, evo gets the poses vbm read.
        from evo.core.trajectory import PosePath3D
        gt_e = PosePath3D(poses_se3=list(gt_v.poses()))
        est_e = PosePath3D(poses_se3=list(est_v.poses()))
        gt_raw = _evo_read(d / gt_name, kind)
        # positions are parsed identically
        assert np.array_equal(gt_raw.positions_xyz, gt_v.positions)
    return gt_e, est_e, gt_v, est_v


def _vbm_matched(gt_v, est_v, kind, t_max_diff):
    if kind == "kitti":  # evo compares KITTI poses index by index; vbm's KITTI stamps are the indices
        a = associate(est_v.timestamps, gt_v.timestamps, t_max_diff)
        assert a.n_matched == len(gt_v) == len(est_v)
    else:
        a = associate(est_v.timestamps, gt_v.timestamps, t_max_diff)
    return a


@pytest.mark.parametrize("gt_name,est_name,kind", PAIRS, ids=[p[1] for p in PAIRS])
def test_ape_and_rpe_match_evo(gt_name, est_name, kind):
    gt_e, est_e, gt_v, est_v = _load(gt_name, est_name, kind)
    max_diff = 0.01
    if kind == "kitti":
        ref, est = gt_e, est_e
    else:
        ref, est = sync.associate_trajectories(gt_e, est_e, max_diff=max_diff)
    a = _vbm_matched(gt_v, est_v, kind, max_diff)
    assert a.n_matched == ref.num_poses
    if kind != "kitti":
        np.testing.assert_array_equal(gt_v.timestamps[a.gt_idx], ref.timestamps)
        np.testing.assert_allclose(est_v.timestamps[a.est_idx], est.timestamps, rtol=0, atol=1e-6)
    gp, ep = gt_v.positions[a.gt_idx], est_v.positions[a.est_idx]
    gR, eR = quat_to_matrix(gt_v.quaternions[a.gt_idx]), quat_to_matrix(est_v.quaternions[a.est_idx])
    for method, scale in (("se3", False), ("sim3", True)):
        est_al = copy.deepcopy(est)
        r_a, t_a, s = est_al.align(ref, correct_scale=scale)
        al = fit_alignment(ep, gp, method)
        np.testing.assert_allclose(al.R, r_a, atol=TOL)
        np.testing.assert_allclose(al.t, t_a, atol=TOL)
        assert abs(al.scale - s) < TOL
        pa, Ra = al.apply_points(ep), al.apply_rotations(eR)
        res = M.ape(gp, gR, pa, Ra)
        for rel, mine in ((PR.translation_part, res.radius), (PR.rotation_angle_deg, res.rotation_deg)):
            m = evo_metrics.APE(rel)
            m.process_data((ref, est_al))
            np.testing.assert_allclose(mine, m.error, rtol=0, atol=TOL)
            stats = m.get_all_statistics()
            ours = M.statistics(mine)
            for k in ("max", "min", "mean", "rmse", "std", "median"):
                assert abs(ours[k] - stats[k]) < TOL, (rel, k)
        np.testing.assert_allclose(res.signed, est_al.positions_xyz - ref.positions_xyz, rtol=0, atol=TOL)
        for delta, all_pairs in ((1, False), (10, False), (5, True)):
            r = M.rpe_frames(gp, gR, pa, Ra, delta, all_pairs)
            for rel, mine in ((PR.translation_part, r.trans_m), (PR.rotation_angle_deg, r.rot_deg)):
                m = evo_metrics.RPE(rel, delta, evo_metrics.Unit.frames, all_pairs=all_pairs)
                m.process_data((ref, est_al))
                assert len(mine) == len(m.error)
                np.testing.assert_allclose(mine, m.error, rtol=0, atol=TOL)


def test_evaluate_entry_point_matches_evo_ape_sim3(tmp_path):
    """The whole `evaluate()` path (files in, summary.csv out) gives evo's -as numbers."""
    d = require_evo_data()
    gt_e, est_e, _, _ = _load("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "tum")
    ref, est = sync.associate_trajectories(gt_e, est_e, max_diff=0.02)
    est.align(ref, correct_scale=True)
    m = evo_metrics.APE(PR.translation_part)
    m.process_data((ref, est))
    res = evaluate(d / "fr2_desk_ORB.txt", d / "fr2_desk_groundtruth.txt", tmp_path / "rep",
                   t_max_diff=0.02, align="sim3", plots=False)
    import pandas as pd
    summary = pd.read_csv(tmp_path / "rep" / "summary.csv", index_col=0)
    for k in ("max", "min", "mean", "rmse", "std", "median"):
        assert abs(summary.loc["radius", k] - m.get_statistic(getattr(evo_metrics.StatisticsType, k))) < TOL
    assert int(summary.loc["radius", "n"]) == ref.num_poses == res.association.n_matched


def test_alignment_on_first_n_matches_evo(tmp_path):
    """--align-frames N is evo's `--n_to_align N`."""
    gt_e, est_e, gt_v, est_v = _load("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "tum")
    ref, est = sync.associate_trajectories(gt_e, est_e, max_diff=0.01)
    r_a, t_a, s = est.align(ref, correct_scale=True, n=150)
    a = associate(est_v.timestamps, gt_v.timestamps, 0.01)
    al = fit_alignment(est_v.positions[a.est_idx], gt_v.positions[a.gt_idx], "sim3", np.arange(150))
    np.testing.assert_allclose(al.R, r_a, atol=TOL)
    np.testing.assert_allclose(al.t, t_a, atol=TOL)
    assert abs(al.scale - s) < TOL
    # evo's scale-only correction (-s)
    est2 = sync.associate_trajectories(gt_e, est_e, max_diff=0.01)[1]
    _, _, s2 = est2.align(ref, correct_only_scale=True)
    al2 = fit_alignment(est_v.positions[a.est_idx], gt_v.positions[a.gt_idx], "scale")
    np.testing.assert_allclose(al2.apply_points(est_v.positions[a.est_idx]), est2.positions_xyz, atol=TOL)
    assert abs(al2.scale - s2) < TOL


@pytest.mark.parametrize("est_name", ["KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"])
def test_kitti_translation_ape_matches_evo_on_raw_files(est_name):
    """On the raw KITTI files as evo itself reads them, the translation APE (-a, -as) agrees to 1e-9."""
    d = require_evo_data()
    ref = file_interface.read_kitti_poses_file(d / "KITTI_00_gt.txt")
    gt_v, est_v = read_trajectory(d / "KITTI_00_gt.txt"), read_trajectory(d / est_name)
    for method, scale in (("se3", False), ("sim3", True)):
        est = file_interface.read_kitti_poses_file(d / est_name)
        est.align(ref, correct_scale=scale)
        m = evo_metrics.APE(PR.translation_part)
        m.process_data((ref, est))
        al = fit_alignment(est_v.positions, gt_v.positions, method)
        res = M.ape(gt_v.positions, quat_to_matrix(gt_v.quaternions), al.apply_points(est_v.positions),
                    al.apply_rotations(quat_to_matrix(est_v.quaternions)))
        np.testing.assert_allclose(res.radius, m.error, rtol=0, atol=TOL)


def test_association_with_offset_matches_evo():
    """--t-offset is evo's t_offset (added to the estimate's stamps), with either trajectory shorter."""
    gt_e, est_e, gt_v, est_v = _load("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "tum")
    for offset, max_diff in ((0.35, 0.01), (-1.2, 0.02)):
        ref, est = sync.associate_trajectories(gt_e, est_e, max_diff=max_diff, offset_2=offset)
        a = associate(est_v.timestamps, gt_v.timestamps, max_diff, offset)
        np.testing.assert_array_equal(gt_v.timestamps[a.gt_idx], ref.timestamps)
        np.testing.assert_array_equal(est_v.timestamps[a.est_idx], est.timestamps)
        # the other way round: the estimate is the longer trajectory
        est2, ref2 = sync.associate_trajectories(est_e, gt_e, max_diff=max_diff, offset_2=-offset)
        b = associate(gt_v.timestamps, est_v.timestamps, max_diff, -offset)
        np.testing.assert_array_equal(est_v.timestamps[b.gt_idx], est2.timestamps)
