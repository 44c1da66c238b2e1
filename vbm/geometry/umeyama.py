"""Least-squares similarity alignment of two point sets (Umeyama 1991), as evo computes it."""
from __future__ import annotations

import numpy as np

from vbm.errors import DataError


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True,
                      names: tuple[str, str] = ("source", "target")) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, c) minimising sum ||dst_i - (c R src_i + t)||² over points [N,3].

    Umeyama, IEEE PAMI 13(4) 1991, eqs. 38–42; the scale is c = trace(D S) / σ²_src,
    exactly as ``evo.core.geometry.umeyama_alignment``. Raises DataError for fewer than
    3 points or a degenerate (rank < 2) configuration, where the answer is not unique; each
    point set is checked on its own (``names`` say which one in the message), since a
    constant ``dst`` makes the cross-covariance vanish without any singular-value ratio
    showing it (the scale would come out ~1e-30 and every error ~0).
    """
    x = np.asarray(src, dtype=float).T  # 3×N, evo's layout
    y = np.asarray(dst, dtype=float).T
    if x.shape != y.shape or x.shape[0] != 3:
        raise DataError(f"alignment needs two [N,3] point sets of equal size, got {src.shape} and {dst.shape}")
    m, n = x.shape
    if n < 3:
        raise DataError(f"alignment needs at least 3 matched poses, got {n}")
    mean_x = x.mean(axis=1)
    mean_y = y.mean(axis=1)
    for name, pts, mean in ((names[0], x, mean_x), (names[1], y, mean_y)):
        spread = np.linalg.svd(pts - mean[:, None], compute_uv=False) / np.sqrt(n)  # rms extent per axis
        # a nanometre over the coordinates' magnitude: rounding noise of equal points, not motion
        if not np.all(np.isfinite(spread)) or spread[1] <= 1e-9 * max(1.0, float(np.abs(mean).max())):
            what = "all equal" if spread[0] <= 1e-9 * max(1.0, float(np.abs(mean).max())) else "collinear"
            raise DataError(f"alignment is degenerate: the {name} positions are {what} "
                            f"(rms spread {float(spread[0]):.3g} along their main axis)")
    sigma_x = 1.0 / n * (np.linalg.norm(x - mean_x[:, None]) ** 2)
    # evo sums the outer products in a Python loop; one matrix product is the same sum
    # (to ~1e-15 relative) and scales to millions of poses.
    cov_xy = ((y - mean_y[:, None]) @ (x - mean_x[:, None]).T) / n
    u, d, v = np.linalg.svd(cov_xy)
    scale_ref = max(np.abs(d[0]), np.finfo(float).tiny)
    if np.count_nonzero(d > 1e-12 * scale_ref) < m - 1 or sigma_x <= 1e-300:
        raise DataError("alignment is degenerate: the matched positions are all equal or collinear")
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:
        s[m - 1, m - 1] = -1
    r = u.dot(s).dot(v)
    c = 1.0 / sigma_x * np.trace(np.diag(d).dot(s)) if with_scale else 1.0
    t = mean_y - np.multiply(c, r.dot(mean_x))
    return r, t, float(c)
