"""A calibrated stereo pair: two cameras and the right-from-left extrinsics."""
from __future__ import annotations

from typing import Any

import numpy as np

from vbm.camera.base import CameraModel
from vbm.errors import ConfigError


class StereoRig:
    """``left``, ``right`` cameras and (R, t) with X_right = R X_left + t (metres)."""

    def __init__(self, left: CameraModel, right: CameraModel, R: np.ndarray, t: np.ndarray):
        R = np.asarray(R, dtype=float)
        t = np.asarray(t, dtype=float).reshape(-1)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ConfigError(f"expected a 3×3 rotation matrix, got shape {R.shape}", field="R")
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
            raise ConfigError("expected a rotation matrix (orthonormal, det +1)", field="R")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ConfigError(f"expected [x, y, z] in metres, got shape {t.shape}", field="t")
        self.left, self.right, self.R, self.t = left, right, R, t

    @property
    def T_right_left(self) -> np.ndarray:
        """4×4 transform from left-camera to right-camera coordinates."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def T_left_right(self) -> np.ndarray:
        """4×4 transform from right-camera to left-camera coordinates."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = -self.R.T @ self.t
        return T

    @property
    def baseline(self) -> float:
        """Distance between the two projection centres, m."""
        return float(np.linalg.norm(self.t))

    def to_dict(self) -> dict[str, Any]:
        return {"left": self.left.to_dict(), "right": self.right.to_dict(),
                "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StereoRig":
        from vbm.camera import camera_from_dict

        if not isinstance(d, dict):
            raise ConfigError("expected a mapping with left, right, R, t", field="rig")
        for key in ("left", "right", "R", "t"):
            if key not in d:
                raise ConfigError("missing", field=key)
        try:
            R = np.array(d["R"], dtype=float)
        except (TypeError, ValueError):
            raise ConfigError("expected a 3×3 list of numbers", field="R") from None
        try:
            t = np.array(d["t"], dtype=float)
        except (TypeError, ValueError):
            raise ConfigError("expected [x, y, z] in metres", field="t") from None
        return cls(camera_from_dict(d["left"], field_prefix="left"),
                   camera_from_dict(d["right"], field_prefix="right"), R, t)

    def __repr__(self) -> str:
        return f"StereoRig(left={self.left!r}, right={self.right!r}, baseline={self.baseline:.4f} m)"
