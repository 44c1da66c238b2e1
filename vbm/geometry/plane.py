"""A plane fitted to 3-D points, seen from the origin (a camera's centre in its own frame)."""
from __future__ import annotations

import numpy as np


def plane_from_origin(P: np.ndarray) -> tuple[float, np.ndarray, float, int]:
    """Least-squares plane through points ``P`` [N,3] (total least squares: the normal is the
    smallest singular vector of the centred points) as (distance of the origin to it, unit
    normal, robust spread of the points about it relative to that distance — 1.4826 × the median
    absolute residual, a Gaussian σ — and the number of points). Used to take the scale of two
    maps from the seabed seen by one shared camera (vbm.slam.atlas, vbm.slam.registration)."""
    c = P.mean(0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][2]
    d = abs(float(c @ n))
    r = (P - c) @ n
    return d, n, 1.4826 * float(np.median(np.abs(r))) / max(d, 1e-12), len(P)
