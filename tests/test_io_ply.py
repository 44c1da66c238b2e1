"""PLY point clouds: binary layout, round trip, readable by Open3D with colours and attributes."""
from __future__ import annotations

import numpy as np
import pytest

from vbm.errors import InputError
from vbm.io.ply import read_point_cloud, read_triangle_mesh, write_point_cloud

o3d = pytest.importorskip("open3d")


def header_of(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end].decode("ascii").splitlines(), len(data) - end


def test_header_types_and_size(tmp_path, rng):
    n = 100
    xyz = rng.normal(size=(n, 3))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    obs = rng.integers(2, 50, n)
    err = rng.random(n).astype(np.float32)
    path = write_point_cloud(tmp_path / "map.ply", xyz, rgb, {"observations": obs, "reproj_error": err})
    header, body = header_of(path)
    assert header == ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
                      "property double x", "property double y", "property double z",
                      "property uchar red", "property uchar green", "property uchar blue",
                      "property int observations", "property float reproj_error", "end_header"]
    assert body == n * (3 * 8 + 3 + 4 + 4)


def test_roundtrip_bit_exact(tmp_path, rng):
    n = 57
    xyz = rng.normal(size=(n, 3)) * 10
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    attrs = {"observations": rng.integers(0, 1000, n), "reproj_error": rng.random(n),
             "inlier": rng.random(n) > 0.5}
    write_point_cloud(tmp_path / "m.ply", xyz, rgb, attrs)
    x2, c2, a2 = read_point_cloud(tmp_path / "m.ply")
    np.testing.assert_array_equal(x2, xyz)
    np.testing.assert_array_equal(c2, rgb)
    assert c2.dtype == np.uint8
    assert sorted(a2) == sorted(attrs)
    np.testing.assert_array_equal(a2["observations"], attrs["observations"])
    np.testing.assert_array_equal(a2["reproj_error"], attrs["reproj_error"])
    np.testing.assert_array_equal(a2["inlier"].astype(bool), attrs["inlier"])


def test_float32_positions_option(tmp_path, rng):
    xyz = rng.normal(size=(5, 3))
    write_point_cloud(tmp_path / "f.ply", xyz, xyz_dtype=np.float32)
    header, body = header_of(tmp_path / "f.ply")
    assert "property float x" in header and body == 5 * 12
    x2, c2, a2 = read_point_cloud(tmp_path / "f.ply")
    np.testing.assert_array_equal(x2, xyz.astype(np.float32).astype(np.float64))
    assert c2 is None and a2 == {}


def test_open3d_reads_ours(tmp_path, rng):
    n = 40
    xyz = rng.normal(size=(n, 3))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    obs = rng.integers(2, 50, n).astype(np.int32)
    err = rng.random(n).astype(np.float32)
    write_point_cloud(tmp_path / "map.ply", xyz, rgb, {"observations": obs, "reproj_error": err})
    pc = o3d.t.io.read_point_cloud(str(tmp_path / "map.ply"))
    np.testing.assert_array_equal(pc.point.positions.numpy(), xyz)
    np.testing.assert_array_equal(pc.point.colors.numpy(), rgb)
    np.testing.assert_array_equal(pc.point.observations.numpy().ravel(), obs)
    np.testing.assert_array_equal(pc.point.reproj_error.numpy().ravel(), err)
    legacy = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    np.testing.assert_allclose(np.asarray(legacy.colors), rgb / 255.0)


def test_we_read_open3d_binary_and_ascii(tmp_path, rng):
    xyz = rng.normal(size=(9, 3))
    rgb = rng.integers(0, 256, (9, 3), dtype=np.uint8)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(xyz)
    pc.point.colors = o3d.core.Tensor(rgb)
    pc.point.quality = o3d.core.Tensor(np.arange(9, dtype=np.float32)[:, None])
    for ascii_ in (False, True):
        p = tmp_path / f"o3d_{ascii_}.ply"
        o3d.t.io.write_point_cloud(str(p), pc, write_ascii=ascii_)
        x2, c2, a2 = read_point_cloud(p)
        # Open3D prints ascii floats with 6 significant digits
        np.testing.assert_allclose(x2, xyz, rtol=0, atol=1e-5 if ascii_ else 0)
        np.testing.assert_array_equal(c2, rgb)
        np.testing.assert_array_equal(a2["quality"], np.arange(9))


def test_empty_cloud_is_valid(tmp_path):
    write_point_cloud(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8), {"observations": np.zeros(0)})
    x, c, a = read_point_cloud(tmp_path / "e.ply")
    assert x.shape == (0, 3) and c.shape == (0, 3) and a["observations"].shape == (0,)


def test_bad_inputs(tmp_path, rng):
    xyz = rng.normal(size=(4, 3))
    with pytest.raises(ValueError, match="rgb must be uint8"):
        write_point_cloud(tmp_path / "a.ply", xyz, np.ones((4, 3)) * 0.5)
    with pytest.raises(ValueError, match="shape"):
        write_point_cloud(tmp_path / "a.ply", xyz, attributes={"obs": np.zeros(3)})
    with pytest.raises(ValueError, match="not a free PLY property"):
        write_point_cloud(tmp_path / "a.ply", xyz, attributes={"red": np.zeros(4)})
    assert not (tmp_path / "a.ply").exists()
    with pytest.raises(InputError, match="file not found"):
        read_point_cloud(tmp_path / "none.ply")
    (tmp_path / "t.txt").write_text("hello\n")
    with pytest.raises(InputError, match="not a PLY file"):
        read_point_cloud(tmp_path / "t.txt")
    write_point_cloud(tmp_path / "ok.ply", xyz)
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[:-10])
    with pytest.raises(InputError, match="truncated"):
        read_point_cloud(tmp_path / "trunc.ply")


def test_read_triangle_mesh(tmp_path):
    mesh = o3d.geometry.TriangleMesh.create_box(1.0, 2.0, 3.0)
    o3d.io.write_triangle_mesh(str(tmp_path / "box.ply"), mesh)
    back = read_triangle_mesh(tmp_path / "box.ply")
    assert len(back.triangles) == 12
    np.testing.assert_allclose(np.asarray(back.vertices).max(axis=0), [1, 2, 3])
    with pytest.raises(InputError):
        read_triangle_mesh(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_text("junk")
    with pytest.raises(InputError, match="no mesh could be read"):
        read_triangle_mesh(tmp_path / "junk.ply")
