"""Flat field: the radial brightness falloff (vignetting) measured on the video itself, removed before CLAHE.

Lenses lose light towards the rim (natural vignetting, cos⁴ of the chief-ray angle, plus the
housing's own: behind a flat port the lens sees its whole angle, so the corner of a port video is
darker than that of a bare lens of the same field of view), and an artificial light falls off
towards the rim too. The rim then holds less contrast for the same texture, and CLAHE's clip
limit bounds how far each tile is lifted, so the rim stays the weaker part of the image.

The falloff is estimated from the video: the per-pixel median over frames sampled from the start
(the scene moves under the camera, so its texture averages out while the falloff stays), and a
radial law log g(s) = c₀ + c₁ s + c₂ s² + c₃ s³ about the principal point, s = r² / r²_corner,
fitted to the log of that median by iteratively reweighted least squares (Huber-like weights, so
a bright rock or a dark patch that stayed in view does not bend it). The gain is 1 / the falloff
relative to the centre, clamped to [1, ``max_gain``] (the rim is brightened, never darkened, and
a fit on a near-still video cannot run away). It is applied to the 8-bit grey frame as a
multiply (saturating) before CLAHE and the clip measurement.

Opt-in (``frontend.flat_field.enabled``): on the housings survey (bench/track_accuracy.py
``--housings --flat-field``, 640x480, seeds 0 1 2, exact refraction) it removed the GoPro port's
seed-2 ATE gap (12.7 -> 4.4 mm) but cost the deep glass port (1-s RPE median 0.43 -> 0.49 %) and
the no-port video (0.34 -> 0.36 %), whose rims are as dark: CLAHE's tiles and the refinement's
locally normalised KLT image already absorb the falloff, and the gain lifts the rim's noise with
its texture. Kept for videos whose falloff is stronger than the survey's (corner 0.52 of the centre).
"""
from __future__ import annotations

from typing import Any

import numpy as np


def fit_radial_falloff(grays: list[np.ndarray], centre: tuple[float, float], degree: int = 3,
                       step: int = 4) -> np.ndarray | None:
    """Coefficients c₁..c_degree of log falloff(s) (log brightness relative to the centre), or None.

    ``grays``: grey frames (same size), ``centre``: principal point (px). None when fewer than 3
    frames or the median image is black (nothing to measure). ``step``: the median is taken on
    every ``step``-th pixel (the falloff is smooth; 640x480 at 4: 19k samples).
    """
    if len(grays) < 3:
        return None
    stack = np.stack([np.asarray(g)[::step, ::step] for g in grays]).astype(np.float32)
    med = np.median(stack, axis=0)
    if float(np.median(med)) < 8.0:     # a black video: quantisation, no falloff to measure
        return None
    h, w = med.shape
    yy, xx = np.mgrid[0:h, 0:w]
    # the sampled pixels' full-resolution centres (index * step: the first pixel of each block)
    cx, cy = centre
    H, W = np.asarray(grays[0]).shape[:2]
    r2c = max((cx - x0) ** 2 + (cy - y0) ** 2 for x0 in (0.0, W - 1.0) for y0 in (0.0, H - 1.0))
    s = (((xx * step - cx) ** 2 + (yy * step - cy) ** 2) / r2c).ravel()
    v = np.log(np.maximum(med.ravel(), 1.0))
    A = np.column_stack([s ** k for k in range(degree + 1)])
    wgt = np.ones_like(v)
    c = np.zeros(degree + 1)
    for _ in range(4):
        c = np.linalg.lstsq(A * wgt[:, None], v * wgt, rcond=None)[0]
        r = v - A @ c
        sig = 1.4826 * float(np.median(np.abs(r))) + 1e-6
        wgt = 1.0 / np.sqrt(np.maximum(1.0, np.abs(r) / (2.0 * sig)))   # Huber weights at 2 sigma
    return c[1:]


def gain_map(coeffs: np.ndarray, size: tuple[int, int], centre: tuple[float, float], max_gain: float) -> np.ndarray:
    """Per-pixel gain [H,W] float32 at ``size`` (w, h): 1 / falloff, clamped to [1, max_gain]."""
    w, h = size
    cx, cy = centre
    r2c = max((cx - x0) ** 2 + (cy - y0) ** 2 for x0 in (0.0, w - 1.0) for y0 in (0.0, h - 1.0))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    s = ((xx - cx) ** 2 + (yy - cy) ** 2) / r2c
    lg = sum(float(c) * s ** (k + 1) for k, c in enumerate(coeffs))
    return np.clip(np.exp(-lg), 1.0, max_gain).astype(np.float32)


class FlatField:
    """The gain a run applies to its grey frames (``frontend.flat_field``), and what run.json says of it."""

    def __init__(self, gain: np.ndarray):
        self.gain = gain

    def apply(self, gray: np.ndarray) -> np.ndarray:
        """The grey frame times the gain, rounded and saturated to uint8."""
        import cv2
        return cv2.multiply(gray, self.gain, dtype=cv2.CV_8U)

    def info(self) -> dict[str, Any]:
        g = self.gain
        return {"used": True, "corner_gain": float(max(g[0, 0], g[0, -1], g[-1, 0], g[-1, -1])),
                "mean_gain": float(np.mean(g))}


def estimate_flat_field(grays: list[np.ndarray], input_centre: tuple[float, float], size: tuple[int, int],
                        centre: tuple[float, float], cfg: dict[str, Any]) -> tuple[FlatField | None, dict[str, Any]]:
    """The run's flat field from the sampled input frames, at the processing ``size`` (w, h).

    ``input_centre``: the principal point in the input frames' pixels, ``centre``: at the
    processing size. (None, info) when it cannot be measured or the corner gain is below
    ``min_corner_gain`` (no falloff worth a multiply per frame).
    """
    c = fit_radial_falloff(grays, input_centre, int(cfg.get("degree", 3)))
    if c is None:
        return None, {"used": False, "reason": "too few or black frames", "frames": len(grays)}
    ff = FlatField(gain_map(c, size, centre, float(cfg["max_gain"])))
    info = {**ff.info(), "frames": len(grays)}
    if info["corner_gain"] < float(cfg.get("min_corner_gain", 1.0)):
        return None, {**info, "used": False, "reason": "no falloff"}
    return ff, info
