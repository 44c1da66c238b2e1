"""vbm map's parts on small synthetic cases with known answers: plane-sweep depth, the DEM's
georeferencing, rugosity of a corrugated surface, and the CLI's one-line errors."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vbm.camera.pinhole import PinholeCamera
from vbm.dense.depth import plane_sweep, virtual_camera
from vbm.dense.ground import markers_ground
from vbm.dense.rugosity import rugosity

VBM_EXE = Path(sys.executable).with_name("vbm")


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 1.5)
    return cv2.normalize(t, None, 20, 235, cv2.NORM_MINMAX)


@pytest.mark.parametrize("z0", [0.4, 1.7])
def test_plane_sweep_recovers_the_depth_of_a_textured_plane(z0):
    # a fronto-parallel textured plane at depth z0, seen by two neighbours displaced left and right
    cam = PinholeCamera(160, 120, 150.0, 150.0, 79.5, 59.5)
    vcam = virtual_camera(cam, 1.0, None)
    ref = _texture(120, 160, 1)
    n = np.array([0.0, 0.0, 1.0])
    neighbours, T_nr = [], []
    for bx in (-0.1 * z0, 0.12 * z0):
        T = np.eye(4)
        T[:3, 3] = [bx, 0.01 * z0, 0.0]
        H = vcam.K @ (np.eye(3) + np.outer(T[:3, 3], n) / z0) @ np.linalg.inv(vcam.K)   # ref -> neighbour
        neighbours.append(cv2.warpPerspective(ref, H, (160, 120), flags=cv2.INTER_LINEAR,
                                              borderMode=cv2.BORDER_REFLECT))
        T_nr.append(T)
    cfg = {"window_px": 7, "plane_step_px": 0.5, "max_planes": 256, "min_zncc": 0.6, "min_texture": 2.0,
           "consistency_planes": 1.5, "border_px": 4}
    dm = plane_sweep(ref, neighbours, T_nr, vcam, (0.5 * z0, 2.0 * z0), cfg)
    z = dm.depth[np.isfinite(dm.depth)]
    assert len(z) > 0.5 * 160 * 120
    assert abs(np.median(z) / z0 - 1) < 0.003
    assert np.percentile(np.abs(z / z0 - 1), 90) < 0.01
    assert np.allclose(dm.points_cam[:, 2], dm.depth.ravel()[dm.pixels])


def test_plane_sweep_rejects_an_untextured_image():
    cam = PinholeCamera(80, 60, 80.0, 80.0, 39.5, 29.5)
    vcam = virtual_camera(cam, 1.0, None)
    flat = np.full((60, 80), 128, np.float32)
    T = np.eye(4)
    T[0, 3] = 0.1
    dm = plane_sweep(flat, [flat, flat], [T, T @ np.diag([1, 1, 1, 1.0])], vcam, (0.5, 2.0),
                     {"min_texture": 2.0, "window_px": 5})
    assert len(dm.pixels) == 0


def _heightfield_mesh(fn, x0, x1, y0, y1, n):
    import open3d as o3d

    xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
    X, Y = np.meshgrid(xs, ys)
    V = np.stack([X.ravel(), Y.ravel(), fn(X, Y).ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    m.vertex_colors = o3d.utility.Vector3dVector(np.tile([0.2, 0.5, 0.8], (len(V), 1)))
    return m


def test_dem_heights_and_georeferencing(tmp_path):
    from vbm.dense.dem import drape, raster_grid
    from vbm.io.raster import read_geotiff, world_file_text, write_geotiff

    def slope(X, Y):
        return 0.1 * X - 0.05 * Y + 0.3

    mesh = _heightfield_mesh(slope, 1.0, 2.0, -1.0, 0.0, 41)
    V = np.asarray(mesh.vertices)
    grid, coarsened = raster_grid(V[:, :2], 0.01, 10**7)
    assert not coarsened and grid.gsd == 0.01
    height, rgb = drape(V, np.asarray(mesh.triangles), np.asarray(mesh.vertex_colors), markers_ground(), grid)
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys)
    ok = np.isfinite(height)
    assert ok.mean() > 0.9
    assert np.max(np.abs(height[ok] - slope(X, Y)[ok])) < 1e-5       # the plane, pixel centre by pixel centre
    # within one grey level: the ray caster's float32 barycentrics put 0.5 x 255 = 127.5 on either
    # side of the rounding (open3d-cpu 0.20.0 rounds one pixel in 10,000 to 127)
    assert np.abs(rgb[ok].astype(int) - (51, 128, 204)).max() <= 1
    col, row = grid.pixel_of(1.505, -0.255)
    assert np.isclose(height[int(round(row)), int(round(col))], slope(1.505, -0.255), atol=1e-5)
    p = write_geotiff(tmp_path / "dem.tif", height, grid, "test frame", nodata=float("nan"))
    back, g2 = read_geotiff(p)
    assert g2 == grid and np.array_equal(np.isnan(back), ~ok) and np.allclose(back[ok], height[ok])
    wf = [float(v) for v in (tmp_path / "dem.tfw").read_text().split()]
    assert wf == [float(v) for v in world_file_text(grid).split()]
    assert np.isclose(wf[4], xs[0]) and np.isclose(wf[5], ys[0]) and wf[0] == 0.01 and wf[3] == -0.01


def test_rugosity_of_a_corrugated_surface():
    from scipy.integrate import quad

    A, lam = 0.05, 0.4          # 5 cm amplitude, 40 cm wavelength
    k = 2 * np.pi / lam
    true = quad(lambda x: np.sqrt(1 + (A * k * np.cos(k * x)) ** 2), 0, lam)[0] / lam
    gsd = 0.002
    xs = np.arange(0, 2.0, gsd)
    X, Y = np.meshgrid(xs, np.arange(0, 1.0, gsd))
    Z = A * np.sin(k * X)
    whole, per, spacing = rugosity(Z.astype(np.float32), gsd, 4 * gsd, cell=0.5)
    assert abs(whole / true - 1) < 0.005
    cells = per[np.isfinite(per)]
    assert len(cells) == 8 and np.all(np.abs(cells / true - 1) < 0.01)      # 2 × 4 full cells of ~0.5 m
    flat, _, _ = rugosity(np.zeros((50, 50), np.float32), gsd, gsd)
    assert abs(flat - 1) < 1e-9
    Z[10:20, 10:20] = np.nan          # unmapped cells do not count
    assert abs(rugosity(Z.astype(np.float32), gsd, 4 * gsd)[0] / true - 1) < 0.01


def _run_vbm(*args):
    cmd = [str(VBM_EXE), *args] if VBM_EXE.exists() else [sys.executable, "-m", "cli.main", *args]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_map_cli_errors_are_one_line(tmp_path):
    proc = _run_vbm("map", str(tmp_path / "no_run"), "-o", str(tmp_path / "map"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("vbm: error:")]
    assert len(lines) == 1 and "not a run folder" in lines[0]
    run = tmp_path / "run"
    run.mkdir()
    proc = _run_vbm("map", str(run), "-o", str(tmp_path / "map"), "--products", "ortho,cake")
    assert proc.returncode == 2 and "unknown product 'cake'" in proc.stderr and "Traceback" not in proc.stderr
    (run / "run.json").write_text("{not json")
    proc = _run_vbm("map", str(run), "-o", str(tmp_path / "map"))
    assert proc.returncode == 2 and "run.json" in proc.stderr and "Traceback" not in proc.stderr


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_rays_through_a_point_intersect_at_it(seed):
    """vbm map --gcp triangulates a fiducial corner as the least-squares meeting point of its rays."""
    from vbm.geometry.triangulation import intersect_rays

    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, 3)
    origins = X + rng.normal(0, 1, (int(rng.integers(2, 8)), 3)) * [1, 1, 0.2] + [0, 0, -3]
    dirs = (X - origins) * rng.uniform(0.1, 5, (len(origins), 1))       # any length, pointing at X
    np.testing.assert_allclose(intersect_rays(origins, dirs), X, atol=1e-7)


def test_plane_sweep_keeps_depth_where_one_of_three_neighbours_does_not_see():
    # the third neighbour is displaced so far that the image's right band lies outside it at the
    # true depth: two agreeing views (min_views) still give that band its depth
    cam = PinholeCamera(160, 120, 150.0, 150.0, 79.5, 59.5)
    vcam = virtual_camera(cam, 1.0, None)
    ref = _texture(120, 160, 3)
    z0 = 1.0
    n = np.array([0.0, 0.0, 1.0])
    neighbours, T_nr = [], []
    for bx in (-0.1, 0.12, 0.3):   # 0.3: a disparity of 45 px, columns > 115 outside it
        T = np.eye(4)
        T[:3, 3] = [bx * z0, 0.01 * z0, 0.0]
        H = vcam.K @ (np.eye(3) + np.outer(T[:3, 3], n) / z0) @ np.linalg.inv(vcam.K)
        neighbours.append(cv2.warpPerspective(ref, H, (160, 120), flags=cv2.INTER_LINEAR,
                                              borderMode=cv2.BORDER_REFLECT))
        T_nr.append(T)
    cfg = {"window_px": 7, "plane_step_px": 0.5, "max_planes": 256, "min_zncc": 0.6, "min_texture": 2.0,
           "consistency_planes": 1.5, "border_px": 4, "min_views": 2}
    dm = plane_sweep(ref, neighbours, T_nr, vcam, (0.5 * z0, 2.0 * z0), cfg)
    band = dm.depth[10:110, 120:138]   # the 0.12 neighbour sees up to column 141
    assert np.isfinite(band).mean() > 0.8
    assert np.percentile(np.abs(band[np.isfinite(band)] / z0 - 1), 90) < 0.01
    # all three must see it: the band is left without depth
    dm3 = plane_sweep(ref, neighbours, T_nr, vcam, (0.5 * z0, 2.0 * z0), {**cfg, "min_views": 3})
    assert np.isfinite(dm3.depth[10:110, 120:138]).mean() < 0.05


def test_fusion_of_depths_a_plane_step_apart_leaves_no_holes():
    # views of a plane whose depths scatter by ±1 plane-sweep step (real footage) fused with a
    # truncation of 4 voxels (< one step) leave a third of the surface out; with the truncation
    # widened to the step (fusion.truncation_planes) the surface is whole, at the right depth
    import open3d as o3d

    from vbm.dense.fusion import Fusion, sweep_truncation

    K = np.array([[100.0, 0, 39.5], [0, 100.0, 29.5], [0, 0, 1]])
    z, voxel, step = 1.0, 0.01, 0.06
    uu, vv = np.meshgrid(np.arange(8, 72), np.arange(8, 52))
    dirs = np.stack([(uu - 39.5) / 100, (vv - 29.5) / 100, np.ones(uu.shape)], -1).reshape(-1, 3)
    rays = o3d.core.Tensor(np.hstack([np.zeros_like(dirs), dirs]).astype(np.float32))
    hit = {}
    for trunc in (None, sweep_truncation(step, 1.0)):
        rng = np.random.default_rng(0)
        f = Fusion(voxel, 4.0, K, 80, 60, 2000)
        for _ in range(4):
            noise = step * rng.uniform(-1, 1, (60, 80)) * (rng.uniform(size=(60, 80)) < 0.6)
            f.integrate(np.full((60, 80, 3), 128, np.uint8), (z + noise).astype(np.float32), np.eye(4), 1.0,
                        3.0, trunc)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(f.mesh(2.0, 0)))
        t = scene.cast_rays(rays)["t_hit"].numpy()
        hit[trunc is None] = np.isfinite(t).mean()
        if trunc is not None:
            assert abs(np.median(t[np.isfinite(t)]) - z) < voxel
    assert hit[False] > 0.95 and hit[True] < 0.8
