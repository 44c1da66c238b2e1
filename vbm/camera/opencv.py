"""OpenCV's radial-tangential distortion models: 5 coefficients and the 8-coefficient rational one.

Same formulas as cv::projectPoints (OpenCV docs, "Camera Calibration and 3D Reconstruction"):
x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶)/(1 + k4 r² + k5 r⁴ + k6 r⁶) + 2 p1 x y + p2 (r² + 2x²), and
likewise for y'. Undistortion is Newton's method with the analytic Jacobian (``_lens_kernels``).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from vbm.camera import _lens_kernels as K
from vbm.camera._central import (INTRINSIC_KEYS, KernelCamera, check_dict, get_float,
                                 intrinsics_from_dict, radtan_fold_r2)


class OpenCVCamera(KernelCamera):
    """OpenCV's 5-coefficient model k1 k2 p1 p2 k3 (``dist_coeffs`` gives OpenCV's vector)."""

    model_name = "opencv"
    _code = K.RADTAN
    COEFFS = ("k1", "k2", "p1", "p2", "k3")

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                 k1: float = 0.0, k2: float = 0.0, p1: float = 0.0, p2: float = 0.0, k3: float = 0.0):
        super().__init__(width, height, fx, fy, cx, cy)
        self.k1, self.k2, self.p1, self.p2, self.k3 = map(float, (k1, k2, p1, p2, k3))

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV's distortion vector (k1, k2, p1, p2, k3)."""
        return np.array([getattr(self, c) for c in self.COEFFS])

    def _coeffs(self) -> np.ndarray:
        c = np.zeros(8)
        c[:len(self.COEFFS)] = self.dist_coeffs
        return c

    def _limit(self, coeffs: np.ndarray) -> float:
        return radtan_fold_r2(coeffs)

    @property
    def max_radius(self) -> float:
        """Normalised radius (tan of the incidence angle) beyond which the distortion folds (inf if never)."""
        return math.sqrt(self.kernel_params()[1][12])

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model_name, **self.intrinsics_dict(),
                **{c: getattr(self, c) for c in self.COEFFS}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "OpenCVCamera":
        """Build from camera.yaml fields; missing coefficients are 0."""
        check_dict(d, cls.model_name, INTRINSIC_KEYS | set(cls.COEFFS))
        return cls(**intrinsics_from_dict(d), **{c: get_float(d, c, default=0.0) for c in cls.COEFFS})

    @classmethod
    def from_opencv(cls, K_: np.ndarray, dist: np.ndarray, width: int, height: int) -> "OpenCVCamera":
        """From an OpenCV camera matrix and distortion vector (shorter vectors are zero-padded)."""
        K_ = np.asarray(K_, dtype=float)
        dist = np.asarray(dist, dtype=float).ravel()
        n = len(cls.COEFFS)
        if len(dist) > n and np.any(dist[n:] != 0):
            raise ValueError(f"{cls.__name__} takes at most {n} distortion coefficients, got {len(dist)}")
        c = np.zeros(n)
        c[:min(n, len(dist))] = dist[:n]
        return cls(width, height, K_[0, 0], K_[1, 1], K_[0, 2], K_[1, 2], *c)


class RationalCamera(OpenCVCamera):
    """OpenCV's CALIB_RATIONAL_MODEL: k1 k2 p1 p2 k3 k4 k5 k6 (OpenCV's 8-vector order)."""

    model_name = "rational"
    COEFFS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                 k1: float = 0.0, k2: float = 0.0, p1: float = 0.0, p2: float = 0.0, k3: float = 0.0,
                 k4: float = 0.0, k5: float = 0.0, k6: float = 0.0):
        super().__init__(width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3)
        self.k4, self.k5, self.k6 = map(float, (k4, k5, k6))
