"""Holes of the DEM and orthomosaic closed: heights interpolated, colours taken from the keyframes.

Plane-sweep stereo finds no depth on uniform patches (a fiducial's white border, a painted
disc, bare sand in flat light), so the fused surface, and the rasters draped from it, have
holes there. Photogrammetry packages close such holes in the mesh and texture them from the
images; a user of an orthomosaic expects the same. Here, on the rasters:

- a hole is a region of unmapped pixels that mapped pixels enclose (it does not reach the
  raster's border, so the map's outer edge is not extrapolated), no larger than
  ``max_hole_fraction`` of the mapped area, whose rim is smooth (a hole beside a block or a
  boulder, with a step in its rim, is left: interpolation cannot restore a wall);
- its heights are interpolated from its rim (OpenCV's Navier-Stokes inpainting of the
  float height raster: smooth, exact at the rim);
- its colours come from the images: each filled pixel's surface point is projected into the
  keyframes (the depth images' virtual pinhole) and the keyframe that sees it most nearly
  straight down its ground normal gives the colour (bilinear), so a marker or a patch of
  sand looks as it was filmed, not smeared. A filled pixel that no keyframe sees stays a hole.

The filled pixels are counted in map.json; rugosity and the DEM statistics use the measured
heights only (an interpolated patch is flat by construction).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import cv2
import numpy as np

from vbm.dense.ground import GroundFrame
from vbm.io.raster import RasterGrid


# A rim's height spread below this many GSD is the DEM's own noise (plane-sweep depth steps are
# about a GSD at the keyframes' baselines), not a step
RIM_NOISE_GSD = 4.0


@dataclass
class FilledRasters:
    """Heights and colours with the enclosed holes closed, and which pixels were filled."""

    height: np.ndarray          # [H,W] float32, NaN where still unmapped
    rgb: np.ndarray | None      # [H,W,3] uint8
    filled: np.ndarray          # [H,W] bool: interpolated height and image colour
    counts: dict[str, int]      # enclosed holes found, and those too large or not smooth enough to fill

    def summary(self) -> dict[str, float | int]:
        mapped = int(np.isfinite(self.height).sum())
        return {"filled_pixels": int(self.filled.sum()), **self.counts,
                "filled_fraction": float(self.filled.sum() / mapped) if mapped else 0.0}


def enclosed_holes(height: np.ndarray, gsd: float, max_fraction: float, max_rim_slope: float
                   ) -> tuple[np.ndarray, dict[str, int]]:
    """Unmapped pixels [H,W] bool of the holes to fill, and counts of the holes found and skipped.

    A hole is filled when mapped pixels enclose it, it is ≤ max_fraction of the mapped area and
    its rim is smooth: the rim's height spread (5-95 %) ≤ max_rim_slope × the hole's equivalent
    diameter (or RIM_NOISE_GSD, for small holes). A hole beside a boulder or a marker block has the block's top on one side of its rim
    and the seabed on the other: a step that no interpolation from the rim can restore.
    """
    mapped = np.isfinite(height)
    empty = (~mapped).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(empty, connectivity=4)
    H, W = mapped.shape
    limit = max_fraction * float(mapped.sum())
    keep = np.zeros(n, bool)
    counts = {"holes": 0, "holes_too_large": 0, "holes_not_smooth": 0}
    cross = np.ones((3, 3), np.uint8)
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if x == 0 or y == 0 or x + w == W or y + h == H:
            continue   # reaches the border: outside the map
        counts["holes"] += 1
        if area > limit:
            counts["holes_too_large"] += 1
            continue
        win = (slice(y - 1, y + h + 1), slice(x - 1, x + w + 1))   # inside the raster: the hole is enclosed
        hole = labels[win] == k
        rim = cv2.dilate(hole.astype(np.uint8), cross).astype(bool) & ~hole & mapped[win]
        z = height[win][rim]
        lo, hi = np.percentile(z, [5, 95]) if len(z) else (0.0, np.inf)
        # the spread allowed: the slope over the hole, or the DEM's noise of a few GSD (small holes)
        if hi - lo > max(max_rim_slope * 2.0 * np.sqrt(area / np.pi), RIM_NOISE_GSD) * gsd:
            counts["holes_not_smooth"] += 1
            continue
        keep[k] = True
    return keep[labels], counts


def interpolate_heights(height: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """``height`` with ``holes`` interpolated from their rims (float32 Navier-Stokes inpainting)."""
    out = height.astype(np.float32, copy=True)
    if not holes.any():
        return out
    finite = np.isfinite(out)
    base = float(np.nanmedian(out[finite]))
    work = np.where(finite, out - base, 0.0).astype(np.float32)
    # inpaint fills the masked pixels only; the rest of the raster is its input unchanged
    radius = 3
    filled = cv2.inpaint(work, (holes | ~finite).astype(np.uint8), radius, cv2.INPAINT_NS)
    out[holes] = filled[holes] + base
    return out


def colour_from_keyframes(points_map: np.ndarray, normal_map: np.ndarray,
                          views: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Colours [N,3] RGB uint8 of map points from the views that see them most nearly along ``normal_map``.

    ``views`` yields (BGR image [h,w,3] in the pinhole K, K, camera-to-map pose T_mc, valid [h,w]);
    returns the colours and a [N] bool of points some view saw.
    """
    P = np.asarray(points_map, float)
    best = np.full(len(P), -np.inf)
    rgb = np.zeros((len(P), 3), np.uint8)
    for image, K, T_mc, valid in views:
        R, t = T_mc[:3, :3], T_mc[:3, 3]
        Xc = (P - t) @ R          # map -> camera: R^T (P - t)
        z = Xc[:, 2]
        front = z > 1e-9
        u = K[0, 0] * Xc[:, 0] / np.where(front, z, 1.0) + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / np.where(front, z, 1.0) + K[1, 2]
        h, w = image.shape[:2]
        inside = front & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
        ui = np.clip(np.round(u), 0, w - 1).astype(int)
        vi = np.clip(np.round(v), 0, h - 1).astype(int)
        inside &= valid[vi, ui]
        # cosine between the viewing ray (point -> camera) and the ground normal: 1 = straight down
        ray = t - P
        cos = (ray @ normal_map) / np.maximum(np.linalg.norm(ray, axis=1), 1e-12)
        better = inside & (cos > best)
        if not better.any():
            continue
        idx = np.nonzero(better)[0]
        samp = cv2.remap(image, u[idx].astype(np.float32).reshape(-1, 1), v[idx].astype(np.float32).reshape(-1, 1),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 3)
        rgb[idx] = samp[:, ::-1]
        best[idx] = cos[idx]
    return rgb, np.isfinite(best)


