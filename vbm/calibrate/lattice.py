"""Growing a partial board from a verified seed grid, corner by corner, along the board's lattice.

A hand over the board, tape or the image border leave a board that no detector returns whole:
the classic detector needs the full pattern, and SB asked for a sub-board often returns a grid of
every other corner (two squares apart) or stops short. Here a small verified grid (the seed) is
grown: the lattice of the corners found so far is fitted (``verify.fit_lattice``: homography +
radial term, the same model the verification uses), its next corners are predicted, refined with
cornerSubPix at full resolution and kept only when each is a chessboard saddle point of the right
colour phase — the quadrant colours alternate with the lattice parity as on the seed, the ring
around it crosses its mid level four times, the segments to its accepted neighbours are square
edges, and the refined corner sits where the lattice predicts it. Past a board's last inner
corners the outer squares meet the print's margin (two quadrants the same colour: no saddle), so
growth stops at the board's edge; under a hand or outside the image the checks fail too.

A seed that is every other corner (``densify``) is first filled in: its lattice at half steps.
The grown set never spans more corners than the board; a pattern found to go on beyond that is
another (larger) board, and the growth is refused.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from vbm.calibrate.verify import (fit_lattice, lattice_points, quadrant_contrast, ring_crossings,
                                  segment_contrast, verify_grid)

# (points [n, 2] float64 px, spacing [n] px) -> refined points [n, 2]
Refiner = Callable[[np.ndarray, np.ndarray], np.ndarray]

_STEPS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])


@dataclass
class Grown:
    """A grown partial board: lattice coordinates ``ij`` [n, 2] (row, column; from 0) of the
    ``corners`` [n, 2] px, the lattice fit's RMS (px), and how many corners were added to the seed."""

    ij: np.ndarray
    corners: np.ndarray
    residual: float
    added: int


