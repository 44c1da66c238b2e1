"""Shared machinery of the central models: field checking and the kernel-backed base class."""
from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from vbm.camera import _lens_kernels as K
from vbm.camera.base import CentralCamera
from vbm.errors import ConfigError

# Keys a camera.yaml may carry besides the model's own fields (kept by vbm.io, ignored here).
EXTRA_KEYS = frozenset({"calibration"})


def get_float(d: dict[str, Any], key: str, default: float | None = None, positive: bool = False,
              min_value: float | None = None) -> float:
    """A finite float field of ``d``; ConfigError naming ``key`` when missing or wrong."""
    if key not in d or d[key] is None:
        if default is None:
            raise ConfigError("missing; expected a number", field=key)
        return float(default)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ConfigError(f"expected a number, got {v!r}", field=key)
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"expected a finite number, got {v!r}", field=key)
    if positive and v <= 0:
        raise ConfigError(f"expected a positive number, got {v!r}", field=key)
    if min_value is not None and v < min_value:
        raise ConfigError(f"expected a number >= {min_value}, got {v!r}", field=key)
    return v


def get_int(d: dict[str, Any], key: str) -> int:
    """A positive integer field of ``d`` (image sizes)."""
    if key not in d:
        raise ConfigError("missing; expected a positive integer", field=key)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, np.integer, float)) or float(v) != int(v) or int(v) <= 0:
        raise ConfigError(f"expected a positive integer, got {v!r}", field=key)
    return int(v)


def check_dict(d: Any, model: str, allowed: set[str] | frozenset[str]) -> dict[str, Any]:
    """Check ``d`` is a mapping for ``model`` with no unknown keys."""
    if not isinstance(d, dict):
        raise ConfigError(f"expected a mapping of camera fields, got {type(d).__name__}", field="model")
    m = d.get("model", model)
    if m != model:
        raise ConfigError(f"expected '{model}', got {m!r}", field="model")
    unknown = set(d) - set(allowed) - {"model"} - EXTRA_KEYS
    if unknown:
        key = sorted(map(str, unknown))[0]
        if "housing" in unknown:
            raise ConfigError(f"a housing needs 'model: flatport' with 'lens_model: {model}'", field="housing")
        raise ConfigError(f"unknown field for model '{model}'; expected one of {sorted(allowed)}", field=key)
    return d


def intrinsics_from_dict(d: dict[str, Any]) -> dict[str, Any]:
    return {"width": get_int(d, "width"), "height": get_int(d, "height"),
            "fx": get_float(d, "fx", positive=True), "fy": get_float(d, "fy", positive=True),
            "cx": get_float(d, "cx"), "cy": get_float(d, "cy")}


INTRINSIC_KEYS = frozenset({"width", "height", "fx", "fy", "cx", "cy"})



def _first_fold(slope, grid: np.ndarray) -> float | None:
    """Where ``slope`` first stops being positive on the increasing ``grid``, refined by
    bisection to machine precision (the last argument where it is still positive); None if never."""
    bad = np.nonzero(slope(grid) <= 0)[0]
    if len(bad) == 0:
        return None
    i = bad[0]
    lo, hi = (0.0 if i == 0 else grid[i - 1]), grid[i]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if slope(np.array([mid]))[0] > 0:
            lo = mid
        else:
            hi = mid
    return float(lo)

def radtan_fold_r2(k: np.ndarray) -> float:
    """Largest normalised radius² below which r·radial(r) increases (OpenCV/rational models).

    Beyond it the distortion folds back and cannot be inverted; inf if it never folds.
    ``k`` is k1 k2 p1 p2 k3 k4 k5 k6.
    """
    k1, k2, _, _, k3, k4, k5, k6 = (float(c) for c in k)

    def slope(r: np.ndarray) -> np.ndarray:
        r2 = r * r
        a = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        b = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        da = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        db = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        ok = b > 0
        # d/dr (r a/b) = a/b + 2 r² (a' b - a b') / b²
        return np.where(ok, a / np.where(ok, b, 1) + 2 * r2 * (da * b - a * db) / np.where(ok, b * b, 1), -1.0)

    if not any((k1, k2, k3, k4, k5, k6)):
        return math.inf
    r = _first_fold(slope, np.geomspace(1e-4, 1e3, 6000))
    return math.inf if r is None else r * r


def kb_fold_theta(k: np.ndarray) -> float:
    """Largest incidence angle (rad, ≤ π) below which Kannala–Brandt θd(θ) increases."""
    k1, k2, k3, k4 = (float(c) for c in k)

    def slope(t: np.ndarray) -> np.ndarray:
        t2 = t * t
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    t = _first_fold(slope, np.linspace(0, math.pi, 20001)[1:])
    return math.pi if t is None else t


class KernelCamera(CentralCamera):
    """A central camera whose maps run in the numba kernels of ``_lens_kernels``.

    Subclasses give ``_code`` and ``_coeffs()`` (8 values) and ``_limit()``.
    """

    _code: ClassVar[int]

    def _coeffs(self) -> np.ndarray:
        return np.zeros(8)

    def _limit(self, coeffs: np.ndarray) -> float:
        return math.inf

    def kernel_params(self) -> tuple[int, np.ndarray]:
        """(model code, parameter vector) for the numba kernels; the fold limit is cached."""
        c = self._coeffs()
        key = (self.fx, self.fy, self.cx, self.cy, *c.tolist())
        cache = getattr(self, "_param_cache", None)
        if cache is None or cache[0] != key:
            p = np.empty(K.N_PARAMS)
            p[:4] = (self.fx, self.fy, self.cx, self.cy)
            p[4:12] = c
            p[12] = self._limit(c)
            cache = (key, p)
            self._param_cache = cache
        return self._code, cache[1]

    def distort(self, normalized: np.ndarray) -> np.ndarray:
        xy = np.ascontiguousarray(np.asarray(normalized, dtype=float).reshape(-1, 2))
        return K.distort_normalized(*self.kernel_params(), xy)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        px = np.ascontiguousarray(np.asarray(pixels, dtype=float).reshape(-1, 2))
        return K.undistort_pixels(*self.kernel_params(), px)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P = np.ascontiguousarray(np.asarray(points_cam, dtype=float).reshape(-1, 3))
        return K.project_points(*self.kernel_params(), P)

    def unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Zero origins and unit directions; NaN directions where the pixel is not invertible."""
        px = np.ascontiguousarray(np.asarray(pixels, dtype=float).reshape(-1, 2))
        d, _ = K.unproject_pixels(*self.kernel_params(), px)
        return np.zeros_like(d), d

    def unproject_valid(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origins, directions, valid) — ``unproject`` plus its validity mask."""
        px = np.ascontiguousarray(np.asarray(pixels, dtype=float).reshape(-1, 2))
        d, valid = K.unproject_pixels(*self.kernel_params(), px)
        return np.zeros_like(d), d, valid
