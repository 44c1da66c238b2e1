"""numba kernels of the plane sweep (``vbm.dense.depth.plane_sweep``): the per-pixel arithmetic of
one plane, fused into one pass over the image instead of ~20 numpy passes.

Profiled on a 300-frame survey (65 keyframes, 320×240 depth images): the numpy arithmetic
between OpenCV's warps and box filters was the largest single cost of ``vbm map``.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def score_neighbour(m: np.ndarray, mu: np.ndarray, var: np.ndarray, inside: np.ndarray, own_best: np.ndarray,
                    own_k: np.ndarray, total: np.ndarray, count: np.ndarray, k: int, eps: np.float32) -> None:
    """ZNCC of one warped neighbour at plane ``k`` from its window sums ``m`` [h,w,3] = box(W, W², I·W):
    z = (E[IW] − E[I]E[W]) / sqrt(var_I var_W + eps), −1 outside the neighbour's image; the
    neighbour's own best plane is updated and, where the neighbour sees the pixel, z is added to
    the joint ``total`` and the view to ``count``."""
    h, w = mu.shape
    for y in range(h):
        for x in range(w):
            if inside[y, x]:
                mw = m[y, x, 0]
                vw = max(m[y, x, 1] - mw * mw, np.float32(0.0))
                z = (m[y, x, 2] - mu[y, x] * mw) / np.sqrt(var[y, x] * vw + eps)
                count[y, x] += np.float32(1.0)
                total[y, x] += z
            else:
                z = np.float32(-1.0)
            if z > own_best[y, x]:
                own_best[y, x] = z
                own_k[y, x] = k


@nb.njit(cache=True)
def keep_best_plane(total: np.ndarray, count: np.ndarray, best: np.ndarray, best_k: np.ndarray, left: np.ndarray,
                    right: np.ndarray, prev: np.ndarray, k: int, min_views: int) -> None:
    """The joint score of plane ``k`` (mean ZNCC over the neighbours that see the pixel there, −1
    where fewer than ``min_views`` do) against the best so far, keeping the scores of the planes
    either side of the best for the parabola; ``prev`` becomes this plane's score."""
    h, w = best.shape
    for y in range(h):
        for x in range(w):
            c = count[y, x]
            score = total[y, x] / c if c >= min_views else np.float32(-1.0)
            if k > 0 and best_k[y, x] == k - 1:
                right[y, x] = score
            if score > best[y, x]:
                best[y, x] = score
                best_k[y, x] = k
                left[y, x] = prev[y, x]
                right[y, x] = np.nan
            prev[y, x] = score
