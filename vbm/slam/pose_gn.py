"""A camera pose by Gauss–Newton on normalised reprojection errors (compiled), for tracking and the refinement."""
from __future__ import annotations

import numpy as np
from numba import njit


def pose_gauss_newton(T_cw: np.ndarray, X: np.ndarray, xn: np.ndarray, iterations: int,
                      tol: float = 1e-10) -> np.ndarray:
    """Least-squares pose on normalised reprojection errors by Gauss–Newton.

    The cost OpenCV's ``solvePnPRefineLM`` (K = I) minimises, from a start near its minimum (a
    tracked pose): a left perturbation exp(δ)·T, δ = (ω, v), with the pinhole Jacobian
    d(x/z, y/z)/dδ (Hartley–Zisserman; Barfoot, State Estimation 7.1); a step that raises the
    cost is halved (at most 4 times), and it stops when the step is below ``tol``. Compiled
    (``_gauss_newton``): the refinement calls this ~1,500 times on ~2,000 points, where numpy's
    N×6 temporaries and per-step calls cost ~2.5 of the pass's ~25 s CPU (reef_lens 450 frames),
    and tracking's ``estimate_pose`` once or twice per frame (AQUALOC, ~400 points: OpenCV's LM
    0.46 ms, this 0.08 ms, at a cost lower by 1e-13 to 2e-10 relative on all 78 of its frames).
    """
    R, t = _gauss_newton(np.ascontiguousarray(T_cw[:3, :3], np.float64),
                         np.ascontiguousarray(T_cw[:3, 3], np.float64), X, xn, int(iterations), float(tol))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _gauss_newton(R: np.ndarray, t: np.ndarray, X: np.ndarray, xn: np.ndarray, iterations: int,
                  tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``pose_gauss_newton``'s iterations on (R, t); the normal equations of each step are those
    summed at the previous step's end point (one pass over the points per step)."""
    A, g = np.empty((6, 6)), np.empty(6)
    A1, g1 = np.empty((6, 6)), np.empty(6)
    R1, t1 = np.empty((3, 3)), np.empty(3)
    cost = _normal_equations(R, t, X, xn, A, g)
    for _ in range(max(0, iterations)):
        d = _solve_spd6(A, g)
        if not np.all(np.isfinite(d)):
            break
        accepted = False
        for _ in range(5):
            dR = _rodrigues(-d[0], -d[1], -d[2])
            for r in range(3):
                for c in range(3):
                    R1[r, c] = dR[r, 0] * R[0, c] + dR[r, 1] * R[1, c] + dR[r, 2] * R[2, c]
                t1[r] = dR[r, 0] * t[0] + dR[r, 1] * t[1] + dR[r, 2] * t[2] - d[3 + r]
            c1 = _normal_equations(R1, t1, X, xn, A1, g1)
            if c1 <= cost * (1.0 + 1e-9):    # (at the minimum the cost changes by rounding only)
                accepted = True
                break
            d = 0.5 * d
        if not accepted:
            break
        R, R1, t, t1, A, A1, g, g1 = R1, R, t1, t, A1, A, g1, g
        cost = c1
        if np.sqrt(np.sum(d * d)) < tol:
            break
    return R.copy(), t.copy()


@njit(cache=True, nogil=True, error_model="numpy")
def _solve_spd6(A: np.ndarray, g: np.ndarray) -> np.ndarray:
    """x with A x = g for the 6×6 JᵀJ by Cholesky; nan when A is not positive definite (a degenerate view)."""
    L = np.zeros((6, 6))
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.full(6, np.nan)
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    y = np.empty(6)
    for i in range(6):
        s = g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(6)
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(cache=True, nogil=True)
def _rodrigues(wx: float, wy: float, wz: float) -> np.ndarray:
    """The rotation exp([ω]×) (Rodrigues' formula, as cv2.Rodrigues)."""
    th = np.sqrt(wx * wx + wy * wy + wz * wz)
    K = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    a, b = np.sin(th) / th, (1.0 - np.cos(th)) / (th * th)
    return np.eye(3) + a * K + b * (K @ K)


@njit(cache=True, nogil=True, error_model="numpy")
def _normal_equations(R: np.ndarray, t: np.ndarray, X: np.ndarray, xn: np.ndarray, A: np.ndarray,
                      g: np.ndarray) -> float:
    """The cost Σ ‖r‖² (inf or nan with a point behind the camera, as numpy's) and, in ``A`` and ``g``,
    JᵀJ and Jᵀr of the residuals r = (a, b) − xn, a = x/z, b = y/z, over δ = (ω, v):
    d a/dδ = (−ab, 1 + a², −b, 1/z, 0, −a/z), d b/dδ = (−1 − b², ab, a, 0, 1/z, −b/z)."""
    cost = 0.0
    A[:] = 0.0
    g[:] = 0.0
    ju = np.empty(6)
    jv = np.empty(6)
    for i in range(X.shape[0]):
        px = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        py = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        pz = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        iz = 1.0 / pz
        a, b = px * iz, py * iz
        ab = a * b
        ju[0], ju[1], ju[2], ju[3], ju[4], ju[5] = -ab, 1.0 + a * a, -b, iz, 0.0, -a * iz
        jv[0], jv[1], jv[2], jv[3], jv[4], jv[5] = -1.0 - b * b, ab, a, 0.0, iz, -b * iz
        ru, rv = a - xn[i, 0], b - xn[i, 1]
        cost += ru * ru + rv * rv
        for r in range(6):
            g[r] += ju[r] * ru + jv[r] * rv
            for c in range(r, 6):
                A[r, c] += ju[r] * ju[c] + jv[r] * jv[c]
    for r in range(6):
        for c in range(r):
            A[r, c] = A[c, r]
    return cost
