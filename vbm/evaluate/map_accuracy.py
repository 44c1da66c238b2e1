"""Map accuracy: distance of every (aligned) map point to a reference surface.

The map lives in the estimate's world frame; the trajectory's Sim(3) alignment brings it into
the ground-truth frame. Distances are point-to-triangle for a mesh (open3d's
``RaycastingScene.compute_distance``: exact unsigned distance) or point-to-nearest-point for a
reference point cloud (a KD-tree; this over-estimates by up to half the cloud's spacing).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vbm.errors import DataError, InputError


@dataclass
class MapAccuracy:
    """Per-point distances (m) of one map file and their statistics."""

    name: str                 # e.g. "map.ply"
    path: str
    points: np.ndarray        # [N,3] aligned points (ground-truth frame)
    distance: np.ndarray      # [N] metres
    within_threshold_m: float
    percentile: float
    reference_kind: str       # "mesh" or "point cloud"

    def summary(self) -> dict[str, float]:
        """mean, rmse, median, pNN, max (m), fraction within the threshold, n."""
        d = self.distance
        if len(d) == 0:
            return {"n": 0}
        return {"n": int(len(d)), "mean": float(np.mean(d)), "rmse": float(np.sqrt(np.mean(d * d))),
                "median": float(np.median(d)), f"p{self.percentile:g}": float(np.percentile(d, self.percentile)),
                "max": float(np.max(d)),
                "within": float(np.mean(d <= self.within_threshold_m))}


class ReferenceSurface:
    """A reference mesh or point cloud that answers unsigned point distances, vectorised."""

    def __init__(self, path: str | Path):
        from vbm.io.ply import read_point_cloud, read_triangle_mesh

        self.path = Path(path)
        self._scene = None
        self._tree = None
        mesh = None
        if self.path.suffix.lower() == ".ply":
            # vbm's PLY parser refuses a truncated file or faces naming missing vertices, so a
            # damaged mesh never passes as its vertex cloud; a PLY without faces is a point cloud
            mesh = read_triangle_mesh(self.path)
        else:
            try:
                mesh = read_triangle_mesh(self.path)
            except InputError:
                if not self.path.is_file():
                    raise
        if mesh is not None and len(mesh.triangles) > 0:
            import open3d as o3d

            self.kind = "mesh"
            # open3d's scene is float32: centre the mesh so georeferenced (UTM-sized) coordinates
            # keep sub-millimetre precision
            verts = np.asarray(mesh.vertices, dtype=float)
            self._centre = verts.mean(axis=0)
            tmesh = o3d.t.geometry.TriangleMesh(
                o3d.core.Tensor((verts - self._centre).astype(np.float32)),
                o3d.core.Tensor(np.asarray(mesh.triangles, dtype=np.int32)))
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(tmesh)
            self._scene = scene
        else:
            from scipy.spatial import cKDTree

            xyz = read_point_cloud(self.path)[0] if mesh is None else np.asarray(mesh.vertices)
            if len(xyz) == 0:
                raise InputError("the reference surface has no points or triangles", path=self.path)
            self.kind = "point cloud"
            self._tree = cKDTree(xyz)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) of points [N,3] to the surface."""
        P = np.asarray(points, dtype=float)
        if len(P) == 0:
            return np.zeros(0)
        if self._scene is not None:
            import open3d as o3d

            q = np.ascontiguousarray(P - self._centre, dtype=np.float32)
            return self._scene.compute_distance(o3d.core.Tensor(q)).numpy().astype(float)
        return self._tree.query(P, k=1, workers=-1)[0]


def map_points(map_path: str | Path) -> tuple[np.ndarray, str]:
    """The points of a map file and what they are: a cloud's points, or for a mesh (mesh.ply of
    ``vbm map``) points sampled uniformly over its surface (area-weighted, a fixed seed), so that
    the whole surface is measured rather than its vertices."""
    from vbm.io.ply import read_point_cloud, read_triangle_mesh

    map_path = Path(map_path)
    mesh = None
    try:
        mesh = read_triangle_mesh(map_path)
    except InputError:
        mesh = None
    if mesh is not None and len(mesh.triangles) > 0:
        import open3d as o3d

        o3d.utility.random.seed(0)
        n = max(len(mesh.vertices), 100_000)
        return np.asarray(mesh.sample_points_uniformly(number_of_points=n).points), "mesh surface samples"
    return read_point_cloud(map_path)[0], "points"


def map_frame(map_path: str | Path) -> str:
    """The frame a map file is in: "markers" for a ``vbm map`` product made in the markers' frame
    (its map.json says so), else "run" (the tracker's frame, which the trajectory alignment maps)."""
    import json

    mj = Path(map_path).with_name("map.json")
    if mj.is_file():
        try:
            return str(json.loads(mj.read_text()).get("frame", {}).get("name", "run"))
        except (json.JSONDecodeError, AttributeError):
            return "run"
    return "run"


def map_accuracy(map_path: str | Path, surface: ReferenceSurface, transform,
                 within_threshold_m: float = 0.01, percentile: float = 95.0) -> MapAccuracy:
    """Distances of a map's points to ``surface``: map.ply / dense.ply points, mesh.ply surface samples.

    Points in the run's frame are mapped by ``transform`` (the trajectory's Alignment); a
    ``vbm map`` product already in the markers' frame is compared as it is.
    """
    map_path = Path(map_path)
    xyz, _kind = map_points(map_path)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if len(xyz) == 0:
        raise DataError("the map has no points to compare with the reference surface", path=map_path)
    P = xyz if map_frame(map_path) == "markers" else transform.apply_points(xyz)
    d = surface.distance(P)
    return MapAccuracy(map_path.name, str(map_path), P, d, float(within_threshold_m), float(percentile),
                       surface.kind)
