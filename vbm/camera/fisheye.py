"""Kannala–Brandt fisheye model, as cv2.fisheye: θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸).

θ is the angle between the ray and the optical axis; the distorted normalised point is
(θd / r) (x, y) with r = |(x/z, y/z)| (cv2.fisheye docs, no skew). Angles up to the model's
fold (at most π) are valid, so rays behind the image plane work too.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vbm.camera import _lens_kernels as K
from vbm.camera._central import (INTRINSIC_KEYS, KernelCamera, check_dict, get_float,
                                 intrinsics_from_dict, kb_fold_theta)


class FisheyeCamera(KernelCamera):
    """Kannala–Brandt k1..k4 (cv2.fisheye's D vector)."""

    model_name = "fisheye"
    _code = K.FISHEYE
    COEFFS = ("k1", "k2", "k3", "k4")

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                 k1: float = 0.0, k2: float = 0.0, k3: float = 0.0, k4: float = 0.0):
        super().__init__(width, height, fx, fy, cx, cy)
        self.k1, self.k2, self.k3, self.k4 = map(float, (k1, k2, k3, k4))

    @property
    def dist_coeffs(self) -> np.ndarray:
        """cv2.fisheye's D vector (k1, k2, k3, k4)."""
        return np.array([self.k1, self.k2, self.k3, self.k4])

    def _coeffs(self) -> np.ndarray:
        c = np.zeros(8)
        c[:4] = self.dist_coeffs
        return c

    def _limit(self, coeffs: np.ndarray) -> float:
        return kb_fold_theta(coeffs[:4])

    @property
    def max_theta(self) -> float:
        """Largest valid incidence angle, rad."""
        return float(self.kernel_params()[1][12])

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model_name, **self.intrinsics_dict(),
                **{c: getattr(self, c) for c in self.COEFFS}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FisheyeCamera":
        """Build from camera.yaml fields; missing coefficients are 0."""
        check_dict(d, cls.model_name, INTRINSIC_KEYS | set(cls.COEFFS))
        return cls(**intrinsics_from_dict(d), **{c: get_float(d, c, default=0.0) for c in cls.COEFFS})
