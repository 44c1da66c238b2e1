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


class DenseMosaic:
    """A dense seabed mosaic (beyond the paper): at each model update the left image under the
    model grid is warped onto the map plane by the homography pixel → Σ_W (x, y) fitted to the
    model's own points (exact for a pinhole camera and a flat seabed). The canvas grows as needed,
    up to ``max_side_px``; past that, further tiles are dropped and ``truncated`` is set.
    """

    def __init__(self, resolution_m: float, max_side_px: int = 8000, grow_px: int = 512):
        self.R = float(resolution_m)
        self.max_side = int(max_side_px)
        self.grow = int(grow_px)
        self.canvas: np.ndarray | None = None
        self.origin = np.zeros(2)      # world (x, y) of canvas pixel (0, 0)
        self.truncated = False
        self.painted: np.ndarray | None = None
        self._painted_origin = np.zeros(2)

    def _ensure(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        R = self.R
        if self.canvas is None:
            self.origin = lo - self.grow * R
            size = np.ceil((hi - lo) / R).astype(int) + 2 * self.grow
            if np.any(size > self.max_side):
                self.truncated = True
                return False
            self.canvas = np.zeros((size[1], size[0], 3), np.uint8)
            return True
        h, w = self.canvas.shape[:2]
        pad_lo = np.maximum(0, np.ceil((self.origin - lo) / R).astype(int))
        pad_hi = np.maximum(0, np.ceil((hi - (self.origin + R * np.array([w, h]))) / R).astype(int))
        if not (pad_lo.any() or pad_hi.any()):
            return True
        pad_lo = np.where(pad_lo > 0, pad_lo + self.grow, 0)
        pad_hi = np.where(pad_hi > 0, pad_hi + self.grow, 0)
        if w + pad_lo[0] + pad_hi[0] > self.max_side or h + pad_lo[1] + pad_hi[1] > self.max_side:
            self.truncated = True
            return False
        self.canvas = np.pad(self.canvas, ((pad_lo[1], pad_hi[1]), (pad_lo[0], pad_hi[0]), (0, 0)))
        self.origin = self.origin - R * pad_lo
        return True

    def add(self, image_bgr: np.ndarray, pixels: np.ndarray, xy_world: np.ndarray) -> None:
        """Paint the image region spanned by ``pixels`` [N,2], whose seabed points are ``xy_world`` [N,2]."""
        import cv2

        x0, y0 = np.floor(pixels.min(axis=0)).astype(int)
        x1, y1 = np.ceil(pixels.max(axis=0)).astype(int) + 1
        crop = image_bgr[max(y0, 0):y1, max(x0, 0):x1]
        if crop.size == 0 or len(pixels) < 4:
            return
        H, _ = cv2.findHomography((pixels - [max(x0, 0), max(y0, 0)]).astype(np.float64),
                                  xy_world.astype(np.float64), 0)
        if H is None:
            return
        ch, cw = crop.shape[:2]
        corners = cv2.perspectiveTransform(np.array([[[0, 0], [cw, 0], [cw, ch], [0, ch]]], np.float64), H)[0]
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        if not self._ensure(lo, hi):
            return
        # world → this tile of the canvas
        bx0, by0 = np.floor((lo - self.origin) / self.R).astype(int)
        bx1, by1 = np.ceil((hi - self.origin) / self.R).astype(int) + 1
        S = np.array([[1 / self.R, 0, -self.origin[0] / self.R - bx0],
                      [0, 1 / self.R, -self.origin[1] / self.R - by0], [0, 0, 1]])
        Hm = S @ H
        size = (int(bx1 - bx0), int(by1 - by0))
        tile = cv2.warpPerspective(crop, Hm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # the mask is shrunk by a pixel so the interpolated rim of the crop never paints a seam
        mask = cv2.warpPerspective(np.full(crop.shape[:2], 255, np.uint8), Hm, size, flags=cv2.INTER_NEAREST)
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8))
        region = self.canvas[by0:by1, bx0:bx1]
        m = mask[:region.shape[0], :region.shape[1]] > 0
        region[m] = tile[:region.shape[0], :region.shape[1]][m]
        if self.painted is None:
            self.painted = np.zeros(self.canvas.shape[:2], bool)
        if self.painted.shape != self.canvas.shape[:2]:  # the canvas grew: grow the painted mask with it
            old = self.painted
            self.painted = np.zeros(self.canvas.shape[:2], bool)
            off = np.round((self._painted_origin - self.origin) / self.R).astype(int)
            self.painted[off[1]:off[1] + old.shape[0], off[0]:off[0] + old.shape[1]] = old
        self._painted_origin = self.origin.copy()
        self.painted[by0:by1, bx0:bx1][m] = True

    def image(self, margin_px: int = 20) -> tuple[np.ndarray, np.ndarray] | None:
        """(the painted part of the canvas with a ``margin_px`` border, world (x, y) of its pixel (0, 0))."""
        if self.canvas is None or self.painted is None or not self.painted.any():
            return None
        ys, xs = np.nonzero(self.painted)
        x0, y0 = max(xs.min() - margin_px, 0), max(ys.min() - margin_px, 0)
        x1, y1 = xs.max() + margin_px + 1, ys.max() + margin_px + 1
        return self.canvas[y0:y1, x0:x1], self.origin + self.R * np.array([x0, y0])
