"""Digital elevation model: the mesh seen straight down the ground frame's z, one ray per pixel.

Casting a vertical ray through every pixel centre of the grid (Open3D's ``RaycastingScene``)
gives the height of the highest surface there (a true, occlusion-correct ortho projection)
and the triangle and barycentric position hit, from which the orthomosaic takes its colour.
Rays are cast in bands of rows, so the memory is the raster's, not a multiple of it.
"""
from __future__ import annotations

import numpy as np

from vbm.dense.ground import GroundFrame
from vbm.errors import DataError
from vbm.io.raster import RasterGrid


def raster_grid(ground_xy: np.ndarray, gsd: float, max_pixels: int) -> tuple[RasterGrid, bool]:
    """The grid over the ground points' extent at ``gsd`` (coarsened to ≤ max_pixels; flag says so)."""
    xy = np.asarray(ground_xy, float)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    g = float(gsd)
    coarsened = False
    while True:
        w = int(np.ceil((hi[0] - lo[0]) / g)) + 1
        h = int(np.ceil((hi[1] - lo[1]) / g)) + 1
        if w * h <= max_pixels:
            break
        g *= float(np.sqrt(w * h / max_pixels)) * 1.001
        coarsened = True
    # snap the corner to whole pixels so that maps of one site at one GSD share their grid
    x0 = float(np.floor(lo[0] / g) * g)
    y0 = float(np.ceil(hi[1] / g) * g)
    w = int(np.ceil((hi[0] - x0) / g)) + 1
    h = int(np.ceil((y0 - lo[1]) / g)) + 1
    return RasterGrid(x0, y0, g, w, h), coarsened


def drape(vertices_map: np.ndarray, triangles: np.ndarray, colours: np.ndarray | None, ground: GroundFrame,
          grid: RasterGrid, band_pixels: int = 2_000_000) -> tuple[np.ndarray, np.ndarray | None]:
    """Heights [H,W] float32 (ground z, NaN where no surface) and colours [H,W,3] uint8 of the mesh."""
    import open3d as o3d

    V = ground.to_ground(vertices_map)
    F = np.asarray(triangles, np.int32)
    if len(F) == 0:
        raise DataError("the mesh has no triangles to make a DEM from")
    centre = V.mean(axis=0)
    top = float(V[:, 2].max() - centre[2]) + 1.0 + grid.gsd
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((V - centre).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    xs, ys = grid.centres()
    H, W = grid.height, grid.width
    height = np.full((H, W), np.nan, np.float32)
    rgb = None if colours is None else np.zeros((H, W, 3), np.uint8)
    C = None if colours is None else np.clip(np.asarray(colours, float), 0.0, 1.0)
    rows = max(1, band_pixels // max(W, 1))
    for r0 in range(0, H, rows):
        r1 = min(H, r0 + rows)
        gx, gy = np.meshgrid(xs - centre[0], ys[r0:r1] - centre[1])
        n = gx.size
        rays = np.empty((n, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2] = gx.ravel(), gy.ravel(), top
        rays[:, 3:] = (0.0, 0.0, -1.0)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        z = np.where(hit, top - t + centre[2], np.nan)
        height[r0:r1] = z.reshape(r1 - r0, W)
        if C is not None:
            prim = ans["primitive_ids"].numpy()[hit].astype(np.int64)
            uv = ans["primitive_uvs"].numpy()[hit].astype(float)
            tri = F[prim]
            # Open3D's barycentrics: hit = (1 − u − v)·A + u·B + v·C
            col = ((1 - uv[:, 0] - uv[:, 1])[:, None] * C[tri[:, 0]] + uv[:, 0:1] * C[tri[:, 1]]
                   + uv[:, 1:2] * C[tri[:, 2]])
            band = np.zeros((n, 3), np.uint8)
            band[hit] = np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8)   # open3d colours are 0..1
            rgb[r0:r1] = band.reshape(r1 - r0, W, 3)
    return height, rgb


def dem_statistics(height: np.ndarray, gsd: float) -> dict[str, float]:
    """Covered area (m²), height range and percentiles (ground z, m)."""
    z = height[np.isfinite(height)]
    if len(z) == 0:
        return {"covered_area_m2": 0.0}
    return {"covered_area_m2": float(len(z) * gsd * gsd), "height_min_m": float(z.min()),
            "height_max_m": float(z.max()), "height_p1_m": float(np.percentile(z, 1)),
            "height_p99_m": float(np.percentile(z, 99)), "height_median_m": float(np.median(z)),
            "height_range_m": float(np.percentile(z, 99) - np.percentile(z, 1))}
