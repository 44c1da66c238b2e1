"""The true orthophoto of a simulated scene: its textured surface seen straight down, no water.

One vertical ray per pixel (Open3D ray casting) finds the highest surface; its albedo is the
level-0 texel of that face's texture at the interpolated uv (bilinear, sRGB as stored). The
raster is written as ``orthophoto.tif`` (GeoTIFF-style, world frame metres) with world files
and a PNG view, so that ``vbm map``'s orthomosaic can be checked pixel for pixel.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vbm.io.raster import RasterGrid, world_file_text, write_geotiff


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray, wrap: bool) -> np.ndarray:
    h, w = img.shape[:2]
    if wrap:
        u, v = np.mod(u, 1.0), np.mod(v, 1.0)
    x = np.clip(u * w - 0.5, 0, w - 1)
    y = np.clip(v * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    I = img.astype(float)
    top = I[y0, x0] * (1 - fx) + I[y0, x1] * fx
    bot = I[y1, x0] * (1 - fx) + I[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def render_orthophoto(scene, gsd: float, bounds: tuple[float, float, float, float] | None = None
                      ) -> tuple[np.ndarray, np.ndarray, RasterGrid]:
    """(sRGB [H,W,3] uint8, height [H,W] float32 NaN = nothing, grid) of ``scene`` (a simulate Scene), z up."""
    import open3d as o3d

    V, F, UV, _, M = scene.mesh_arrays()
    if bounds is None:
        lo, hi = V[:, :2].min(axis=0), V[:, :2].max(axis=0)
    else:
        lo, hi = np.array(bounds[:2]), np.array(bounds[2:])
    g = float(gsd)
    x0, y0 = float(np.floor(lo[0] / g) * g), float(np.ceil(hi[1] / g) * g)
    grid = RasterGrid(x0, y0, g, int(np.ceil((hi[0] - x0) / g)), int(np.ceil((y0 - lo[1]) / g)))
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, np.float32)),
                     o3d.core.Tensor(np.ascontiguousarray(F, np.uint32)))
    top = float(V[:, 2].max()) + 1.0
    xs, ys = grid.centres()
    rgb = np.zeros((grid.height, grid.width, 3), np.uint8)
    height = np.full((grid.height, grid.width), np.nan, np.float32)
    rows = max(1, 2_000_000 // grid.width)
    for r0 in range(0, grid.height, rows):
        r1 = min(grid.height, r0 + rows)
        gx, gy = np.meshgrid(xs, ys[r0:r1])
        rays = np.zeros((gx.size, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = gx.ravel(), gy.ravel(), top, -1.0
        ans = sc.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        height[r0:r1] = np.where(hit, top - t, np.nan).reshape(r1 - r0, -1)
        prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
        bu = ans["primitive_uvs"].numpy()[hit].astype(float)
        tri = F[prim]
        w0, w1, w2 = (1 - bu[:, 0] - bu[:, 1])[:, None], bu[:, 0:1], bu[:, 1:2]
        uv = w0 * UV[tri[:, 0]] + w1 * UV[tri[:, 1]] + w2 * UV[tri[:, 2]]
        col = np.zeros((len(prim), 3))
        mat = M[prim]
        for m in np.unique(mat):
            sel = mat == m
            tex = scene.textures[int(m)]
            col[sel] = _sample(tex.levels[0], uv[sel, 0], uv[sel, 1], bool(tex.wrap))
        band = np.zeros((gx.size, 3), np.uint8)
        band[hit] = np.clip(np.round(col), 0, 255).astype(np.uint8)
        rgb[r0:r1] = band.reshape(r1 - r0, -1, 3)
    return rgb, height, grid


def write_orthophoto(out_dir: str | Path, scene, gsd: float, png: bool = True) -> dict[str, Path]:
    """orthophoto.tif (+ .tfw), orthophoto.png (+ .pgw, if ``png``) and orthophoto_height.tif of ``scene``."""
    from vbm.io.atomic import atomic_write_text, write_image

    out = Path(out_dir)
    rgb, height, grid = render_orthophoto(scene, gsd)
    text = "vbm simulate true orthophoto (albedo, straight down); world frame, metres"
    files = {"orthophoto.tif": write_geotiff(out / "orthophoto.tif", rgb, grid, text)}
    if png:
        files["orthophoto.png"] = write_image(out / "orthophoto.png", rgb[:, :, ::-1])
        atomic_write_text(out / "orthophoto.pgw", world_file_text(grid))
    files["orthophoto_height.tif"] = write_geotiff(out / "orthophoto_height.tif", height, grid,
                                                   "vbm simulate true surface height (m); world frame",
                                                   nodata=float("nan"))
    return files
