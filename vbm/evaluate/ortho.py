"""Registration of an orthomosaic against a reference orthophoto (both GeoTIFF-style, one frame).

The reference is resampled onto the orthomosaic's grid through the two rasters' georeferencing;
both are turned into high-passed grey images (colour and lighting differ — the mosaic was seen
through water, the reference is albedo) and compared tile by tile with phase correlation
(``cv2.phaseCorrelate``, sub-pixel). The offsets, in orthomosaic pixels, say how far each part
of the mosaic is from where it should be.

A tile counts only when its peak is stronger than unrelated texture gives: phase correlation of
two independent 64-px tiles of blurred noise (high-passed like these, 2,000 pairs per blur of
0.7 / 1.5 / 3 px) peaks at a response of up to 0.35–0.40 (99.9th percentile 0.28–0.37), while a
true match at a signal-to-noise ratio of 1 stays above 0.78 (1st percentile). Below
``min_response`` (0.4) a tile is counted as unmatched, not averaged: sample_data's demo had one
gravel tile at response 0.16 whose noise peak (15.6 px) took the RMS over 35 tiles from 0.75 to
2.7 px, while every other tile was above 0.66.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vbm.errors import DataError


@dataclass
class OrthoRegistration:
    """Per-tile offsets (px of the orthomosaic, estimate − reference) and their statistics."""

    gsd: float
    offsets: np.ndarray       # [T,2] (dx, dy) px
    responses: np.ndarray     # [T] phase-correlation peak strength
    centres: np.ndarray       # [T,2] tile centres (col, row)
    unmatched: int = 0        # textured, valid tiles whose peak is no stronger than unrelated texture's

    def summary(self) -> dict[str, float]:
        if len(self.offsets) == 0:
            return {"tiles": 0, "unmatched_tiles": self.unmatched}
        r = np.linalg.norm(self.offsets, axis=1)
        med = np.median(self.offsets, axis=0)
        return {"tiles": int(len(r)), "rms_px": float(np.sqrt(np.mean(r ** 2))), "median_px": float(np.median(r)),
                "p90_px": float(np.percentile(r, 90)), "median_dx_px": float(med[0]), "median_dy_px": float(med[1]),
                "rms_m": float(np.sqrt(np.mean(r ** 2)) * self.gsd), "gsd_m": self.gsd,
                "unmatched_tiles": self.unmatched}


def _highpass(grey: np.ndarray, sigma: float) -> np.ndarray:
    g = grey.astype(np.float32)
    return g - cv2.GaussianBlur(g, (0, 0), sigma)


def register_orthophoto(estimate: str | Path, reference: str | Path, tile_px: int = 64,
                        min_valid: float = 0.95, min_response: float = 0.4) -> OrthoRegistration:
    """Offsets of ``estimate`` (ortho.tif of vbm map) against ``reference`` (orthophoto.tif of vbm simulate)."""
    from vbm.io.raster import read_geotiff

    est, ge = read_geotiff(estimate)
    ref, gr = read_geotiff(reference)
    if est.ndim != 3 or ref.ndim != 3:
        raise DataError("expected RGB(A) orthophotos", path=estimate)
    valid = est[:, :, 3] > 0 if est.shape[2] == 4 else np.ones(est.shape[:2], bool)
    xs, ys = ge.centres()
    X, Y = np.meshgrid(xs, ys)
    cr, rr = gr.pixel_of(X, Y)
    ref_on = cv2.remap(ref[:, :, :3], cr.astype(np.float32), rr.astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    inside = (cr >= 0) & (cr <= gr.width - 1) & (rr >= 0) & (rr <= gr.height - 1)
    valid &= inside
    ge_grey = cv2.cvtColor(np.ascontiguousarray(est[:, :, :3]), cv2.COLOR_RGB2GRAY)
    gr_grey = cv2.cvtColor(np.ascontiguousarray(ref_on), cv2.COLOR_RGB2GRAY)
    a, b = _highpass(ge_grey, 4.0), _highpass(gr_grey, 4.0)
    win = cv2.createHanningWindow((tile_px, tile_px), cv2.CV_32F)
    offs, resp, cents = [], [], []
    unmatched = 0
    H, W = valid.shape
    for r0 in range(0, H - tile_px + 1, tile_px // 2):
        for c0 in range(0, W - tile_px + 1, tile_px // 2):
            v = valid[r0:r0 + tile_px, c0:c0 + tile_px]
            if v.mean() < min_valid:
                continue
            ta = np.ascontiguousarray(a[r0:r0 + tile_px, c0:c0 + tile_px])
            tb = np.ascontiguousarray(b[r0:r0 + tile_px, c0:c0 + tile_px])
            if ta.std() < 1.0 or tb.std() < 1.0:
                continue
            # phaseCorrelate(ref, est) gives the shift that moves ref onto est: est ≈ ref shifted by (dx, dy)
            (dx, dy), response = cv2.phaseCorrelate(tb, ta, win)
            if response < min_response:
                unmatched += 1
                continue
            offs.append((dx, dy))
            resp.append(response)
            cents.append((c0 + tile_px / 2, r0 + tile_px / 2))
    return OrthoRegistration(ge.gsd, np.array(offs).reshape(-1, 2), np.array(resp), np.array(cents).reshape(-1, 2),
                           unmatched)
