"""Pose-graph (essential-graph) optimisation of keyframe similarities, for loop correction.

ORB-SLAM §VII-D (Strasdat et al., "Scale drift-aware large scale monocular SLAM", RSS 2010):
each keyframe i is a similarity S_i (world → camera, [[s R, t], [0, 1]]); each edge (i, j)
holds the relative similarity S_ij = S_i S_j⁻¹ measured before the loop was found (or, for a
loop edge, after its correction), and the optimisation minimises Σ |r_ij|² with
r_ij = (t, ω, log s) of S_ij⁻¹ S_i S_j⁻¹ (identity information, as ORB-SLAM). The graph is
the essential graph: a spanning tree of the covisibility graph, the covisibility edges with
many shared points, and every loop edge found so far — so a second loop is spread along the
graph without bending what an earlier loop straightened.

Solved by Levenberg–Marquardt on the sparse normal equations; each edge's 7×14 Jacobian
block comes from central differences of its own residual, batched over all edges (28
evaluations per iteration, whatever the graph's size).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import minimum_spanning_tree
from scipy.sparse.linalg import spsolve

from vbm.geometry.lie import make_pose, sim3_split, so3_exp, so3_log


@dataclass
class PoseGraphResult:
    """Optimised similarities [K,4,4] and the cost (½ Σ |r|²) before and after."""

    S: np.ndarray
    cost_before: float
    cost_after: float
    iterations: int


def _residuals(Si: np.ndarray, Sj: np.ndarray, Minv: np.ndarray) -> np.ndarray:
    """(t, ω, log s) of S_ij⁻¹ S_i S_j⁻¹ per edge [E,7]: zero when the edge agrees."""
    E = Minv @ Si @ np.linalg.inv(Sj)
    R, s, t = sim3_split(E)
    return np.concatenate([t, so3_log(R), np.log(s)[:, None]], axis=1)


def _delta(x: np.ndarray) -> np.ndarray:
    """Left perturbation [...,4,4] of a similarity by x = (ρ, ω, σ): [[e^σ exp(ω), ρ], [0, 1]]."""
    return make_pose(so3_exp(x[..., 3:6]), x[..., :3], np.exp(x[..., 6]))


def essential_graph(kf_ids: list[int], covis: dict[int, dict[int, int]], min_shared: int,
                    loop_edges: set[tuple[int, int]]) -> np.ndarray:
    """Edges [E,2] (indices into ``kf_ids``): a maximum spanning tree of the covisibility weights,
    covisibility edges with ≥ ``min_shared`` shared points, and the loop edges among ``kf_ids``."""
    index = {k: i for i, k in enumerate(kf_ids)}
    rows, cols, w = [], [], []
    for k in kf_ids:
        for k2, n in covis.get(k, {}).items():
            if k2 in index and index[k2] > index[k] and n > 0:
                rows.append(index[k])
                cols.append(index[k2])
                w.append(n)
    K = len(kf_ids)
    edges: set[tuple[int, int]] = set()
    if rows:
        W = sp.coo_matrix((-np.asarray(w, float), (rows, cols)), shape=(K, K)).tocsr()
        tree = minimum_spanning_tree(W).tocoo()     # negative weights: the maximum spanning tree
        edges.update(zip(tree.row.tolist(), tree.col.tolist()))
        strong = np.asarray(w) >= min_shared
        edges.update(zip(np.asarray(rows)[strong].tolist(), np.asarray(cols)[strong].tolist()))
    for a, b in loop_edges:
        if a in index and b in index and a != b:
            edges.add((index[a], index[b]))
    return np.array(sorted((min(a, b), max(a, b)) for a, b in edges), np.int64).reshape(-1, 2)


def optimize_pose_graph(S0: np.ndarray, edges: np.ndarray, measured: np.ndarray, fixed: np.ndarray,
                        iterations: int = 20, tol: float = 1e-10) -> PoseGraphResult:
    """Similarities S [K,4,4] that best agree with the edges' measurements S_ij ≈ S_i S_j⁻¹.

    ``S0`` is the start; ``fixed`` [K] marks nodes that keep their start value (the gauge).
    """
    S = np.array(S0, float)
    K = len(S)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    Minv = np.linalg.inv(np.asarray(measured, float).reshape(-1, 4, 4))
    i, j = edges[:, 0], edges[:, 1]
    free = ~np.asarray(fixed, bool)
    col_of = np.full(K, -1)
    col_of[free] = np.arange(int(free.sum()))
    n = 7 * int(free.sum())

    def cost(Sc: np.ndarray) -> float:
        return 0.5 * float(np.sum(_residuals(Sc[i], Sc[j], Minv) ** 2)) if len(edges) else 0.0

    c0 = cost(S)
    if not len(edges) or n == 0:
        return PoseGraphResult(S, c0, c0, 0)
    h = 1e-6
    eye7 = np.eye(7) * h
    c, lam, it = c0, 1e-4, 0
    for it in range(1, iterations + 1):
        r = _residuals(S[i], S[j], Minv)                                   # [E,7]
        Ji = np.empty((len(edges), 7, 7))
        Jj = np.empty((len(edges), 7, 7))
        for k in range(7):
            D_p, D_m = _delta(eye7[k]), _delta(-eye7[k])
            Ji[:, :, k] = (_residuals(D_p @ S[i], S[j], Minv) - _residuals(D_m @ S[i], S[j], Minv)) / (2 * h)
            Jj[:, :, k] = (_residuals(S[i], D_p @ S[j], Minv) - _residuals(S[i], D_m @ S[j], Minv)) / (2 * h)
        # sparse J [7E, n]: the two 7×7 blocks of each edge, at its free nodes' columns
        rows_l, cols_l, vals_l = [], [], []
        er = np.arange(len(edges))
        for node, J in ((i, Ji), (j, Jj)):
            ok = col_of[node] >= 0
            rr = (7 * er[ok])[:, None, None] + np.arange(7)[None, :, None]
            cc = (7 * col_of[node[ok]])[:, None, None] + np.arange(7)[None, None, :]
            rows_l.append(np.broadcast_to(rr, J[ok].shape).ravel())
            cols_l.append(np.broadcast_to(cc, J[ok].shape).ravel())
            vals_l.append(J[ok].ravel())
        J = sp.csr_matrix((np.concatenate(vals_l), (np.concatenate(rows_l), np.concatenate(cols_l))),
                          shape=(7 * len(edges), n))
        H = (J.T @ J).tocsc()
        g = J.T @ r.ravel()
        dH = H.diagonal()
        while True:
            A = H + sp.diags(lam * np.maximum(dH, 1e-12))
            dx = -spsolve(A, g)
            S_new = S.copy()
            S_new[free] = _delta(dx.reshape(-1, 7)) @ S[free]
            c_new = cost(S_new)
            if c_new < c:
                lam = max(lam / 10, 1e-9)
                break
            lam *= 10
            if lam > 1e8:
                return PoseGraphResult(S, c0, c, it)
        done = c - c_new < tol * max(c, 1e-300)
        S, c = S_new, c_new
        if done:
            break
    return PoseGraphResult(S, c0, c, it)
