"""SO(3), SE(3) and Sim(3): exp/log maps, composition and inversion, vectorised over leading axes.

Conventions: tangent vectors put translation first, ``xi = (rho, omega)`` for SE(3) and
``(rho, omega, sigma)`` for Sim(3) with scale ``s = exp(sigma)``. Poses are 4×4 homogeneous
matrices; a Sim(3) matrix is ``[[s R, t], [0, 1]]``. Formulas: Barfoot, *State Estimation for
Robotics* (2017) §7.1 for SE(3); Strasdat's thesis (2012) App. A for Sim(3).
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-10


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices [...,3,3] with hat(w) @ v == cross(w, v)."""
    w = np.asarray(w, dtype=float)
    O = np.zeros(w.shape[:-1] + (3, 3))
    O[..., 0, 1], O[..., 0, 2] = -w[..., 2], w[..., 1]
    O[..., 1, 0], O[..., 1, 2] = w[..., 2], -w[..., 0]
    O[..., 2, 0], O[..., 2, 1] = -w[..., 1], w[..., 0]
    return O


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (uses the antisymmetric part)."""
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                           W[..., 1, 0] - W[..., 0, 1]], axis=-1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation matrices [...,3,3] from axis-angle vectors [...,3]."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors [...,3] (angle in [0, π]) from rotation matrices [...,3,3]."""
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    v = vee(R)  # = sin(th) * axis
    th = np.arctan2(np.linalg.norm(v, axis=-1), cos)  # well-conditioned at 0 and π, unlike arccos
    out = np.empty(R.shape[:-2] + (3,))
    small = th < 1e-6
    near_pi = th > np.pi - 1e-4
    regular = ~small & ~near_pi
    out[small] = v[small] * (1.0 + th[small, None] ** 2 / 6.0)
    out[regular] = v[regular] * (th[regular] / np.sin(th[regular]))[:, None]
    if np.any(near_pi):
        # axis from the symmetric part: (R + R^T)/2 = cos I + (1 - cos) a a^T; sign from vee
        Rp = R[near_pi]
        c = cos[near_pi][:, None, None]
        B = ((Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - c * np.eye(3)) / (1.0 - c)
        idx = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        col = np.take_along_axis(B, idx[:, None, None].repeat(3, axis=1), axis=2)[..., 0]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sgn = np.sign(np.sum(axis * v[near_pi], axis=-1))
        sgn[sgn == 0] = 1.0
        out[near_pi] = axis * (sgn * th[near_pi])[:, None]
    return out


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    c = np.where(small, 1.0 / 6.0 - th**2 / 120.0, (ths - np.sin(ths)) / ths**3)
    return np.eye(3) + b * W + c * (W @ W)


def make_pose(R: np.ndarray, t: np.ndarray, scale: float | np.ndarray = 1.0) -> np.ndarray:
    """4×4 matrices [...,4,4] = [[scale R, t], [0, 1]]."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = np.asarray(scale, dtype=float)[..., None, None] * R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential: 4×4 poses from tangent vectors [...,6] = (rho, omega)."""
    xi = np.asarray(xi, dtype=float)
    rho, w = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    t = (_so3_left_jacobian(w) @ rho[..., None])[..., 0]
    return make_pose(R, t)


def se3_log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm: tangent vectors [...,6] = (rho, omega) of 4×4 rigid poses."""
    T = np.asarray(T, dtype=float)
    w = so3_log(T[..., :3, :3])
    rho = np.linalg.solve(_so3_left_jacobian(w), T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, w], axis=-1)


def _sim3_V(w: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """The matrix V with t = V rho in exp of sim(3) (Strasdat 2012, eq. A.xx).

    V = A I + B W + C W², integrating exp(sigma u) exp(u W) over u in [0, 1].
    Evaluated by Gauss–Legendre quadrature: exact to machine precision for the smooth
    integrand and free of the removable singularities of the closed form.
    """
    nodes, weights = np.polynomial.legendre.leggauss(24)
    u = 0.5 * (nodes + 1.0)
    wts = 0.5 * weights
    W = hat(w)
    th = np.linalg.norm(w, axis=-1)[..., None]
    sig = np.asarray(sigma, dtype=float)[..., None]
    es = np.exp(sig * u)  # [..., K]
    uth = u * th
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    sin_t = np.where(small, u, np.sin(uth) / ths)
    omc = np.where(small, u**2 / 2.0, (1.0 - np.cos(uth)) / ths**2)
    A = np.sum(wts * es, axis=-1)[..., None, None]
    B = np.sum(wts * es * sin_t, axis=-1)[..., None, None]
    C = np.sum(wts * es * omc, axis=-1)[..., None, None]
    return A * np.eye(3) + B * W + C * (W @ W)


def sim3_exp(xi: np.ndarray) -> np.ndarray:
    """Sim(3) exponential: 4×4 matrices [[sR, t], [0, 1]] from [...,7] = (rho, omega, sigma)."""
    xi = np.asarray(xi, dtype=float)
    rho, w, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6]
    R = so3_exp(w)
    t = (_sim3_V(w, sigma) @ rho[..., None])[..., 0]
    return make_pose(R, t, np.exp(sigma))


def sim3_log(S: np.ndarray) -> np.ndarray:
    """Sim(3) logarithm: [...,7] = (rho, omega, sigma) of [[sR, t], [0, 1]] matrices."""
    S = np.asarray(S, dtype=float)
    R, s = sim3_split(S)[:2]
    w = so3_log(R)
    sigma = np.log(s)
    rho = np.linalg.solve(_sim3_V(w, sigma), S[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, w, sigma[..., None]], axis=-1)


def sim3_split(S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, scale, t) of Sim(3) or SE(3) matrices; scale = cube root of det of the 3×3 block."""
    S = np.asarray(S, dtype=float)
    sR = S[..., :3, :3]
    s = np.cbrt(np.linalg.det(sR))
    return sR / s[..., None, None], s, S[..., :3, 3]


def pose_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of SE(3) or Sim(3) matrices [...,4,4] without a general matrix inverse."""
    R, s, t = sim3_split(T)
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -(Rt @ t[..., None])[..., 0] / s[..., None], 1.0 / s)


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Product T1 @ T2 @ ... of pose matrices (broadcasting over leading axes)."""
    out = np.asarray(Ts[0], dtype=float)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 SE(3)/Sim(3) matrix to points [N,3]."""
    T = np.asarray(T, dtype=float)
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle(s) in radians in [0, π] of rotation matrices [...,3,3]."""
    cos = (np.trace(np.asarray(R, float), axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))
