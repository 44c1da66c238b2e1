"""A camera behind a flat port (window) under water: exact, non-central refraction.

Light from a point in the water refracts at the outer and inner glass surfaces before it
reaches the lens, so the rays of the pixels do not meet in one point: no central model is
exact (Treibitz et al., "Flat refractive geometry", PAMI 2012). ``FlatPortCamera`` models
the lens (any central model) plus the housing exactly; ``unproject`` gives rays in the
water starting on the outer glass surface, ``project`` solves the forward path in the plane
of refraction (Agrawal et al., CVPR 2012) with a safeguarded Halley iteration
(``_refraction_kernels``). ``central_approximation`` fits the best OpenCV camera at one
working distance, which is what a "calibrate in water, ignore refraction" pipeline gets.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vbm.camera import _refraction_kernels as RK
from vbm.camera._central import EXTRA_KEYS, KernelCamera, get_float
from vbm.camera.base import CameraModel
from vbm.camera.opencv import OpenCVCamera
from vbm.errors import ConfigError

WATER_INDEX: dict[str, float] = {"fresh": 1.333, "sea": 1.340}
GLASS_INDEX: dict[str, float] = {"acrylic": 1.49, "glass": 1.52}
AIR_INDEX = 1.000

_HOUSING_KEYS = ("normal", "distance", "thickness", "n_air", "n_glass", "n_water")


def _index(d: dict[str, Any], key: str, presets: dict[str, float], default: float) -> float:
    """A refractive index field: a number ≥ 1 or a preset name (``sea``, ``acrylic``...)."""
    v = d.get(key, default)
    if isinstance(v, str):
        if v not in presets:
            raise ConfigError(f"expected a refractive index or one of {sorted(presets)}, got {v!r}",
                              field=f"housing.{key}")
        return presets[v]
    try:
        return get_float({key: v}, key, min_value=1.0)
    except ConfigError as e:
        raise ConfigError(str(e).split(": ", 1)[1], field=f"housing.{key}") from None


def _opencv_residuals(xn: np.ndarray, yn: np.ndarray, px: np.ndarray, fx: float, fy: float, cx: float,
                      cy: float, k1: float, k2: float, p1: float, p2: float, k3: float) -> np.ndarray:
    """Stacked (u, v) pixel residuals of normalised points through OpenCV's k1 k2 p1 p2 k3 model."""
    r2 = xn * xn + yn * yn
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    return np.concatenate([fx * xd + cx - px[:, 0], fy * yd + cy - px[:, 1]])


