"""The paper's hand frame Σ_H (the rig centre) and the lens parameters the numba kernels need.

Σ_H: origin midway between the two projection centres, z along the bisector of the two optical
axes (towards the seabed), x towards the right camera (orthogonalised against z), y = z × x.
This is the frame the paper's pose φ = (x, y, z, ε3) and its motions are expressed in
(ε3 about the rig's viewing axis, as the manipulator turned it). The trajectory files report
the *left camera* (DESIGN.md): T_wc(n) = T_LH · (ᴴ⁰T_Hn) · T_HL, world = the first left frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vbm.camera.base import CameraModel
from vbm.camera.flatport import CentralApproximation
from vbm.camera.rig import StereoRig
from vbm.errors import ConfigError


def hand_frame(rig: StereoRig) -> np.ndarray:
    """T_LH (4×4): the rig-centre frame Σ_H expressed in left-camera coordinates (X_L = T_LH X_H)."""
    c_right = -rig.R.T @ rig.t                        # right projection centre in the left frame
    if np.linalg.norm(c_right) < 1e-9:
        raise ConfigError("the two cameras share one projection centre (zero baseline)", field="t")
    z = np.array([0.0, 0.0, 1.0]) + rig.R.T @ np.array([0.0, 0.0, 1.0])
    z /= np.linalg.norm(z)
    x = c_right - (c_right @ z) * z
    if np.linalg.norm(x) < 1e-9:
        raise ConfigError("the baseline is parallel to the viewing direction", field="t")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = 0.5 * c_right
    return T


def kernel_camera(cam: CameraModel) -> tuple[int, np.ndarray, np.ndarray]:
    """(model code, lens parameters, housing parameters) of a camera for the fitness kernels
    (``_refraction_kernels.project_any`` / ``unproject_any``).

    A central lens has no housing parameters (an empty array). A flat port (non-central) is
    projected exactly: its lens' parameters and its housing (``FlatPortCamera.housing_kernel_params``),
    refraction through the window solved per point — a stereo rig is metric, so the true
    distance of each point is known and no central approximation is needed at any distance.
    """
    if hasattr(cam, "kernel_params"):
        code, p = cam.kernel_params()
        return code, p, np.zeros(0)
    if hasattr(cam, "housing_kernel_params") and hasattr(getattr(cam, "lens", None), "kernel_params"):
        code, p = cam.lens.kernel_params()
        return code, p, cam.housing_kernel_params()
    raise ConfigError(f"camera model '{getattr(cam, 'model_name', type(cam).__name__)}' "
                      "is not supported by rt3dp", field="model")


@dataclass
class RigGeometry:
    """Everything the fitness needs about the rig, as contiguous float64 arrays."""

    rig: StereoRig
    T_LH: np.ndarray        # Σ_H in the left frame
    R_RL: np.ndarray
    t_RL: np.ndarray
    code_l: int
    p_l: np.ndarray
    code_r: int
    p_r: np.ndarray
    h_l: np.ndarray         # housing of the left camera (empty: central lens), see kernel_camera
    h_r: np.ndarray
    # a flat port's central model over the tracker's depth range (None: central lens, or not asked
    # for): the GA's fitness projects through it plus per-point exact corrections (see
    # vbm.stereo.fitness.exact_offsets), the exact refraction at a fraction of its cost
    central_l: CentralApproximation | None = None
    central_r: CentralApproximation | None = None

    @property
    def is_central(self) -> bool:
        return bool(self.rig.left.is_central and self.rig.right.is_central)

    @classmethod
    def from_rig(cls, rig: StereoRig, depth_range: tuple[float, float] | None = None) -> "RigGeometry":
        """The rig's kernel parameters; with ``depth_range`` (m) each flat-port camera also gets its
        central model over that range (``central_l``/``central_r``)."""
        cl, pl, hl = kernel_camera(rig.left)
        cr, pr, hr = kernel_camera(rig.right)

        def central(cam: CameraModel) -> CentralApproximation | None:
            if depth_range is None or cam.is_central or not hasattr(cam, "central_approximation_range"):
                return None
            return cam.central_approximation_range(float(depth_range[0]), float(depth_range[1]))

        return cls(rig, hand_frame(rig), np.ascontiguousarray(rig.R, dtype=float),
                   np.ascontiguousarray(rig.t, dtype=float), int(cl), np.ascontiguousarray(pl, dtype=float),
                   int(cr), np.ascontiguousarray(pr, dtype=float), np.ascontiguousarray(hl, dtype=float),
                   np.ascontiguousarray(hr, dtype=float), central(rig.left), central(rig.right))

    @property
    def focal_px(self) -> float:
        """The left camera's focal length as the images see it (px): the lens' own, times
        n_water/n_air behind a flat port (paraxial magnification of the window)."""
        f = float(self.p_l[0])
        if len(self.h_l):
            f /= float(self.h_l[6])                    # h[6] = n_air / n_water
        return f

    @property
    def T_HL(self) -> np.ndarray:
        """The left camera in Σ_H (X_H = T_HL X_L)."""
        T = np.eye(4)
        T[:3, :3] = self.T_LH[:3, :3].T
        T[:3, 3] = -self.T_LH[:3, :3].T @ self.T_LH[:3, 3]
        return T

    @property
    def R_LH(self) -> np.ndarray:
        return np.ascontiguousarray(self.T_LH[:3, :3])

    @property
    def t_LH(self) -> np.ndarray:
        return np.ascontiguousarray(self.T_LH[:3, 3])

    @property
    def M_RH(self) -> np.ndarray:
        """Rotation of X_R = M_RH X_H + c_RH."""
        return np.ascontiguousarray(self.R_RL @ self.R_LH)

    @property
    def c_RH(self) -> np.ndarray:
        return np.ascontiguousarray(self.R_RL @ self.t_LH + self.t_RL)
