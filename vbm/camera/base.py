"""The one interface every camera model keeps.

All coordinates are in the OpenCV camera frame (x right, y down, z forward), metres;
pixels have (0, 0) at the centre of the top-left pixel (OpenCV's convention).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np


class CameraModel(ABC):
    """A camera that maps 3D points in its frame to pixels and pixels to rays.

    ``project`` returns (pixels[N,2], valid[N]): invalid where the point is behind the
    camera, outside the model's domain, or (for refractive models) unreachable. Pixels of
    invalid points are NaN. ``unproject`` returns (origins[N,3], directions[N,3]) with unit
    directions; for central cameras the origins are all zero.
    """

    model_name: ClassVar[str]
    is_central: ClassVar[bool] = True

    def __init__(self, width: int, height: int):
        self.width = int(width)
        self.height = int(height)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @abstractmethod
    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels [N,2] and a validity mask [N] for points [N,3] in the camera frame."""

    @abstractmethod
    def unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins [N,3] and unit directions [N,3] (in water for refractive models)."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """The camera.yaml fields of this model (``model``, ``width``, ``height``, ...)."""

    @classmethod
    @abstractmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraModel":
        """Build from camera.yaml fields; raises vbm.errors.ConfigError on a wrong field."""

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where pixels [N,2] lie inside the image, at least ``margin`` px from its border."""
        p = np.asarray(pixels, dtype=float)
        return ((p[:, 0] >= -0.5 + margin) & (p[:, 0] <= self.width - 0.5 - margin)
                & (p[:, 1] >= -0.5 + margin) & (p[:, 1] <= self.height - 0.5 - margin))

    def pixel_grid(self, step: int = 1) -> np.ndarray:
        """Pixel centres [H*W/step², 2] in row-major order, for rendering and error maps."""
        u, v = np.meshgrid(np.arange(0, self.width, step, dtype=float),
                           np.arange(0, self.height, step, dtype=float))
        return np.stack([u.ravel(), v.ravel()], axis=1)

    def resized(self, width: int, height: int) -> "CameraModel":
        """The same camera for its images resampled to ``width`` × ``height`` pixels.

        Focal lengths scale by s = new/old size per axis and the principal point as a pixel
        centre, c' = (c + 0.5) s − 0.5 (pixel (0, 0) is the centre of the top-left pixel, as
        in ``cv2.resize``). Distortion is in normalised coordinates and a flat-port housing is
        in metres, so both stay as they are.
        """
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise ValueError(f"expected a positive image size, got {width}×{height}")
        sx, sy = width / self.width, height / self.height
        d = self.to_dict()
        d.update(width=width, height=height, fx=d["fx"] * sx, fy=d["fy"] * sy,
                 cx=(d["cx"] + 0.5) * sx - 0.5, cy=(d["cy"] + 0.5) * sy - 0.5)
        return type(self).from_dict(d)

    def scaled(self, factor: float) -> "CameraModel":
        """The camera for its images scaled by ``factor`` (size rounded to whole pixels)."""
        if not factor > 0:
            raise ValueError(f"expected a positive scale factor, got {factor!r}")
        return self.resized(max(1, round(self.width * factor)), max(1, round(self.height * factor)))

    def fitted_to(self, width: int, height: int, aspect_tolerance: float) -> tuple["CameraModel", str | None]:
        """This camera for images of ``width`` × ``height``: (camera, a one-line note or None).

        A camera calibrated at one size serves every size with the same field of view (a
        GoPro's 4K, 2.7K and 1080p modes): a uniform scale — width and height ratios equal
        within ``aspect_tolerance`` (relative) — gives ``resized``; a change of aspect ratio
        (a crop, another sensor mode) cannot be told from the file and raises ConfigError
        naming both sizes.
        """
        from vbm.errors import ConfigError
        width, height = int(width), int(height)
        if (width, height) == (self.width, self.height):
            return self, None
        sx, sy = width / self.width, height / self.height
        if abs(sx / sy - 1.0) > aspect_tolerance:
            raise ConfigError(f"the images are {width}×{height} px but the camera is {self.width}×{self.height}: "
                              "a different aspect ratio (a crop or another sensor mode); calibrate at this size",
                              field="width")
        note = (f"camera {self.width}×{self.height} scaled ×{sx:.4g} to the images' {width}×{height} "
                "(same aspect ratio: intrinsics scaled, distortion and housing kept)")
        return self.resized(width, height), note

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in self.to_dict().items() if k != "model")
        return f"{type(self).__name__}({fields})"


class CentralCamera(CameraModel):
    """A single-viewpoint camera: pinhole intrinsics K plus a lens distortion.

    Subclasses implement ``distort`` (normalised undistorted (x/z, y/z) -> pixels) and
    ``undistort`` (pixels -> normalised undistorted coordinates).
    """

    is_central = True

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float):
        super().__init__(width, height)
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)

    @property
    def K(self) -> np.ndarray:
        """The 3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @abstractmethod
    def distort(self, normalized: np.ndarray) -> np.ndarray:
        """Pixels [N,2] of undistorted normalised image coordinates [N,2]."""

    @abstractmethod
    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates [N,2] (x/z, y/z) of pixels [N,2]."""

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        z = P[:, 2]
        valid = z > 1e-12
        zs = np.where(valid, z, 1.0)
        px = self.distort(P[:, :2] / zs[:, None])
        px[~valid] = np.nan
        return px, valid & np.all(np.isfinite(px), axis=1)

    def unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = self.undistort(np.asarray(pixels, dtype=float).reshape(-1, 2))
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.zeros_like(d), d

    def intrinsics_dict(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
