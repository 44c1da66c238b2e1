"""Fusing keyframe depth maps into one surface: an Open3D TSDF voxel-block grid.

Each depth map is integrated as an RGB-D image of the virtual pinhole camera, posed in the
*map frame* (the markers' metric frame after a Sim(3), else the run's): a Sim(3) with scale s
turns camera-frame depth z into s·z and the pose into (R_a R_wc, s R_a t_wc + t_a). The
signed-distance average over many views removes most per-view noise (Curless & Levoy 1996).
Only voxel blocks near an observed surface are allocated, so memory follows the seabed area,
and the voxel grows when that area would exceed ``max_surface_voxels`` (see ``voxel_size``).
"""
from __future__ import annotations

from typing import Any

import numpy as np


def voxel_size(gsd: float, area: float, cfg: dict[str, Any]) -> float:
    """The TSDF voxel: ``voxel_gsd`` × GSD, grown so that area / voxel² ≤ ``max_surface_voxels``."""
    v = float(cfg.get("voxel_gsd", 1.0)) * gsd
    cap = float(cfg.get("max_surface_voxels", 4e6))
    return max(v, float(np.sqrt(max(area, 0.0) / cap)))


def sweep_truncation(depth_map_step: float, planes: float) -> float:
    """The TSDF truncation distance that a plane-sweep depth map needs: ``planes`` × its depth step.

    A plane sweep's depth is quantised to its planes (refined by a parabola, but on real footage
    — sensor noise, compression, low texture — to about one plane). The step in depth of one
    plane at depth z is z² Δ(1/z); at the default baseline (0.12 of the depth) and plane spacing
    (0.75 px) that is ~6 GSD, while ``truncation_voxels`` 4 of 0.8-GSD voxels is 3.2 GSD: views
    whose depths differ by one plane then have no overlapping band of signed distance, the
    average flips sign from voxel to voxel and marching cubes leaves the surface in fragments
    (the AQUALOC clip: 47 % of its well-lit footprint mapped, 56 % with a band of one step).
    """
    return float(planes) * float(depth_map_step)


def camera_in_map(T_wc: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, float]:
    """The rigid camera-to-map pose and the depth scale for a Sim(3) ``S`` (map ≈ S · run)."""
    sR = S[:3, :3]
    s = float(np.cbrt(np.linalg.det(sR)))
    R = sR / s
    T = np.eye(4)
    T[:3, :3] = R @ T_wc[:3, :3]
    T[:3, 3] = sR @ T_wc[:3, 3] + S[:3, 3]
    return T, s


class Fusion:
    """A TSDF voxel-block grid (Open3D tensor API) that keyframe RGB-D images are integrated into."""

    def __init__(self, voxel: float, truncation_voxels: float, K: np.ndarray, width: int, height: int,
                 expected_blocks: int = 20000):
        import open3d as o3d
        import open3d.core as o3c

        self._o3d, self._o3c = o3d, o3c
        self.voxel = float(voxel)
        self.trunc = float(truncation_voxels) * self.voxel
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=(1, 1, 3), voxel_size=self.voxel, block_resolution=8,
            block_count=int(max(expected_blocks, 1000)), device=o3c.Device("CPU:0"))
        self.K = o3c.Tensor(np.asarray(K, float), o3c.float64)
        self.width, self.height = int(width), int(height)
        self.integrated = 0

    def integrate(self, colour_bgr: np.ndarray, depth: np.ndarray, T_map_cam: np.ndarray, depth_scale: float,
                  max_depth: float, truncation: float | None = None) -> None:
        """Add one view: colour [h,w,3] BGR uint8, depth [h,w] (NaN = none, camera units), camera-to-map pose.

        ``truncation`` (map units): this view's TSDF truncation distance, if wider than the
        volume's (``truncation_voxels``): a depth map whose depth steps are coarser than the
        voxels must be fused over its own uncertainty (see ``sweep_truncation``).
        """
        o3d, o3c = self._o3d, self._o3c
        d = np.ascontiguousarray(np.where(np.isfinite(depth), depth * depth_scale, 0.0), np.float32)
        if not np.any(d > 0):
            return
        rgb = np.ascontiguousarray(colour_bgr[:, :, ::-1], np.float32) / np.float32(255.0)
        dimg = o3d.t.geometry.Image(o3c.Tensor(d))
        cimg = o3d.t.geometry.Image(o3c.Tensor(rgb))
        ext = o3c.Tensor(np.linalg.inv(T_map_cam), o3c.float64)
        trunc = float(max_depth * depth_scale)
        mult = max(self.trunc, float(truncation or 0.0)) / self.voxel
        blocks = self.grid.compute_unique_block_coordinates(dimg, self.K, ext, 1.0, trunc, mult)
        self.grid.integrate(blocks, dimg, cimg, self.K, self.K, ext, 1.0, trunc, mult)
        self.integrated += 1

    def mesh(self, min_weight: float, min_component_triangles: int):
        """Marching-cubes mesh where at least ``min_weight`` views agree, small floating pieces removed
        (a legacy open3d TriangleMesh with vertex colours and normals)."""
        m = self.grid.extract_triangle_mesh(weight_threshold=float(min_weight)).to_legacy()
        if len(m.triangles) == 0:
            return m
        m.remove_triangles_by_mask(small_pieces(np.asarray(m.triangles), len(m.vertices), int(min_component_triangles)))
        m.remove_unreferenced_vertices()
        m.remove_degenerate_triangles()
        m.compute_vertex_normals()
        # the TSDF's colour average can overshoot 1 by rounding; keep colours in 0..1
        m.vertex_colors = self._o3d.utility.Vector3dVector(np.clip(np.asarray(m.vertex_colors), 0.0, 1.0))
        return m


def small_pieces(triangles: np.ndarray, n_vertices: int, min_triangles: int) -> np.ndarray:
    """Mask of the triangles in connected pieces (sharing vertices) of fewer than ``min_triangles``.

    scipy's connected components on the vertex graph: 1.2 s CPU for a 2.6 M-triangle survey mesh,
    where open3d's ``cluster_connected_triangles`` (edge adjacency) took 22.7 s.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    T = np.asarray(triangles, np.int64)
    edges = coo_matrix((np.ones(2 * len(T), np.int8), (np.concatenate([T[:, 0], T[:, 1]]),
                                                        np.concatenate([T[:, 1], T[:, 2]]))),
                       shape=(n_vertices, n_vertices))
    n, label = connected_components(edges, directed=False)
    piece = label[T[:, 0]]
    return np.bincount(piece, minlength=n)[piece] < min_triangles