@dataclass(frozen=True)
class FlatPortHousing:
    """A flat window in front of the lens.

    ``normal``: unit normal of the window, pointing into the water (camera frame; (0, 0, 1)
    when the port is square to the optical axis); ``distance``: projection centre → inner
    glass surface along the normal, m; ``thickness``: glass, m; refractive indices of the air
    inside, the glass and the water.
    """

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    distance: float = 0.01
    thickness: float = 0.005
    n_air: float = AIR_INDEX
    n_glass: float = GLASS_INDEX["acrylic"]
    n_water: float = WATER_INDEX["fresh"]

    def __post_init__(self) -> None:
        try:
            nv = np.asarray(self.normal, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ConfigError("expected [nx, ny, nz]", field="housing.normal") from None
        norm = float(np.linalg.norm(nv)) if nv.shape == (3,) else 0.0
        if nv.shape != (3,) or not np.all(np.isfinite(nv)) or norm == 0.0:
            raise ConfigError(f"expected a non-zero [nx, ny, nz], got {self.normal!r}", field="housing.normal")
        nv = nv / norm
        if nv[2] <= 1e-6:
            raise ConfigError("expected a normal facing forward (nz > 0, tilt < 90°)", field="housing.normal")
        object.__setattr__(self, "normal", tuple(float(c) for c in nv))
        for key in ("distance", "thickness"):
            v = getattr(self, key)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"expected a length ≥ 0 in metres, got {v!r}", field=f"housing.{key}")
            object.__setattr__(self, key, float(v))
        for key in ("n_air", "n_glass", "n_water"):
            v = getattr(self, key)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v) or v < 1.0:
                raise ConfigError(f"expected a refractive index ≥ 1, got {v!r}", field=f"housing.{key}")
            object.__setattr__(self, key, float(v))

    @property
    def normal_array(self) -> np.ndarray:
        return np.array(self.normal)

    @property
    def tilt(self) -> float:
        """Angle between the window normal and the optical axis, rad."""
        return math.acos(min(1.0, self.normal[2]))

    def to_dict(self) -> dict[str, Any]:
        return {"normal": list(self.normal), "distance": self.distance, "thickness": self.thickness,
                "n_air": self.n_air, "n_glass": self.n_glass, "n_water": self.n_water}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FlatPortHousing":
        """From a ``housing:`` block; indices may be numbers or preset names (``fresh``, ``acrylic``)."""
        if not isinstance(d, dict):
            raise ConfigError("expected a mapping {normal, distance, thickness, n_air, n_glass, n_water}",
                              field="housing")
        unknown = set(d) - set(_HOUSING_KEYS)
        if unknown:
            raise ConfigError(f"unknown field; expected one of {list(_HOUSING_KEYS)}",
                              field=f"housing.{sorted(map(str, unknown))[0]}")
        for key in ("distance", "thickness"):
            if key not in d:
                raise ConfigError("missing; expected a length in metres", field=f"housing.{key}")
            if isinstance(d[key], bool) or not isinstance(d[key], (int, float)):
                raise ConfigError(f"expected a length in metres, got {d[key]!r}", field=f"housing.{key}")
        normal = d.get("normal", [0.0, 0.0, 1.0])
        if not isinstance(normal, (list, tuple, np.ndarray)) or len(normal) != 3 or any(
                isinstance(c, (bool, str)) for c in normal):
            raise ConfigError(f"expected [nx, ny, nz], got {normal!r}", field="housing.normal")
        return cls(normal=tuple(normal), distance=d["distance"], thickness=d["thickness"],
                   n_air=_index(d, "n_air", {"air": AIR_INDEX}, AIR_INDEX),
                   n_glass=_index(d, "n_glass", GLASS_INDEX, GLASS_INDEX["acrylic"]),
                   n_water=_index(d, "n_water", WATER_INDEX, WATER_INDEX["fresh"]))