def fill_holes(height: np.ndarray, rgb: np.ndarray | None, grid: RasterGrid, ground: GroundFrame,
               views_factory: Callable[[], Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]],
               max_hole_fraction: float, max_rim_slope: float) -> FilledRasters:
    """Close the enclosed holes of the draped rasters (see the module docstring).

    ``views_factory()`` returns the ``views`` iterable of ``colour_from_keyframes`` (it decodes the
    keyframes again, so it is called only when there is a hole to colour).
    """
    mapped = np.isfinite(height)
    holes, counts = enclosed_holes(height, grid.gsd, max_hole_fraction, max_rim_slope)
    if not holes.any() or rgb is None:
        return FilledRasters(height, rgb, np.zeros_like(mapped), counts)
    full = interpolate_heights(height, holes)
    rows, cols = np.nonzero(holes)
    xs, ys = grid.centres()
    G = np.stack([xs[cols], ys[rows], full[rows, cols].astype(float)], axis=1)
    P_map = ground.to_map(G)
    colours, seen = colour_from_keyframes(P_map, ground.R[2], views_factory())
    out_h = height.astype(np.float32, copy=True)
    out_rgb = rgb.copy()
    r, c = rows[seen], cols[seen]
    out_h[r, c] = full[r, c]
    out_rgb[r, c] = colours[seen]
    filled = np.zeros_like(mapped)
    filled[r, c] = True
    return FilledRasters(out_h, out_rgb, filled, counts)
