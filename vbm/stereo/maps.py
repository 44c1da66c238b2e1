"""The maps of RT-3DP: the 2D seabed mosaic of eq. 6–7 and the coloured 3D map of the models.

Each model update adds its evaluation points, placed in the world Σ_W by the pose chain
(eq. 5). Eq. 6 maps a point at pixel offset (u, v) from the image centre to the seabed as
(ẑ η/f)(u, v) rotated by ᵂR_n and shifted by (x̂, ŷ), scaled by 1/R_map; we take the same point
from the exact back-projection (which equals eq. 6–7 for an undistorted camera looking straight
down, and stays right for toed-in, distorted lenses) and splat it over its footprint e·ẑ/f so
the mosaic has no gaps between evaluation points.
"""
from __future__ import annotations

import numpy as np

from vbm.errors import DataError


class ModelMap:
    """Evaluation points of every model update in Σ_W: positions, colours, and how long each model was tracked."""

    def __init__(self) -> None:
        self._xyz: list[np.ndarray] = []
        self._bgr: list[np.ndarray] = []
        self._footprint: list[float] = []
        self._obs: list[int] = []
        self._fit: list[float] = []
        self.pixels: list[np.ndarray] = []   # left-image pixels of each model's points

    @property
    def sizes(self) -> list[int]:
        return [len(x) for x in self._xyz]

    def add(self, xyz_world: np.ndarray, bgr: np.ndarray, footprint_m: float, pixels: np.ndarray | None = None) -> None:
        """Add one model's points [N,3] (in Σ_W) with their BGR colours, ground footprint (m), left pixels [N,2]."""
        self._xyz.append(np.asarray(xyz_world, dtype=float))
        self.pixels.append(np.zeros((len(xyz_world), 2)) if pixels is None else np.asarray(pixels, dtype=float))
        self._bgr.append(np.asarray(bgr, dtype=np.uint8))
        self._footprint.append(float(footprint_m))
        self._obs.append(0)
        self._fit.append(0.0)

    def observe(self, fitness: float) -> None:
        """One more frame tracked against the latest model, with its best fitness."""
        if self._obs:
            self._obs[-1] += 1
            self._fit[-1] += float(fitness)

    def __len__(self) -> int:
        return int(sum(len(x) for x in self._xyz))

    @property
    def n_models(self) -> int:
        return len(self._xyz)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(xyz[N,3] Σ_W, rgb[N,3] uint8, observations[N], mean fitness[N])."""
        if not self._xyz:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32), np.zeros(0)
        xyz = np.concatenate(self._xyz)
        rgb = np.concatenate(self._bgr)[:, ::-1]
        sizes = [len(x) for x in self._xyz]
        obs = np.repeat(np.array(self._obs, dtype=np.int32), sizes)
        fit = np.repeat(np.array([f / max(o, 1) for f, o in zip(self._fit, self._obs)]), sizes)
        return xyz, np.ascontiguousarray(rgb), obs, fit

    def mosaic(self, resolution_m: float, margin_px: int = 10, max_side_px: int = 8000) -> tuple[np.ndarray, np.ndarray]:
        """The 2D map image (BGR uint8, x right, y down as Σ_W's x, y) and its origin (world x, y of pixel 0, 0).

        Later models paint over earlier ones (the map is updated, eq. 6); unpainted cells are black.
        """
        if not self._xyz:
            raise DataError("no model was made, so there is no map", field="map2d")
        R = float(resolution_m)
        allxy = np.concatenate([x[:, :2] for x in self._xyz])
        half = max(self._footprint) / 2.0
        lo = allxy.min(axis=0) - half - margin_px * R
        hi = allxy.max(axis=0) + half + margin_px * R
        size = np.ceil((hi - lo) / R).astype(int) + 1
        if np.any(size > max_side_px):
            R = float(np.max((hi - lo) / (max_side_px - 1)))
            size = np.ceil((hi - lo) / R).astype(int) + 1
        img = np.zeros((size[1], size[0], 3), np.uint8)
        for xyz, bgr, fp in zip(self._xyz, self._bgr, self._footprint):
            ij = np.floor((xyz[:, :2] - lo) / R).astype(int)   # eq. 6: (1/R_map)(...)
            r = max(0, int(np.ceil(fp / R / 2.0)) - 1)
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    x = np.clip(ij[:, 0] + dx, 0, size[0] - 1)
                    y = np.clip(ij[:, 1] + dy, 0, size[1] - 1)
                    img[y, x] = bgr
        return img, lo
