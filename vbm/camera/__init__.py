"""Camera models: pinhole, OpenCV (5 and rational 8 coefficients), Kannala–Brandt fisheye,
and flat-port refraction (any of those behind a flat window), plus the stereo rig.

``camera_from_dict`` builds any of them from camera.yaml fields (``model:`` picks the class).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vbm.camera.base import CameraModel, CentralCamera
from vbm.camera.fisheye import FisheyeCamera
from vbm.camera.flatport import GLASS_INDEX, WATER_INDEX, FlatPortCamera, FlatPortHousing
from vbm.camera.opencv import OpenCVCamera, RationalCamera
from vbm.camera.pinhole import PinholeCamera
from vbm.camera.rig import StereoRig
from vbm.errors import ConfigError

CAMERA_MODELS: dict[str, type[CameraModel]] = {
    "pinhole": PinholeCamera,
    "opencv": OpenCVCamera,
    "rational": RationalCamera,
    "fisheye": FisheyeCamera,
    "flatport": FlatPortCamera,
}
CENTRAL_MODELS = ("pinhole", "opencv", "rational", "fisheye")


def camera_from_dict(d: dict[str, Any], field_prefix: str | None = None) -> CameraModel:
    """Build a camera from camera.yaml fields; ConfigError names a wrong field.

    ``field_prefix`` (e.g. ``"left"``) is prepended to the field name in errors.
    """
    try:
        if not isinstance(d, dict):
            raise ConfigError(f"expected a mapping of camera fields, got {type(d).__name__}", field="model")
        model = d.get("model")
        if model not in CAMERA_MODELS:
            raise ConfigError(f"expected one of {sorted(CAMERA_MODELS)}, got {model!r}", field="model")
        return CAMERA_MODELS[model].from_dict(d)
    except ConfigError as e:
        if field_prefix is None:
            raise
        msg = str(e).split(": ", 1)[1] if e.field else str(e)
        raise ConfigError(msg, path=e.path, field=f"{field_prefix}.{e.field}" if e.field else field_prefix) from None


def camera_from_opencv(K: np.ndarray, dist: np.ndarray | None, width: int, height: int,
                       fisheye: bool = False) -> CentralCamera:
    """The vbm camera for an OpenCV (K, distortion vector): pinhole / opencv (≤5) / rational (8, 12, 14
    with the extra thin-prism/tilt terms zero) / fisheye (cv2.fisheye's 4-vector)."""
    dist = np.zeros(0) if dist is None else np.asarray(dist, dtype=float).ravel()
    if fisheye:
        c = np.zeros(4)
        c[:min(4, len(dist))] = dist[:4]
        K = np.asarray(K, dtype=float)
        return FisheyeCamera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], *c)
    if len(dist) == 0 or not np.any(dist):
        K = np.asarray(K, dtype=float)
        return PinholeCamera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    if len(dist) <= 5:
        return OpenCVCamera.from_opencv(K, dist, width, height)
    return RationalCamera.from_opencv(K, dist, width, height)


__all__ = ["CAMERA_MODELS", "CENTRAL_MODELS", "CameraModel", "CentralCamera", "PinholeCamera",
           "OpenCVCamera", "RationalCamera", "FisheyeCamera", "FlatPortCamera", "FlatPortHousing",
           "WATER_INDEX", "GLASS_INDEX", "StereoRig", "camera_from_dict",
           "camera_from_opencv"]
