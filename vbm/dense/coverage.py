"""How much of the seabed the keyframes saw well lit the map covers (map.json ``coverage``).

A map's holes are not all failures: the vehicle's lights fall off into a dark corner, a housing
vignettes the rim, and nothing is expected there. What a user wants to know is how much of
what was *filmed well* has a height. So the raster cells are projected into every keyframe
(the depth images' virtual pinhole); a cell is in the *well-lit footprint* when ``min_views``
keyframes (2) see it at a pixel whose grey, blurred over ``blur_fraction`` of the image width, is at least
``lit_fraction`` of that image's 95th percentile. Coverage is the fraction of those cells with
a measured height (and with a height after hole filling). Cells without a height are projected
at a smooth fill of the heights around them (a hole's surface is near its rim's).

The footprint is sampled over the raster's extent *and* the keyframes' (seabed that was filmed
but not mapped at the map's edge counts against it), on the raster's pixels or every k-th of
them so that at most ``max_cells`` are taken (a fraction needs no more): the cost is one decode
of the keyframes and ``max_cells`` projections per keyframe.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import cv2
import numpy as np

from vbm.dense.ground import GroundFrame
from vbm.io.raster import RasterGrid

LIT_SUBSAMPLE = 4     # the well-lit masks are kept at this fraction of the depth images' size
FAR = 5.0             # a view's footprint reaches at most this many times its height above the seabed


@dataclass
class Coverage:
    """The well-lit footprint's cell count and the fractions of it mapped (on the sampled grid)."""

    step: int                 # raster pixels per sampled cell along each axis
    footprint_cells: int      # sampled cells some keyframe saw well lit
    measured_fraction: float  # ... of them with a measured height
    mapped_fraction: float    # ... with a height after hole filling
    outside_cells: int        # sampled cells with a height that no keyframe saw well lit
    footprint: np.ndarray     # bool [rows, cols] of the sampled cells in the footprint (raster cells every
                              # ``step``, extended beyond the raster as far as the views reach)
    rows: np.ndarray          # [rows] raster row of each sampled row (outside 0..H-1 beyond the raster)
    cols: np.ndarray          # [cols] raster column of each sampled column

    def at(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Whether raster pixels (row, col) lie in the footprint (their nearest sampled cell's answer)."""
        i = np.round((np.asarray(row) - self.rows[0]) / self.step).astype(int)
        j = np.round((np.asarray(col) - self.cols[0]) / self.step).astype(int)
        inside = (i >= 0) & (j >= 0) & (i < len(self.rows)) & (j < len(self.cols))   # beyond the sampling: no view
        return inside & self.footprint[np.clip(i, 0, len(self.rows) - 1), np.clip(j, 0, len(self.cols) - 1)]

    def to_dict(self) -> dict[str, float | int]:
        return {"footprint_cells": self.footprint_cells, "sample_step_px": self.step,
                "measured_fraction": self.measured_fraction, "mapped_fraction": self.mapped_fraction,
                "mapped_outside_footprint_cells": self.outside_cells}


def well_lit(colour_bgr: np.ndarray, valid: np.ndarray, blur_fraction: float = 0.02,
             lit_fraction: float = 0.25) -> np.ndarray:
    """[h,w] bool: valid pixels whose blurred grey is at least ``lit_fraction`` of the image's 95th percentile."""
    grey = cv2.cvtColor(colour_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    blur = cv2.GaussianBlur(grey, (0, 0), max(blur_fraction * grey.shape[1], 0.5))
    if not valid.any():
        return np.zeros_like(valid)
    return valid & (blur >= lit_fraction * np.percentile(blur[valid], 95))


def _surface_heights(height: np.ndarray) -> np.ndarray:
    """``height`` with its NaN cells given a smooth fill of the heights around them."""
    finite = np.isfinite(height)
    if not finite.any():
        return np.zeros_like(height, dtype=np.float32)
    sigma = max(3.0, 0.05 * max(height.shape))
    num = cv2.GaussianBlur(np.where(finite, height, 0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(finite.astype(np.float32), (0, 0), sigma)
    fill = np.where(den > 1e-3, num / np.maximum(den, 1e-6), np.nanmedian(height))
    return np.where(finite, height, fill).astype(np.float32)


def _ground_extent(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], ground: GroundFrame, z: float
                   ) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) in ground coordinates of the views' image corners on the plane at height ``z``.

    A corner ray that misses the plane, or meets it beyond ``FAR`` times the camera's height above
    it (an oblique view's horizon), is cut at that distance.
    """
    pts = []
    for K, T_mc, lit in views:
        h, w = lit.shape
        corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], float)
        d = (np.linalg.inv(K) @ corners.T).T @ T_mc[:3, :3].T @ ground.R.T   # ray directions, ground axes
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = ground.to_ground(T_mc[:3, 3][None])[0]
        height = abs(c[2] - z)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z - c[2]) / d[:, 2]
        t = np.where(np.isfinite(t) & (t > 0), np.minimum(t, FAR * height), FAR * height)
        pts.append(c[None, :2] + t[:, None] * d[:, :2])
    P = np.concatenate(pts)
    return float(P[:, 0].min()), float(P[:, 0].max()), float(P[:, 1].min()), float(P[:, 1].max())


def footprint_coverage(measured: np.ndarray, mapped: np.ndarray, grid: RasterGrid, ground: GroundFrame,
                       views: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                       max_cells: int = 250_000, blur_fraction: float = 0.02,
                       lit_fraction: float = 0.25, min_views: int = 2) -> Coverage:
    """Coverage of the keyframes' well-lit footprint (see the module docstring).

    ``measured`` / ``mapped``: [H,W] heights on ``grid`` (NaN = none) before and after hole
    filling; ``views`` yields (BGR image in the pinhole K, K, camera-to-map pose T_mc, valid
    [h,w]), as ``vbm.dense.fill.colour_from_keyframes`` takes them. The footprint is sampled over
    the raster's extent and the views' own (seabed a view saw outside the map counts as
    uncovered), at the raster's pixel size or coarser (``max_cells``); a cell is in it when at
    least ``min_views`` keyframes saw it well lit (the fusion keeps a surface seen by at least
    ``fusion.min_weight`` keyframes: seabed one keyframe saw at the dive's ends is not expected).
    """
    # the views' well-lit masks, kept at 1/LIT_SUBSAMPLE of their size (a footprint needs no more)
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for image, K, T_mc, valid in views:
        lit = well_lit(image, valid, blur_fraction, lit_fraction)
        h, w = lit.shape
        small = cv2.resize(lit.astype(np.float32), (max(1, w // LIT_SUBSAMPLE), max(1, h // LIT_SUBSAMPLE)),
                           interpolation=cv2.INTER_AREA) >= 0.5
        Ks = np.diag([small.shape[1] / w, small.shape[0] / h, 1.0]) @ K
        kept.append((Ks, T_mc, small))
    full = _surface_heights(mapped)
    z_mid = float(np.median(full))
    xs, ys = grid.centres()
    x0, x1, y0, y1 = xs[0], xs[-1], ys[-1], ys[0]
    if kept:
        ex = _ground_extent(kept, ground, z_mid)
        x0, x1, y0, y1 = min(x0, ex[0]), max(x1, ex[1]), min(y0, ex[2]), max(y1, ex[3])
    g = grid.gsd
    step = max(1, int(np.ceil(np.sqrt((x1 - x0) * (y1 - y0) / (g * g) / float(max_cells)))))
    # sample points on the raster's own pixel centres (every step-th), extended beyond it as far as the views reach
    c_lo, c_hi = int(np.floor((x0 - xs[0]) / g)), int(np.ceil((x1 - xs[0]) / g))
    r_lo, r_hi = int(np.floor((ys[0] - y1) / g)), int(np.ceil((ys[0] - y0) / g))
    cols = np.arange(c_lo - c_lo % step + step // 2, c_hi + 1, step)
    rows = np.arange(r_lo - r_lo % step + step // 2, r_hi + 1, step)
    H, W = measured.shape
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    in_raster = (rr >= 0) & (cc >= 0) & (rr < H) & (cc < W)
    ri, ci = np.clip(rr, 0, H - 1), np.clip(cc, 0, W - 1)
    z = np.where(in_raster, full[ri, ci], z_mid)
    gx, gy = xs[0] + cc * g, ys[0] - rr * g
    P = ground.to_map(np.stack([gx.ravel(), gy.ravel(), z.ravel().astype(float)], axis=1))
    views_seeing = np.zeros(len(P), np.int32)
    for K, T_mc, lit in kept:
        h, w = lit.shape
        Xc = (P - T_mc[:3, 3]) @ T_mc[:3, :3]          # map -> camera: R^T (P - t)
        front = Xc[:, 2] > 1e-9
        zc = np.where(front, Xc[:, 2], 1.0)
        u = K[0, 0] * Xc[:, 0] / zc + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / zc + K[1, 2]
        inside = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        ui = np.clip(u.astype(int), 0, w - 1)
        vi = np.clip(v.astype(int), 0, h - 1)
        views_seeing += inside & lit[vi, ui]
    seen = (views_seeing >= max(1, int(min_views))).reshape(rr.shape)
    n = int(seen.sum())
    has_m = in_raster & np.isfinite(measured[ri, ci])
    has_d = in_raster & np.isfinite(mapped[ri, ci])
    return Coverage(step=step, footprint_cells=n,
                    measured_fraction=float((has_m & seen).sum() / n) if n else 0.0,
                    mapped_fraction=float((has_d & seen).sum() / n) if n else 0.0,
                    outside_cells=int((has_d & ~seen).sum()), footprint=seen,
                    rows=rows, cols=cols)