class FlatPortCamera(CameraModel):
    """A central lens behind a flat port; not single-viewpoint (``is_central = False``).

    ``project(points in water)`` -> pixels via the exact refracted path; ``unproject(pixels)``
    -> (origins on the outer glass surface, unit directions in water).
    """

    model_name = "flatport"
    is_central = False

    def __init__(self, lens: KernelCamera, housing: FlatPortHousing):
        if not isinstance(lens, KernelCamera):
            raise ConfigError(f"expected a central lens model, got {type(lens).__name__}", field="lens_model")
        super().__init__(lens.width, lens.height)
        self.lens = lens
        self.housing = housing

    # Intrinsics of the lens, for code that needs a focal length or principal point.
    fx = property(lambda self: self.lens.fx)
    fy = property(lambda self: self.lens.fy)
    cx = property(lambda self: self.lens.cx)
    cy = property(lambda self: self.lens.cy)
    K = property(lambda self: self.lens.K)

    def _housing_args(self) -> tuple:
        h = self.housing
        return (h.normal_array, h.distance, h.thickness, h.n_air / h.n_glass, h.n_air / h.n_water)

    def housing_kernel_params(self) -> np.ndarray:
        """The housing for ``_refraction_kernels.project_any`` / ``unproject_any``:
        [nx, ny, nz, distance, thickness, n_air/n_glass, n_air/n_water, n_glass/n_water]."""
        h = self.housing
        return np.ascontiguousarray(np.r_[h.normal_array, h.distance, h.thickness, h.n_air / h.n_glass,
                                          h.n_air / h.n_water, h.n_glass / h.n_water], dtype=float)

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels [N,2] and validity [N] of points in the water [N,3] (camera frame).

        Invalid (NaN) for points inside the housing or behind it, out of the lens model's
        domain, or that no refracted ray reaches.
        """
        P = np.ascontiguousarray(np.asarray(points_cam, dtype=float).reshape(-1, 3))
        code, lp = self.lens.kernel_params()
        return RK.project_flatport(P, code, lp, *self._housing_args())

    def unproject_valid(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origins [N,3] on the outer glass, unit water directions [N,3], valid [N])."""
        px = np.ascontiguousarray(np.asarray(pixels, dtype=float).reshape(-1, 2))
        code, lp = self.lens.kernel_params()
        h = self.housing
        return RK.unproject_flatport(px, code, lp, h.normal_array, h.distance, h.thickness,
                                     h.n_air / h.n_glass, h.n_glass / h.n_water)

    def unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins on the outer glass surface and unit directions in water (NaN where invalid)."""
        o, d, _ = self.unproject_valid(pixels)
        return o, d

    def to_dict(self) -> dict[str, Any]:
        lens = self.lens.to_dict()
        lens_model = lens.pop("model")
        return {"model": self.model_name, "lens_model": lens_model, **lens, "housing": self.housing.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FlatPortCamera":
        from vbm.camera import CAMERA_MODELS, CENTRAL_MODELS

        if not isinstance(d, dict):
            raise ConfigError(f"expected a mapping of camera fields, got {type(d).__name__}", field="model")
        if d.get("model", cls.model_name) != cls.model_name:
            raise ConfigError(f"expected '{cls.model_name}', got {d.get('model')!r}", field="model")
        lens_model = d.get("lens_model")
        if lens_model not in CENTRAL_MODELS:
            raise ConfigError(f"expected one of {list(CENTRAL_MODELS)}, got {lens_model!r}", field="lens_model")
        if "housing" not in d:
            raise ConfigError("missing; expected {normal, distance, thickness, n_air, n_glass, n_water}",
                              field="housing")
        lens_d = {k: v for k, v in d.items() if k not in ("model", "lens_model", "housing") and k not in EXTRA_KEYS}
        try:
            lens = CAMERA_MODELS[lens_model].from_dict({"model": lens_model, **lens_d})
        except ConfigError as err:
            if "unknown field for model" not in str(err):
                raise
            # say what a flat-port file may hold, not what a bare lens may
            hint = str(err).split("expected one of ", 1)[-1]
            raise ConfigError(f"unknown field for a flat-port camera (lens_model '{lens_model}'); expected "
                              f"model, lens_model, housing and the lens fields {hint}", field=err.field) from None
        return cls(lens, FlatPortHousing.from_dict(d["housing"]))

    # --- the central approximation -------------------------------------------------------

    def points_at_depth(self, pixels: np.ndarray, depth_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Points [N,3] where the pixels' water rays reach camera-frame depth z = depth_m, and validity."""
        o, v, ok = self.unproject_valid(pixels)
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = (depth_m - o[:, 2]) / v[:, 2]
        ok = ok & (v[:, 2] > 0) & (lam >= 0)
        X = o + lam[:, None] * v
        X[~ok] = np.nan
        return X, ok

    def approximation_errors(self, central: CameraModel, depth_m: float,
                             pixels: np.ndarray | None = None) -> np.ndarray:
        """Pixel error [N] of a central camera used in place of this one for points at depth z = depth_m.

        For each pixel, the true water point at that depth is projected with ``central``;
        the error is its distance from the pixel (inf where ``central`` cannot project it).
        """
        px = self.approximation_grid() if pixels is None else np.asarray(pixels, dtype=float).reshape(-1, 2)
        X, ok = self.points_at_depth(px, depth_m)
        q, qv = central.project(X[ok])
        e = np.full(len(px), np.nan)
        e[ok] = np.where(qv, np.linalg.norm(q - px[ok], axis=1), np.inf)
        return e

    def approximation_grid(self, nx: int = 41, ny: int = 31) -> np.ndarray:
        """An nx×ny grid of pixels spanning the whole image, corners included."""
        u, v = np.meshgrid(np.linspace(0, self.width - 1, nx), np.linspace(0, self.height - 1, ny))
        return np.stack([u.ravel(), v.ravel()], axis=1)

    def range_errors(self, central: CameraModel, depths_m: np.ndarray, axial_offset_m: float = 0.0,
                     pixels: np.ndarray | None = None) -> np.ndarray:
        """Pixel errors [D,N] of ``central`` (projection centre at ``axial_offset_m`` on the lens
        axis) used in place of this camera, for the grid pixels' water points at each depth.

        NaN where a pixel's ray never reaches the depth (not part of the image there), inf where
        ``central`` cannot project the point.
        """
        px = self.approximation_grid() if pixels is None else np.asarray(pixels, dtype=float).reshape(-1, 2)
        out = np.full((len(depths_m), len(px)), np.nan)
        for i, z in enumerate(np.asarray(depths_m, dtype=float).tolist()):
            X, ok = self.points_at_depth(px, z)
            Xv = X[ok] - np.array([0.0, 0.0, axial_offset_m])
            q, qv = central.project(Xv)
            out[i, ok] = np.where(qv, np.linalg.norm(q - px[ok], axis=1), np.inf)
        return out

    def central_approximation_range(self, depth_min_m: float, depth_max_m: float, tangential: bool = True,
                                    grid: tuple[int, int] = (41, 31), fit_depths: int = 7,
                                    check_depths: int = 15) -> "CentralApproximation":
        """The best OpenCV camera for points anywhere between two depths, its centre moved along the axis.

        A flat port's water rays do not meet in one point, but paraxially they meet near a point
        on the axis behind the lens (apparent depth: z/n); the best single viewpoint for a whole
        depth range is there, not at the lens centre. Least squares over fx fy cx cy k1 k2 k3
        (p1 p2 if ``tangential``) and the axial offset c of the projection centre, of the pixel
        error of the true water points on ``fit_depths`` planes spaced geometrically (equal
        ratios: the error grows with the ratio to the fitted depth, not the difference) over
        [depth_min_m, depth_max_m]. The error is then measured on ``check_depths`` planes over
        the same range (not only the fitted ones). A camera at the lens centre is ``c = 0``;
        tracked poses are of the projection centre at (0, 0, c) in the lens frame.
        """
        from scipy.optimize import least_squares

        for v, name in ((depth_min_m, "depth_min_m"), (depth_max_m, "depth_max_m")):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"expected a depth > 0 in metres, got {v!r}", field=name)
        if depth_max_m < depth_min_m:
            raise ConfigError(f"expected depth_max_m >= depth_min_m, got {depth_min_m!r}:{depth_max_m!r}",
                              field="depth_range")
        depths = np.geomspace(depth_min_m, depth_max_m, max(2, fit_depths)) if depth_max_m > depth_min_m \
            else np.array([float(depth_min_m)])
        px_all = self.approximation_grid(*grid)
        pxs, Xs = [], []
        for z in depths.tolist():
            X, ok = self.points_at_depth(px_all, z)
            pxs.append(px_all[ok])
            Xs.append(X[ok])
        px, X = np.concatenate(pxs), np.concatenate(Xs)
        if len(px) < 12:
            raise ConfigError("too few pixels see points in this depth range", field="depth_range")
        single = len(depths) == 1   # one plane: the offset is not observable, keep it at the lens

        def unpack(q: np.ndarray) -> tuple[np.ndarray, float]:
            fx, fy, cx, cy, k1, k2, k3 = q[:7]
            p1, p2 = (q[7], q[8]) if tangential else (0.0, 0.0)
            c = 0.0 if single else q[-1]
            return np.array([fx, fy, cx, cy, k1, k2, p1, p2, k3]), c

        def residuals(q: np.ndarray) -> np.ndarray:
            (fx, fy, cx, cy, k1, k2, p1, p2, k3), c = unpack(q)
            z = X[:, 2] - c
            return _opencv_residuals(X[:, 0] / z, X[:, 1] / z, px, fx, fy, cx, cy, k1, k2, p1, p2, k3)

        m = self.housing.n_water / self.housing.n_air
        q0 = np.array([self.lens.fx * m, self.lens.fy * m, self.lens.cx, self.lens.cy, 0.0, 0.0, 0.0]
                      + ([0.0, 0.0] if tangential else []) + ([] if single else [0.0]))
        sol = least_squares(residuals, q0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=4000)
        (fx, fy, cx, cy, k1, k2, p1, p2, k3), c = unpack(sol.x)
        cam = OpenCVCamera(self.width, self.height, fx, fy, cx, cy, k1, k2, p1, p2, k3)
        check = np.geomspace(depth_min_m, depth_max_m, max(2, check_depths)) if not single else depths
        e = self.range_errors(cam, check, c, self.approximation_grid(*grid))
        e = e[~np.isnan(e)]
        return CentralApproximation(cam, float(c), (float(depth_min_m), float(depth_max_m)),
                                    float(np.sqrt(np.mean(e ** 2))), float(np.max(e)))

    def central_approximation(self, distance_m: float, tangential: bool = True,
                              grid: tuple[int, int] = (41, 31)) -> tuple[OpenCVCamera, float]:
        """The best OpenCV (k1 k2 p1 p2 k3) camera for points at depth ``distance_m``, and its RMS px error.

        Least squares over fx fy cx cy k1 k2 k3 (and p1 p2 if ``tangential``) of the pixel error
        of the true water points, at that depth, seen through a grid of pixels over the image.
        """
        from scipy.optimize import least_squares

        if not (isinstance(distance_m, (int, float)) and math.isfinite(distance_m) and distance_m > 0):
            raise ConfigError(f"expected a working distance > 0 in metres, got {distance_m!r}", field="distance_m")
        px = self.approximation_grid(*grid)
        X, ok = self.points_at_depth(px, distance_m)
        if ok.sum() < 12:
            raise ConfigError("too few pixels see points at this depth", field="distance_m")
        px, X = px[ok], X[ok]
        xn, yn = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]

        def unpack(q: np.ndarray) -> np.ndarray:
            fx, fy, cx, cy, k1, k2, k3 = q[:7]
            p1, p2 = (q[7], q[8]) if tangential else (0.0, 0.0)
            return np.array([fx, fy, cx, cy, k1, k2, p1, p2, k3])

        def residuals(q: np.ndarray) -> np.ndarray:
            return _opencv_residuals(xn, yn, px, *unpack(q))

        # Start from the paraxial camera: focal length magnified by n_water / n_air.
        m = self.housing.n_water / self.housing.n_air
        q0 = np.array([self.lens.fx * m, self.lens.fy * m, self.lens.cx, self.lens.cy, 0.0, 0.0, 0.0]
                      + ([0.0, 0.0] if tangential else []))
        sol = least_squares(residuals, q0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
        fx, fy, cx, cy, k1, k2, p1, p2, k3 = unpack(sol.x)
        cam = OpenCVCamera(self.width, self.height, fx, fy, cx, cy, k1, k2, p1, p2, k3)
        e = self.approximation_errors(cam, distance_m, self.approximation_grid(*grid))
        e = e[~np.isnan(e)]  # pixels whose ray never reaches the depth are not part of the image
        rms = float(np.sqrt(np.mean(e ** 2)))  # inf if the central model cannot project some point
        return cam, rms


@dataclass(frozen=True)
class CentralApproximation:
    """A central camera standing in for a flat-port camera over a depth range.

    ``camera`` projects points given relative to its own projection centre, which sits at
    (0, 0, ``axial_offset_m``) in the lens frame (same axes): X_central = X_lens − c·e_z.
    ``rms_px`` / ``max_px``: its error over the whole ``depth_range_m`` (camera-frame z, m).
    """

    camera: OpenCVCamera
    axial_offset_m: float
    depth_range_m: tuple[float, float]
    rms_px: float
    max_px: float

    def lens_from_central(self, metres_per_unit: float = 1.0) -> np.ndarray:
        """4×4 pose of the central frame in the lens frame, for a map whose unit is
        ``metres_per_unit`` m: X_lens = T · X_central (a pure shift along the axis)."""
        T = np.eye(4)
        T[2, 3] = self.axial_offset_m / float(metres_per_unit)
        return T


def housing_presets() -> dict[str, FlatPortHousing]:
    """The named housings of ``configs/housings.yaml``."""
    from vbm.config import configs_dir, load_yaml

    path = configs_dir() / "housings.yaml"
    out = {}
    for name, block in load_yaml(path).items():
        try:
            out[name] = FlatPortHousing.from_dict(block)
        except ConfigError as e:
            raise ConfigError(str(e).split(": ", 1)[-1], path=path, field=f"{name}.{e.field}") from None
    return out


def housing_preset(name: str) -> FlatPortHousing:
    """One named housing of ``configs/housings.yaml`` (e.g. ``webcam_box_acrylic``)."""
    presets = housing_presets()
    if name not in presets:
        raise ConfigError(f"expected one of {sorted(presets)}, got {name!r}", field="housing")
    return presets[name]