def _local_vectors(fit, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectors to the next corner along a row (u) and down a column (v) at lattice points X
    [n, 2] (column, row): central differences of the fitted lattice."""
    dx, dy = np.array([0.5, 0.0]), np.array([0.0, 0.5])
    u = lattice_points(fit, X + dx) - lattice_points(fit, X - dx)
    v = lattice_points(fit, X + dy) - lattice_points(fit, X - dy)
    return u, v


# A detector asked for a sub-board may return a sub-lattice of the board's corners (every other
# corner along a row, a column, both, or a sheared version): the board's corners are then the
# grid's points plus some of its half-step offsets (for an index-2 sub-lattice S of the board's
# lattice Z², 2Z² ⊂ S, so Z² ⊂ ½S: exactly one of these cosets holds the missing corners; every
# other corner both ways holds all three).
_COSETS = {"half a column step": (0.5, 0.0), "half a row step": (0.0, 0.5), "half a diagonal": (0.5, 0.5)}
_COSET_BASES = {"half a column step": ((0.5, 0.0), (0.0, 1.0)), "half a row step": ((1.0, 0.0), (0.0, 0.5)),
                "half a diagonal": ((0.5, 0.5), (0.5, -0.5))}


def _reduce(b1: np.ndarray, b2: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lagrange–Gauss reduction of the lattice basis (b1, b2) under the metric G: the two shortest
    independent lattice vectors. On a board seen at up to ~60° tilt those are its square edges (the
    diagonals are longer)."""
    def n2(x):
        return float(x @ G @ x)
    if n2(b1) < n2(b2):
        b1, b2 = b2, b1
    for _ in range(32):
        m = np.round(float(b1 @ G @ b2) / n2(b2))
        b1 = b1 - m * b2
        if n2(b1) >= n2(b2):
            break
        b1, b2 = b2, b1
    return b2, b1


def densify(gray: np.ndarray, g: np.ndarray, refine: Refiner, cfg: dict[str, Any]
            ) -> tuple[np.ndarray, np.ndarray, str] | None:
    """The board corners a grid ``g`` [r, c, 2] of a sub-lattice stands for (see ``_COSETS``):
    (lattice ij [n, 2] (row, column) along the board's square edges, corners [n, 2], which half
    steps were added), or None when no half-step offset of the grid's points is a saddle point
    often enough (``growth.densify_min_fraction``: a hand may hide some). The corners are checked
    again by ``grow``."""
    r, c = g.shape[:2]
    jj, ii = np.meshgrid(np.arange(c, dtype=float), np.arange(r, dtype=float))
    S0 = np.column_stack([jj.ravel(), ii.ravel()])
    size = (gray.shape[1], gray.shape[0])
    fit = fit_lattice(S0, g.reshape(-1, 2), size, cfg)
    if fit is None:
        return None
    gc = dict(cfg.get("growth", {}))
    min_frac = float(gc.get("densify_min_fraction", 0.6))
    max_shift = float(gc.get("max_shift_ratio", 0.2))
    ring_r, ring_min, ring_n = float(cfg.get("ring_radius", 0.3)), float(cfg.get("ring_min_px", 2.0)), \
        int(cfg.get("ring_samples", 24))
    passed: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
    for name, h in _COSETS.items():
        S = S0 + np.array(h)
        S = S[np.all(S <= np.array([c - 1, r - 1]) + 1e-9, axis=1)]
        if not len(S):
            continue
        pred = lattice_points(fit, S)
        du = lattice_points(fit, S + [0.25, 0.0]) - lattice_points(fit, S - [0.25, 0.0])
        dv = lattice_points(fit, S + [0.0, 0.25]) - lattice_points(fit, S - [0.0, 0.25])
        spacing = np.minimum(np.linalg.norm(du, axis=1), np.linalg.norm(dv, axis=1))   # ≤ the board's
        q = refine(pred, spacing)
        ok = np.linalg.norm(q - pred, axis=1) <= max_shift * spacing
        ok &= ring_crossings(gray, q, np.maximum(ring_r * spacing, ring_min), ring_n) == 4
        if ok.mean() >= min_frac:
            passed[name] = (float(ok.mean()), S[ok], q[ok])
    if not passed:
        return None
    if len(passed) == 3:                                  # every other corner both ways
        basis, how = ((0.5, 0.0), (0.0, 0.5)), "every other corner"
    else:
        how = max(passed, key=lambda k: passed[k][0])
        basis = _COSET_BASES[how]
        passed = {how: passed[how]}
    S = np.concatenate([S0] + [v[1] for v in passed.values()])
    xy = np.concatenate([g.reshape(-1, 2)] + [v[2] for v in passed.values()])
    # the board's square edges: the shortest lattice vectors in the image (metric J^T J of the
    # fitted lattice at the grid's centre)
    m = S0.mean(axis=0)
    J = np.column_stack([(lattice_points(fit, m + [0.5, 0.0]) - lattice_points(fit, m - [0.5, 0.0]))[0],
                         (lattice_points(fit, m + [0.0, 0.5]) - lattice_points(fit, m - [0.0, 0.5]))[0]])
    b1, b2 = _reduce(np.array(basis[0]), np.array(basis[1]), J.T @ J)
    # Under strong foreshortening and shear a diagonal can be shorter than a square's edge: of the
    # reduced basis and its neighbours (same lattice), the one whose steps are square edges
    # (dark on one side, bright on the other: ``segment_contrast``) is the board's.
    lim = float(cfg.get("min_contrast", 6.0))
    best_basis, best_score = None, -1.0
    for e1, e2 in ((b1, b2), (b1 + b2, b2), (b1 - b2, b2), (b1, b2 + b1), (b1, b2 - b1)):
        k = np.linalg.solve(np.column_stack([e1, e2]), S.T).T
        kr = np.round(k)
        good = np.all(np.abs(k - kr) < 1e-6, axis=1)
        at = {(int(a), int(b)): p for (a, b), p in zip(kr[good], xy[good])}
        p0, p1 = [], []
        for (a, b), p in at.items():
            for nb in ((a + 1, b), (a, b + 1)):
                if nb in at:
                    p0.append(p)
                    p1.append(at[nb])
        if not p0:
            continue
        d = segment_contrast(gray, np.array(p0), np.array(p1), cfg)
        score = float(np.mean(np.all(d > lim, axis=1) | np.all(d < -lim, axis=1)))
        if score > best_score:
            best_basis, best_score = (e1, e2), score
    if best_basis is None:
        return None
    k = np.linalg.solve(np.column_stack(best_basis), S.T).T     # board (column, row) of each point
    kr = np.round(k)
    good = np.all(np.abs(k - kr) < 1e-6, axis=1)
    ij = kr[good][:, ::-1].astype(np.int64)
    return ij - ij.min(axis=0), xy[good], how


def grid_points(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lattice ij [n, 2] (row, column), corners [n, 2]) of a rectangular grid [r, c, 2]."""
    ii, jj = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    return np.column_stack([ii.ravel(), jj.ravel()]).astype(np.int64), g.reshape(-1, 2).astype(np.float64)


def grow(gray: np.ndarray, seed_ij: np.ndarray, seed_pts: np.ndarray, pattern: tuple[int, int],
         refine: Refiner, cfg: dict[str, Any], why: list[str] | None = None) -> Grown | None:
    """Grow the seed corners ``seed_pts`` [n, 2] (full-resolution px) at lattice ``seed_ij`` [n, 2]
    (row, column) over the board of ``pattern`` = (cols, rows) inner corners; see the module
    docstring. Seed corners that are not saddle points of the seed's colour phase are dropped
    first. ``cfg`` is the ``verification:`` section of configs/calibrate.yaml (its ``growth``
    keys). None when the pattern goes on beyond the board's size (another board), or fewer than
    ``growth.min_seed`` seed corners pass."""
    size = (gray.shape[1], gray.shape[0])
    h, w = gray.shape[:2]
    gc = dict(cfg.get("growth", {}))
    max_shift = float(gc.get("max_shift_ratio", 0.2))
    beyond_max = int(gc.get("beyond_max", 2))
    min_seed = int(gc.get("min_seed", 6))
    inner_r = float(gc.get("inner_ring_radius", 0.15))
    min_ratio = float(cfg.get("min_contrast_ratio", 0.35))
    min_abs = float(cfg.get("min_contrast", 6.0))
    spread_ratio = float(cfg.get("max_spread_ratio", 0.6))
    ring_r, ring_min, ring_n = float(cfg.get("ring_radius", 0.3)), float(cfg.get("ring_min_px", 2.0)), \
        int(cfg.get("ring_samples", 24))
    ij0 = np.asarray(seed_ij, dtype=np.int64)
    xy0 = np.asarray(seed_pts, dtype=np.float64)
    if len(ij0) < min_seed:
        return None

    def lat(ij: np.ndarray) -> np.ndarray:
        return np.asarray(ij, dtype=float)[:, ::-1]       # (row, column) -> lattice (column, row)

    fit = fit_lattice(lat(ij0), xy0, size, cfg)
    if fit is None:
        return None
    # the seed's colour phase and contrast: every corner must continue them
    u0, v0 = _local_vectors(fit, lat(ij0))
    con0, spread0 = quadrant_contrast(gray, xy0, u0, v0)
    par0 = np.where(ij0.sum(axis=1) % 2 == 0, 1.0, -1.0)
    if not np.isfinite(con0).any():
        return None
    phase = float(np.sign(np.nanmedian(con0 * par0)))
    ref = float(np.nanmedian(np.abs(con0)))

    def saddle_ok(q, u, v, par) -> np.ndarray:
        con, spread = quadrant_contrast(gray, q, u, v)
        mag = np.abs(con)
        spacing = np.minimum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1))
        ok = np.isfinite(con) & (np.sign(con * par) == phase) & (mag >= min_ratio * ref) & (mag >= min_abs) \
            & (spread <= spread_ratio * mag)
        ok &= ring_crossings(gray, q, np.maximum(ring_r * spacing, ring_min), ring_n) == 4
        # and on a ring half as wide: just past a board's last inner corners it stays inside the
        # print's white margin (2 crossings) even where tape or a plate beyond mimic more squares
        return ok & (ring_crossings(gray, q, np.maximum(inner_r * spacing, ring_min), ring_n) == 4)

    keep = saddle_ok(xy0, u0, v0, par0)
    why = why if why is not None else []
    if keep.sum() < min_seed:
        why.append(f"only {int(keep.sum())} of the seed's {len(keep)} corners pass the per-corner checks")
        return None
    pts: dict[tuple[int, int], np.ndarray] = {(int(i), int(j)): p for (i, j), p in zip(ij0[keep], xy0[keep])}
    segs = [(p, pts[(i + di, j + dj)]) for (i, j), p in pts.items() for di, dj in ((0, 1), (1, 0))
            if (i + di, j + dj) in pts]
    if not segs:
        return None
    seg0 = np.abs(segment_contrast(gray, np.array([a for a, _ in segs]), np.array([b for _, b in segs]), cfg))
    edge_lim = max(min_ratio * float(np.nanmedian(seg0)), min_abs)
    failed: set[tuple[int, int]] = set()
    beyond: set[tuple[int, int]] = set()     # corners of the pattern found beyond the board's size

    def fits_board(keys) -> bool:
        a = np.array(list(keys))
        span_i, span_j = np.ptp(a[:, 0]) + 1, np.ptp(a[:, 1]) + 1
        return (span_j <= pattern[0] and span_i <= pattern[1]) or (span_j <= pattern[1] and span_i <= pattern[0])

    if not fits_board(pts):
        why.append("the seed is larger than the board")
        return None
    fit = fit_lattice(lat(np.array(list(pts))), np.array(list(pts.values())), size, cfg, start=fit) or fit
    for _ in range(sum(pattern) + 2):
        front = sorted({(i + di, j + dj) for (i, j) in pts for di, dj in _STEPS} - set(pts) - failed - beyond)
        if not front:
            break
        cand = np.array(front, dtype=np.int64)
        X = lat(cand)
        pred = lattice_points(fit, X)
        u, v = _local_vectors(fit, X)
        spacing = np.minimum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1))
        reach = 0.8 * (np.abs(u) + np.abs(v)).max(axis=1)   # the quadrant samples stay inside the image
        ok = (pred[:, 0] >= reach) & (pred[:, 0] <= w - 1 - reach) & (pred[:, 1] >= reach) & \
            (pred[:, 1] <= h - 1 - reach) & (spacing >= 2 * ring_min)
        q = pred.copy()
        if ok.any():
            q[ok] = refine(pred[ok], spacing[ok])
            par = np.where(cand.sum(axis=1) % 2 == 0, 1.0, -1.0)
            ok &= np.linalg.norm(q - pred, axis=1) <= max_shift * spacing
            ok[ok] &= saddle_ok(q[ok], u[ok], v[ok], par[ok])
        added = False
        for k in np.flatnonzero(ok):
            i, j = (int(t) for t in cand[k])
            nb = [pts[(i + di, j + dj)] for di, dj in _STEPS if (i + di, j + dj) in pts]
            d = segment_contrast(gray, np.repeat(q[k][None], len(nb), 0), np.array(nb), cfg)
            if not np.all(np.all(d > edge_lim, axis=1) | np.all(d < -edge_lim, axis=1)):
                ok[k] = False
        for k, key in enumerate(front):
            if not ok[k]:
                failed.add(key)
            elif fits_board(list(pts) + [key]):
                pts[key] = q[k]
                added = True
            else:
                beyond.add(key)
        if len(beyond) > beyond_max:
            why.append(f"the pattern goes on beyond the board's size ({len(beyond)} corners)")
            return None
        if not added:
            break
        fit = fit_lattice(lat(np.array(list(pts))), np.array(list(pts.values())), size, cfg, start=fit) or fit
    keys = sorted(pts)
    ij = np.array(keys, dtype=np.int64)
    xy = np.array([pts[k] for k in keys])
    fit = fit_lattice(lat(ij), xy, size, cfg, start=fit)
    if fit is None:
        return None
    res = np.linalg.norm(lattice_points(fit, lat(ij)) - xy, axis=1)
    u, v = _local_vectors(fit, lat(ij))
    spacing = np.minimum(np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1))
    lim = np.maximum(np.minimum(float(cfg.get("max_residual_ratio", 0.08)) * spacing,
                                float(cfg.get("max_residual_median_factor", 4.0)) * float(np.median(res))),
                     float(gc.get("max_residual_min_px", cfg.get("max_residual_min_px", 0.75))))
    ok = res <= lim
    ij, xy = ij[ok], xy[ok]
    ij = ij - ij.min(axis=0)
    return Grown(ij, xy, float(np.sqrt(np.mean(res[ok] ** 2))), int(len(ij) - len(ij0)))
