"""Trajectory files: vbm CSV, TUM (checked against evo's reader), EuRoC, KITTI, sniffing, errors."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from vbm.errors import InputError
from vbm.geometry.lie import se3_exp
from vbm.geometry.quaternion import matrix_to_quat, quat_to_matrix
from vbm.io.trajectory import (MARKERS_COLUMNS, TRAJECTORY_COLUMNS, Trajectory, markers_table,
                               read_euroc, read_kitti, read_trajectory, read_trajectory_csv,
                               read_trajectory_table, read_tum, sniff_trajectory_format, trajectory_table,
                               write_markers_csv, write_trajectory_csv, write_tum)

evo_fi = pytest.importorskip("evo.tools.file_interface")


def random_poses(rng, n, scale=3.0):
    xi = rng.normal(size=(n, 6))
    xi[:, :3] *= scale
    xi[:, 3:] *= 1.2
    return se3_exp(xi)


def random_traj(rng, n=50):
    t = np.cumsum(rng.uniform(0.01, 0.1, n)) + 1e9 * rng.random()  # absolute stamps, like TUM
    return Trajectory.from_poses(t, random_poses(rng, n), frames=np.arange(n))


# ---------------------------------------------------------------- Trajectory

def test_trajectory_poses_roundtrip_and_subset(rng):
    T = random_poses(rng, 20)
    tr = Trajectory.from_poses(np.arange(20) * 0.1, T, frames=np.arange(20) + 5)
    assert len(tr) == 20
    np.testing.assert_allclose(tr.poses(), T, atol=1e-12)
    assert np.all(tr.quaternions[:, 3] >= 0)
    sub = tr.subset(tr.timestamps > 1.0)
    assert len(sub) == 9 and sub.frames[0] == 16
    np.testing.assert_array_equal(sub.positions, tr.positions[11:])
    idx = tr.subset([3, 1])
    np.testing.assert_array_equal(idx.frames, [8, 6])
    assert len(tr.subset(slice(0, 4))) == 4


def test_trajectory_rejects_mismatched_lengths():
    with pytest.raises(ValueError):
        Trajectory(np.zeros(3), np.zeros((2, 3)), np.zeros((3, 4)))


# ---------------------------------------------------------------- trajectory.csv

def test_trajectory_csv_roundtrip_with_missing_poses(tmp_path, rng):
    n = 12
    T = random_poses(rng, n)
    T[[3, 4, 9]] = np.nan
    state = ["initializing"] * 2 + ["tracked"] + ["lost"] * 2 + ["tracked"] * 4 + ["lost"] + ["relocalized"] * 2
    inliers = rng.integers(20, 300, n).astype(float)
    inliers[[3, 4, 9]] = np.nan
    ts = np.arange(n) / 30.0
    segment = np.r_[np.zeros(7), np.full(5, 2)]
    table = trajectory_table(np.arange(n), ts, T, state, keyframe=np.arange(n) % 4 == 0, inliers=inliers,
                             segment=segment)
    assert list(table.columns) == TRAJECTORY_COLUMNS
    path = write_trajectory_csv(tmp_path / "trajectory.csv", table)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(TRAJECTORY_COLUMNS)
    assert len(lines) == n + 1
    # a frame without a pose has empty pose fields, never a made-up pose
    assert lines[4] == f"3,{float(ts[3])!r},,,,,,,,lost,0,,"
    assert lines[7].endswith(",0") and lines[8].endswith(",2")
    back = read_trajectory_table(path)
    assert len(back) == n
    assert back["inliers"].dtype == "Int64" and back["inliers"].isna().sum() == 3
    np.testing.assert_array_equal(back["timestamp"].to_numpy(), ts)  # bit-exact floats
    assert list(back["state"]) == state
    traj = read_trajectory_csv(path)
    keep = ~np.isnan(T[:, 0, 0])
    assert len(traj) == keep.sum()
    np.testing.assert_array_equal(traj.frames, np.flatnonzero(keep))
    np.testing.assert_array_equal(traj.positions, T[keep, :3, 3])
    np.testing.assert_array_equal(traj.quaternions, matrix_to_quat(T[keep, :3, :3]))
    assert list(traj.extra.columns) == ["state", "keyframe", "inliers", "segment"]
    assert back["segment"].dtype == "Int64" and back["segment"].isna().sum() == 3
    np.testing.assert_array_equal(traj.extra["segment"].to_numpy(int), segment[keep])
    assert sniff_trajectory_format(path) == "csv"
    assert len(read_trajectory(path)) == keep.sum()


def test_trajectory_csv_without_segment_column_reads_as_one_map(tmp_path):
    p = tmp_path / "old.csv"
    p.write_text("frame,timestamp,x,y,z,qx,qy,qz,qw,state,keyframe,inliers\n"
                 "0,0.0,0,0,0,0,0,0,1,tracked,1,100\n1,0.1,,,,,,,,lost,0,\n2,0.2,1,0,0,0,0,0,1,tracked,0,90\n")
    back = read_trajectory_table(p)
    assert back["segment"].tolist()[0] == 0 and back["segment"].isna().tolist() == [False, True, False]
    assert read_trajectory_csv(p).extra["segment"].tolist() == [0, 0]


def test_csv_with_pose_columns_in_other_order_is_sniffed(tmp_path):
    p = tmp_path / "keyframes.csv"
    p.write_text("keyframe,frame,timestamp,x,y,z,qx,qy,qz,qw,n_points\n0,5,0.5,1,2,3,0,0,0,1,100\n")
    tr = read_trajectory(p)
    assert tr.frames.tolist() == [5] and tr.extra["n_points"].tolist() == [100]
    np.testing.assert_array_equal(tr.positions, [[1, 2, 3]])


def test_trajectory_table_rejects_unknown_state(rng):
    with pytest.raises(ValueError, match="flying"):
        trajectory_table([0], [0.0], np.eye(4)[None], ["flying"])


def test_markers_csv_roundtrip(tmp_path, rng):
    T = random_poses(rng, 5)
    T[2] = np.nan
    table = markers_table(np.arange(5) * 3, np.arange(5) * 0.1, T, [4, 2, 0, 7, 1],
                          [0.3, 0.5, np.nan, 0.2, 1.1])
    assert list(table.columns) == MARKERS_COLUMNS
    path = write_markers_csv(tmp_path / "markers.csv", table)
    assert path.read_text().splitlines()[0] == ",".join(MARKERS_COLUMNS)
    traj = read_trajectory(path)
    np.testing.assert_array_equal(traj.frames, [0, 3, 9, 12])
    np.testing.assert_array_equal(traj.extra["markers"].to_numpy(), [4, 2, 7, 1])
    np.testing.assert_allclose(traj.poses(), T[[0, 1, 3, 4]], atol=1e-12)


def test_trajectory_csv_errors_name_file_and_field(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("frame,timestamp,x,y,z,qx,qy,qz\n0,0.0,1,2,3,0,0,0\n")
    with pytest.raises(InputError, match=r"t\.csv: field 'qw'"):
        read_trajectory_csv(p)
    p.write_text("frame,timestamp,x,y,z,qx,qy,qz,qw\n0,0.0,1,2,3,0,0,0,1\n1,0.1,abc,2,3,0,0,0,1\n")
    with pytest.raises(InputError, match=r"field 'x': line 3: expected a number, got 'abc'"):
        read_trajectory_csv(p)
    p.write_text("frame,timestamp,x,y,z,qx,qy,qz,qw\n0,0.0,1,2,3,,,,\n")
    with pytest.raises(InputError, match="line 2: a pose must have all"):
        read_trajectory_csv(p)


# ---------------------------------------------------------------- TUM

def test_tum_roundtrip_bit_exact(tmp_path, rng):
    tr = random_traj(rng)
    path = write_tum(tmp_path / "t.tum", tr)
    back = read_tum(path)
    np.testing.assert_array_equal(back.timestamps, tr.timestamps)
    np.testing.assert_array_equal(back.positions, tr.positions)
    np.testing.assert_array_equal(back.quaternions, tr.quaternions)
    assert sniff_trajectory_format(path) == "tum"


def test_evo_reads_our_tum(tmp_path, rng):
    tr = random_traj(rng)
    path = write_tum(tmp_path / "trajectory.tum", tr)
    evo_traj = evo_fi.read_tum_trajectory_file(str(path))
    np.testing.assert_array_equal(evo_traj.timestamps, tr.timestamps)
    np.testing.assert_array_equal(evo_traj.positions_xyz, tr.positions)
    np.testing.assert_array_equal(evo_traj.orientations_quat_wxyz, np.roll(tr.quaternions, 1, axis=1))
    np.testing.assert_allclose(np.array(evo_traj.poses_se3), tr.poses(), atol=1e-12)


def test_we_read_evo_written_tum(tmp_path, rng):
    from evo.core.trajectory import PoseTrajectory3D

    tr = random_traj(rng, 10)
    evo_traj = PoseTrajectory3D(tr.positions, np.roll(tr.quaternions, 1, axis=1), tr.timestamps)
    evo_fi.write_tum_trajectory_file(str(tmp_path / "evo.tum"), evo_traj)
    back = read_trajectory(tmp_path / "evo.tum")
    np.testing.assert_allclose(back.poses(), tr.poses(), atol=1e-9)
    np.testing.assert_allclose(back.timestamps, tr.timestamps, rtol=0, atol=1e-6)


def test_tum_skips_poseless_rows_and_allows_comments(tmp_path, rng):
    tr = random_traj(rng, 4)
    tr.positions[1] = np.nan
    path = write_tum(tmp_path / "t.tum", tr)
    assert len(path.read_text().splitlines()) == 1 + 3
    text = "# comment\n\n" + path.read_text() + "# trailing\n"
    (tmp_path / "c.tum").write_text(text)
    assert len(read_tum(tmp_path / "c.tum")) == 3


def test_tum_errors_name_the_line(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("# t x y z qx qy qz qw\n0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0\n")
    with pytest.raises(InputError, match=r"bad\.tum: line 3: TUM rows have 8 numbers, found 7"):
        read_tum(p)
    p.write_text("0 1 2 3 0 0 0 1\n1 1 2 x 0 0 0 1\n")
    with pytest.raises(InputError, match="line 2: expected a number, got 'x'"):
        read_tum(p)
    p.write_text("0 1 2 3 0 0 0 5\n")
    with pytest.raises(InputError, match="line 1: quaternion has norm 5"):
        read_tum(p)
    p.write_text("# nothing\n")
    with pytest.raises(InputError, match="no data rows"):
        read_trajectory(p)
    with pytest.raises(InputError, match="missing.tum: file not found"):
        read_trajectory(tmp_path / "missing.tum")


def test_backwards_timestamps_rejected(tmp_path):
    p = tmp_path / "t.tum"
    p.write_text("1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="backwards"):
        read_trajectory(p)


# ---------------------------------------------------------------- EuRoC

EUROC_HEADER = ("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],"
                "q_RS_z [],v_RS_R_x [m s^-1],v_RS_R_y [m s^-1],v_RS_R_z [m s^-1]")


def test_euroc_reorders_quaternion_and_converts_ns(tmp_path, rng):
    T = random_poses(rng, 6)
    q = matrix_to_quat(T[:, :3, :3])
    ns = 1403715524907143168 + np.arange(6, dtype=np.int64) * 5_000_000
    rows = [",".join([str(ns[i])] + [repr(float(v)) for v in (*T[i, :3, 3], q[i, 3], *q[i, :3])])
            + ",0.1,0.2,0.3" for i in range(6)]
    p = tmp_path / "data.csv"
    p.write_text(EUROC_HEADER + "\n" + "\n".join(rows) + "\n")
    assert sniff_trajectory_format(p) == "euroc"
    tr = read_trajectory(p)
    np.testing.assert_allclose(tr.poses(), T, atol=1e-12)
    # 5 ms steps survive the ns -> s conversion of 19-digit stamps
    np.testing.assert_allclose(np.diff(tr.timestamps), 0.005, atol=1e-6)
    assert abs(tr.timestamps[0] - 1403715524.907143168) < 1e-6
    ev = evo_fi.read_euroc_csv_trajectory(str(p))
    np.testing.assert_allclose(ev.timestamps, tr.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.array(ev.poses_se3), tr.poses(), atol=1e-12)


def test_euroc_columns_by_header_name(tmp_path):
    # a file with the columns in another order still reads by name
    p = tmp_path / "gt.csv"
    p.write_text("#timestamp [ns],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]\n"
                 "1000000000,1,0,0,0,1.5,2.5,3.5\n")
    tr = read_euroc(p)
    np.testing.assert_array_equal(tr.positions, [[1.5, 2.5, 3.5]])
    np.testing.assert_array_equal(tr.quaternions, [[0, 0, 0, 1]])
    assert tr.timestamps[0] == 1.0


# ---------------------------------------------------------------- KITTI

def test_kitti_with_times_fps_and_index(tmp_path, rng):
    T = random_poses(rng, 7)
    p = tmp_path / "poses.txt"
    p.write_text("\n".join(" ".join(repr(float(v)) for v in Ti[:3].ravel()) for Ti in T) + "\n")
    assert sniff_trajectory_format(p) == "kitti"
    tr = read_trajectory(p)
    np.testing.assert_allclose(tr.poses(), T, atol=1e-12)
    np.testing.assert_array_equal(tr.timestamps, np.arange(7.0))
    np.testing.assert_array_equal(tr.frames, np.arange(7))
    assert read_trajectory(p, fps=10.0).timestamps[3] == 0.3
    times = tmp_path / "times.txt"
    times.write_text("\n".join(str(0.1037 * i) for i in range(7)) + "\n")
    np.testing.assert_allclose(read_kitti(p, times=times).timestamps, 0.1037 * np.arange(7))
    times.write_text("0\n1\n")
    with pytest.raises(InputError, match="has 2 timestamps but"):
        read_kitti(p, times=times)
    evo_path = evo_fi.read_kitti_poses_file(str(p))
    np.testing.assert_allclose(np.array(evo_path.poses_se3), tr.poses(), atol=1e-12)


def test_kitti_rejects_non_rotation(tmp_path):
    p = tmp_path / "poses.txt"
    p.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="line 1: the 3×3 part is not a rotation"):
        read_kitti(p)


def test_sniff_refuses_unknown_layout(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("1 2 3 4 5\n")
    with pytest.raises(InputError, match="first data row has 5 fields"):
        read_trajectory(p)
    with pytest.raises(InputError, match="field 'format'"):
        read_trajectory(p, fmt="g2o")


# ---------------------------------------------------------------- evo's real files

def test_real_files_read_like_evo():
    from evo_data import require_evo_data

    d = require_evo_data()
    tum = d / "freiburg1_xyz-groundtruth.txt"
    ours, ev = read_trajectory(tum), evo_fi.read_tum_trajectory_file(str(tum))
    assert sniff_trajectory_format(tum) == "tum"
    np.testing.assert_array_equal(ours.timestamps, ev.timestamps)
    np.testing.assert_allclose(ours.poses(), np.array(ev.poses_se3), atol=1e-12)

    euroc = d / "V102_groundtruth.csv"
    ours, ev = read_trajectory(euroc), evo_fi.read_euroc_csv_trajectory(str(euroc))
    assert sniff_trajectory_format(euroc) == "euroc" and len(ours) == len(ev.timestamps)
    np.testing.assert_allclose(ours.timestamps, ev.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.poses(), np.array(ev.poses_se3), atol=1e-12)

    kitti = d / "KITTI_00_gt.txt"
    ours, ev = read_trajectory(kitti, times=d / "KITTI_00_gt_times.txt"), evo_fi.read_kitti_poses_file(str(kitti))
    assert sniff_trajectory_format(kitti) == "kitti" and len(ours) == 4541
    # KITTI rotations are printed to 7 digits: the quaternion is the nearest rotation's
    np.testing.assert_allclose(ours.poses(), np.array(ev.poses_se3), atol=2e-6)
    assert ours.timestamps[1] == pytest.approx(0.1037359)


# ---------------------------------------------------------------- any float survives a round trip

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402

_any_float = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (5, 4), elements=_any_float), arrays(np.float64, (5, 4), elements=st.floats(-1, 1)))
def test_tum_and_csv_keep_every_bit_of_any_float(tmp_path_factory, vals, qraw):
    q = qraw + np.array([0, 0, 0, 2.0])  # keep away from zero norm
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ts = np.sort(vals[:, 0])
    tr = Trajectory(ts, vals[:, 1:], q, frames=np.arange(5))
    d = tmp_path_factory.mktemp("rt")
    back = read_tum(write_tum(d / "t.tum", tr))
    np.testing.assert_array_equal(back.timestamps, ts)
    np.testing.assert_array_equal(back.positions, vals[:, 1:])
    np.testing.assert_array_equal(back.quaternions, q)
    table = pd.DataFrame({"frame": np.arange(5), "timestamp": ts, "x": vals[:, 1], "y": vals[:, 2], "z": vals[:, 3],
                          "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3]})
    csv = read_trajectory_csv(write_trajectory_csv(d / "t.csv", table))
    np.testing.assert_array_equal(csv.positions, vals[:, 1:])
    np.testing.assert_array_equal(csv.quaternions, q)
    np.testing.assert_array_equal(csv.timestamps, ts)


# ---------------------------------------------------------------- named-column tables (navigation logs, tf exports)

def _rows(T: np.ndarray) -> list[str]:
    q = matrix_to_quat(T[:, :3, :3])
    return [",".join(repr(float(v)) for v in (*T[i, :3, 3], *q[i])) for i in range(len(T))]


@pytest.mark.parametrize("columns, a, b, inverted", [
    ("source,target", "world", "camera", True),        # tf2 lookupTransform(camera, world): world -> camera
    ("source,target", "camera", "world", False),
    ("frame_id,child_frame_id", "odom", "cam0", False),  # TransformStamped: the child's pose in frame_id
    ("frame_id,child_frame_id", "left_camera", "map", True),
])
def test_pose_tables_with_frame_columns_give_camera_to_world(tmp_path, rng, columns, a, b, inverted):
    T_wc = random_poses(rng, 6, scale=1.0)
    rows = _rows(np.linalg.inv(T_wc) if inverted else T_wc)
    f = tmp_path / "nav.csv"
    f.write_text(f"ts,{columns},x,y,z,qx,qy,qz,qw\n"
                 + "".join(f"{100.0 + 0.1 * i!r},{a},{b},{r}\n" for i, r in enumerate(rows)))
    assert sniff_trajectory_format(f) == "table"
    traj = read_trajectory(f)
    np.testing.assert_allclose(traj.poses(), T_wc, atol=1e-12)
    np.testing.assert_allclose(traj.timestamps, 100.0 + 0.1 * np.arange(len(T_wc)))


def test_pose_table_without_frames_is_camera_to_world_and_ns_stamps_become_seconds(tmp_path, rng):
    T_wc = random_poses(rng, 6, scale=1.0)
    ns = 1_372_687_208_633_787_600 + 100_000_000 * np.arange(len(T_wc))
    f = tmp_path / "nav.csv"
    f.write_text("qw,qx,qy,qz,z,y,x,timestamp [ns]\n" + "".join(
        ",".join(r.split(",")[i] for i in (6, 3, 4, 5, 2, 1, 0)) + f",{t}\n" for r, t in zip(_rows(T_wc), ns)))
    traj = read_trajectory(f)
    np.testing.assert_allclose(traj.poses(), T_wc, atol=1e-12)
    np.testing.assert_allclose(traj.timestamps - 1_372_687_208.0, 0.6337876 + 0.1 * np.arange(len(T_wc)), atol=1e-6)


@pytest.mark.parametrize("text, message", [
    ("ts,source,target,x,y,z,qx,qy,qz,qw\n0.0,base_link,payload,0,0,0,0,0,0,1\n",
     "cannot tell which of the frames 'base_link' and 'payload'"),
    ("t,x,y,z,qx,qy,qz,qw\n0.0,0,0,oops,0,0,0,1\n", "line 2: expected a number, got 'oops'"),
    ("t,x,y,z,qx,qy,qz,qw\n0.0,0,0,0,0,0,0,2\n", "line 2: quaternion has norm 2"),
])
def test_pose_table_refuses_frames_it_cannot_tell_apart_and_bad_numbers(tmp_path, text, message):
    f = tmp_path / "nav.csv"
    f.write_text(text)
    with pytest.raises(InputError, match=message):
        read_trajectory(f)


def test_the_real_sparus_navigation_log_reads_as_a_camera_path(shared_data):
    nav = shared_data / "real_underwater_clips" / "sparus_snippet.csv"
    if not nav.is_file():
        pytest.skip("shared data missing")
    traj = read_trajectory(nav)      # ts,source=world,target=camera rows: world -> camera, inverted
    assert len(traj) > 40
    raw = pd.read_csv(nav)
    R_cw = quat_to_matrix(raw[["qx", "qy", "qz", "qw"]].to_numpy(float))
    C = -np.einsum("nji,nj->ni", R_cw, raw[["x", "y", "z"]].to_numpy(float))
    np.testing.assert_allclose(traj.positions, C, atol=1e-9)
    # the vehicle moved ~0.5 m during the clip's ~4.4 s (the bench's and test_real_clips' figure)
    assert 0.3 < np.linalg.norm(np.diff(traj.positions, axis=0), axis=1).sum() < 1.0
