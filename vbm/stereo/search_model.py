"""The RT-3DP search model: a grid of evaluation points around the left image centre (seed 000 §2, eq. 6).

Point (i, j) sits at pixel offset (−120 + i·e1, −110 + j·e2) from the left image centre, carries
the hue and brightness of the left image there, and is back-projected along its left-camera ray
onto the seabed plane z_H = ẑ (the current depth estimate, in the rig frame Σ_H). The model is
regenerated from the current frame at every model update, as in the paper.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vbm.errors import ConfigError, DataError
from vbm.stereo import fitness as fit
from vbm.stereo.rig_frame import RigGeometry


@dataclass
class SearchModel:
    """Model points in Σ_H of the model frame, their colours, and how to move them to another depth."""

    frame: int              # index of the frame the model was taken from
    depth: float            # ẑ, metres along z_H
    offsets: np.ndarray     # [N,2] pixel offsets from the image centre (eq. 6's −120 + i e1, −110 + j e2)
    pixels: np.ndarray      # [N,2] left-image pixels
    A: np.ndarray           # [N,3] points = A + B·ẑ in Σ_H (left rays met by the plane z_H = ẑ)
    B: np.ndarray
    hue: np.ndarray         # [N] 0..256 circular
    bright: np.ndarray      # [N] 0..255
    hue_weight: np.ndarray  # [N] 1 where saturated enough for hue to mean something, else 0
    bgr: np.ndarray         # [N,3] uint8, for the maps
    point_depth: np.ndarray | None = None  # [N] per-point z_H from the stereo plane sweep (None: all at ẑ)

    @property
    def points(self) -> np.ndarray:
        """[N,3] model points in Σ_H(m): at their own stereo depths if measured, else on the plane z_H = ẑ."""
        d = self.depth if self.point_depth is None else self.point_depth[:, None]
        return np.ascontiguousarray(self.A + self.B * d)

    def at_depth(self, depth: float, point_depth: np.ndarray | None = None) -> "SearchModel":
        """The same model placed at another depth (and optionally per-point depths)."""
        return SearchModel(self.frame, float(depth), self.offsets, self.pixels, self.A, self.B, self.hue,
                           self.bright, self.hue_weight, self.bgr, point_depth)

    def __len__(self) -> int:
        return len(self.hue)


def grid_offsets(cfg: dict) -> np.ndarray:
    """Pixel offsets [N,2] of the evaluation grid: x from x_min to x_max step e1, y likewise with e2."""
    x0, x1 = float(cfg["x_min_px"]), float(cfg["x_max_px"])
    y0, y1 = float(cfg["y_min_px"]), float(cfg["y_max_px"])
    e1, e2 = float(cfg["e1_px"]), float(cfg["e2_px"])
    if e1 <= 0 or e2 <= 0:
        raise ConfigError("expected positive grid steps", field="search_model.e1_px")
    if x1 < x0 or y1 < y0:
        raise ConfigError("expected min <= max", field="search_model.x_min_px")
    xs = x0 + e1 * np.arange(int(np.floor((x1 - x0) / e1 + 1e-9)) + 1)
    ys = y0 + e2 * np.arange(int(np.floor((y1 - y0) / e2 + 1e-9)) + 1)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def plane_rays(geo: RigGeometry, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, ok): points A + B·ẑ [N,3] in Σ_H where the left rays of ``pixels`` meet z_H = ẑ."""
    origins, dirs = geo.rig.left.unproject(pixels)
    o = origins @ geo.T_HL[:3, :3].T + geo.T_HL[:3, 3]
    d = dirs @ geo.T_HL[:3, :3].T
    ok = np.all(np.isfinite(d), axis=1) & (d[:, 2] > 1e-6)
    dz = np.where(ok, d[:, 2], 1.0)
    # X = o + s d with o_z + s d_z = ẑ  ⇒  X = (o − d o_z/d_z) + (d/d_z) ẑ
    B = d / dz[:, None]
    A = o - B * o[:, 2:3]
    return A, B, ok


def grid_median(offsets: np.ndarray, values: np.ndarray) -> np.ndarray:
    """3×3 median of ``values`` [N] over the evaluation grid (NaN ignored), to drop isolated outliers."""
    xs, xi = np.unique(offsets[:, 0], return_inverse=True)
    ys, yi = np.unique(offsets[:, 1], return_inverse=True)
    G = np.full((len(ys) + 2, len(xs) + 2), np.nan)
    G[yi + 1, xi + 1] = values
    stack = np.stack([G[1 + dy:G.shape[0] - 1 + dy, 1 + dx:G.shape[1] - 1 + dx]
                      for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(stack, axis=0)
    return med[yi, xi]


def build_search_model(images: fit.StereoImages, geo: RigGeometry, depth: float, frame: int,
                       cfg: dict) -> SearchModel:
    """A new search model from the left image of ``images`` at depth ẑ = ``depth`` (DataError if it is empty)."""
    offsets = grid_offsets(cfg)
    cam = geo.rig.left
    centre = np.array([(cam.width - 1) / 2.0, (cam.height - 1) / 2.0])
    pixels = centre + offsets
    inside = cam.in_image(pixels, margin=1.0)
    A, B, ok = plane_rays(geo, pixels)
    keep = inside & ok
    if keep.sum() < 4:
        raise DataError("the search model grid does not fit in the left image", field="search_model")
    offsets, pixels, A, B = offsets[keep], pixels[keep], A[keep], B[keep]
    n = len(pixels)
    hue = np.empty(n)
    bright = np.empty(n)
    sat = np.empty(n)
    local = pixels - images.left_origin  # the planes may cover only a ROI
    ok_all = True
    for i in range(n):  # n ≈ 500: cheap, and the same samplers the fitness uses
        hue[i], ok1 = fit.sample_hue(images.left_hue, local[i, 0], local[i, 1])
        bright[i], ok2 = fit.sample_bilinear(images.left_bright, local[i, 0], local[i, 1])
        sat[i], ok3 = fit.sample_bilinear(images.left_sat, local[i, 0], local[i, 1])
        ok_all &= ok1 and ok2 and ok3
    if not ok_all:
        raise ValueError("the left-image region of interest does not cover the search model grid")
    weight = (sat >= 255.0 * float(cfg["min_saturation"])).astype(float)  # the plane is 0..255
    ij = np.clip(np.rint(pixels).astype(int), 0, [cam.width - 1, cam.height - 1])
    bgr = images.left_bgr[ij[:, 1], ij[:, 0]].reshape(n, -1)
    if bgr.shape[1] == 1:
        bgr = np.repeat(bgr, 3, axis=1)
    return SearchModel(int(frame), float(depth), offsets, pixels, np.ascontiguousarray(A),
                       np.ascontiguousarray(B), hue, bright, weight, bgr[:, :3].astype(np.uint8))
