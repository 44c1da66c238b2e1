"""Is a grid of detected corners a plausible view of a chessboard? Checks that do not trust the detector.

A detector (SB with ``CALIB_CB_LARGER`` in particular) can return rows of "corners" in the middle
of squares or along the edge of the plate the board is taped to. Each corner of a candidate grid
[rows, cols, 2] is checked three ways:

- **colour pattern**: the four squares around the corner (sampled at corner ± ½ the vectors to
  its neighbours) are two dark and two bright on the diagonals, with a contrast comparable to
  the rest of the board, and the dark diagonal alternates from corner to corner ((i + j) parity);
- **edges**: every segment between neighbouring corners is a square's edge, dark on one side and
  bright on the other along its whole length (not across a white margin);
- **saddle**: on a small ring around the corner the intensity crosses its mid level exactly four
  times (an X-junction; a corner of one square, an edge or a flat patch give 2 or 0);
- **geometry**: the grid is a homography of the board lattice plus radial distortion about the
  image centre (k1 r² + k2 r⁴: one term leaves 2-3 px of smooth misfit on a GoPro's wide lens); each corner's residual must be a small fraction of the local spacing,
  and rows and columns must run in one direction without folding.

Corners that fail are trimmed from the grid's border rows/columns (a board running out of the
image or under a hand); a failure left inside the grid rejects the whole detection.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares


@dataclass
class GridCheck:
    """Outcome of ``verify_grid``: the kept sub-grid (or None), where it sits in the input grid,
    the lattice-fit residual (px RMS) and, when rejected, why."""

    grid: np.ndarray | None                 # [r', c', 2] verified corners, or None
    offset: tuple[int, int] = (0, 0)        # (row, col) of grid[0, 0] in the input grid
    residual: float = float("inf")          # RMS of the homography + radial fit, px
    reason: str = ""                        # why the detection (or its trimmed part) was rejected
    failed: dict[str, int] = field(default_factory=dict)   # corners failing each check


def grid_shape(corners: np.ndarray, min_side: int = 2) -> tuple[int, int] | None:
    """(cols, rows) of a row-major corner list whose shape the detector did not say (SB with
    ``CALIB_CB_LARGER`` returns only the corners): the factorisation whose rows and columns are
    smoothest (smallest second differences relative to the spacing)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    n = len(c)
    best, best_score = None, np.inf
    for cols in range(min_side, n // min_side + 1):
        if n % cols:
            continue
        rows = n // cols
        if rows < min_side:
            continue
        g = c.reshape(rows, cols, 2)
        step = np.median(np.linalg.norm(np.diff(g, axis=1), axis=2))
        if not step > 0:
            continue
        d2 = [np.linalg.norm(np.diff(g, 2, axis=1), axis=2).max() if cols >= 3 else 0.0,
              np.linalg.norm(np.diff(g, 2, axis=0), axis=2).max() if rows >= 3 else 0.0]
        score = max(d2) / step
        if score < best_score:
            best, best_score = (cols, rows), score
    return best


def _neighbour_vectors(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner vectors to the next corner along a row (u) and down a column (v): central
    differences inside, one-sided on the border."""
    u = np.gradient(g, axis=1) if g.shape[1] > 1 else np.zeros_like(g)
    v = np.gradient(g, axis=0) if g.shape[0] > 1 else np.zeros_like(g)
    return u, v


def _sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear intensities of ``gray`` at pts [..., 2] (px; outside the image: NaN)."""
    p = pts.reshape(-1, 1, 2).astype(np.float32)
    vals = cv2.remap(gray, p[..., 0], p[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=-1.0).astype(np.float64).reshape(pts.shape[:-1])
    return np.where(vals < 0, np.nan, vals)


def quadrant_contrast(gray: np.ndarray, p: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At points p [..., 2] with neighbour vectors u, v (to the next corner along a row / down a
    column): (mean of the quadrants p + ½(u + v), p − ½(u + v) minus that of the other diagonal,
    the mean difference within a diagonal). Each quadrant is a 3×3-sample patch spanning ±0.15 of a
    square around its centre; NaN where a sample falls outside the image."""
    offs = np.array([-0.15, 0.0, 0.15])
    lead = p.shape[:-1]
    vals = {}
    for s in (1, -1):
        for t in (1, -1):
            q = p + 0.5 * (s * u + t * v)
            pts = q[..., None, None, :] + offs[:, None, None] * u[..., None, None, :] \
                + offs[None, :, None] * v[..., None, None, :]
            vals[(s, t)] = np.nanmean(_sample(gray, pts).reshape(*lead, -1), axis=-1)
    d1 = 0.5 * (vals[(1, 1)] + vals[(-1, -1)])
    d2 = 0.5 * (vals[(1, -1)] + vals[(-1, 1)])
    spread = 0.5 * (np.abs(vals[(1, 1)] - vals[(-1, -1)]) + np.abs(vals[(1, -1)] - vals[(-1, 1)]))
    return d1 - d2, spread


def colour_check(gray: np.ndarray, g: np.ndarray, cfg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Per corner: (passes the alternating-colour test, signed contrast dark/bright diagonals)."""
    u, v = _neighbour_vectors(g)
    contrast, spread = quadrant_contrast(gray, g, u, v)
    ii, jj = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    parity = np.where((ii + jj) % 2 == 0, 1.0, -1.0)
    signed = contrast * parity
    finite = np.isfinite(signed)
    major = np.sign(np.nanmedian(signed)) if finite.any() else 1.0
    mag = np.abs(contrast)
    ref = float(np.nanmedian(mag)) if finite.any() else 0.0
    ok = (finite & (np.sign(signed) == major)
          & (mag >= float(cfg.get("min_contrast_ratio", 0.35)) * ref)
          & (mag >= float(cfg.get("min_contrast", 6.0)))
          & (spread <= float(cfg.get("max_spread_ratio", 0.6)) * mag))
    return ok, contrast


def ring_crossings(gray: np.ndarray, p: np.ndarray, radius: np.ndarray, n: int) -> np.ndarray:
    """How often a ring of ``radius`` (px, per point) around points p [..., 2] crosses its mid
    level (``n`` samples); -1 where the ring leaves the image."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = p[..., None, :] + radius[..., None, None] * np.stack([np.cos(a), np.sin(a)], axis=1)
    vals = _sample(gray, ring)
    lo, hi = np.nanmin(vals, axis=-1), np.nanmax(vals, axis=-1)
    b = vals > (0.5 * (lo + hi))[..., None]
    crossings = np.sum(b != np.roll(b, 1, axis=-1), axis=-1)
    return np.where(np.all(np.isfinite(vals), axis=-1), crossings, -1)


def saddle_check(gray: np.ndarray, g: np.ndarray, cfg: dict[str, Any]) -> np.ndarray:
    """Per corner: the ring around it crosses its mid level four times (an X-junction)."""
    u, v = _neighbour_vectors(g)
    spacing = np.minimum(np.linalg.norm(u, axis=2), np.linalg.norm(v, axis=2))
    radius = np.maximum(float(cfg.get("ring_radius", 0.3)) * spacing, float(cfg.get("ring_min_px", 2.0)))
    return ring_crossings(gray, g, radius, int(cfg.get("ring_samples", 24))) == 4


def segment_contrast(gray: np.ndarray, p0: np.ndarray, p1: np.ndarray, cfg: dict[str, Any]) -> np.ndarray:
    """Intensity differences [..., samples] across segments p0 → p1 [..., 2]: ``edge_samples``
    points over ``edge_span`` of each, sampled ± ``edge_offset`` × its length to either side."""
    off = float(cfg.get("edge_offset", 0.25))
    fr = np.linspace(*cfg.get("edge_span", (0.12, 0.88)), int(cfg.get("edge_samples", 9)))
    e = p1 - p0
    nrm = np.stack([-e[..., 1], e[..., 0]], axis=-1) * off
    pts = p0[..., None, :] + fr[:, None] * e[..., None, :]
    return _sample(gray, pts + nrm[..., None, :]) - _sample(gray, pts - nrm[..., None, :])


def edge_check(gray: np.ndarray, g: np.ndarray, cfg: dict[str, Any]) -> np.ndarray:
    """Per corner: every grid segment to a neighbour is a square's edge — dark on one side, bright
    on the other all along it (``edge_samples`` points over ``edge_span`` of it, ± ``edge_offset`` ×
    its length across: the ends are left to the corners' own checks).
    A segment through a board's white margin (a row grown onto the plate or the tape beyond the
    print) is bright on both sides where it crosses the margin, and fails with both its corners."""
    ok = np.ones(g.shape[:2], bool)
    diffs = []
    for axis in (0, 1):
        if g.shape[axis] < 2:
            diffs.append(None)
            continue
        p0, p1 = (g[:-1], g[1:]) if axis == 0 else (g[:, :-1], g[:, 1:])
        diffs.append(segment_contrast(gray, p0, p1, cfg))
    mags = np.concatenate([np.abs(d).ravel() for d in diffs if d is not None])
    ref = float(np.nanmedian(mags)) if mags.size and np.isfinite(mags).any() else 0.0
    lim = max(float(cfg.get("min_contrast_ratio", 0.35)) * ref, float(cfg.get("min_contrast", 6.0)))
    for axis, d in enumerate(diffs):
        if d is None:
            continue
        same = (np.all(d > lim, axis=-1) | np.all(d < -lim, axis=-1))
        bad = ~same
        if axis == 0:
            ok[:-1] &= ~bad
            ok[1:] &= ~bad
        else:
            ok[:, :-1] &= ~bad
            ok[:, 1:] &= ~bad
    return ok


def _lattice_model(p: np.ndarray, X: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    H = np.append(p[:8], 1.0).reshape(3, 3)
    h = X @ H.T
    uv = h[:, :2] / h[:, 2:3]
    d = (uv - centre) / scale
    r2 = np.sum(d * d, axis=1, keepdims=True)
    return centre + (uv - centre) * (1.0 + p[8] * r2 + p[9] * r2 * r2)


def _lattice_jacobian(p: np.ndarray, X: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """d(model)/d(p) [2n, 10] of ``_lattice_model`` (rows x0, y0, x1, y1, ...): analytic, so the
    soft-L1 fit needs one model evaluation per step instead of eleven (finite differences)."""
    H = np.append(p[:8], 1.0).reshape(3, 3)
    h = X @ H.T
    w = h[:, 2]
    uv = h[:, :2] / w[:, None]
    q = uv - centre
    d = q / scale
    r2 = np.sum(d * d, axis=1)
    k1, k2 = p[8], p[9]
    f = 1.0 + k1 * r2 + k2 * r2 * r2
    dfdr2 = k1 + 2.0 * k2 * r2
    # d(model)/d(uv) = f·I + q ⊗ (df/dr2 · 2 d / scale)
    g = (2.0 * dfdr2 / scale)[:, None] * d
    A = f[:, None, None] * np.eye(2)[None] + q[:, :, None] * g[:, None, :]          # [n, 2, 2]
    # d(uv)/d(h0..h7): u = (h0 X + h1 Y + h2)/w, v = (h3 X + h4 Y + h5)/w, w = h6 X + h7 Y + 1
    n = len(X)
    B = np.zeros((n, 2, 8))
    B[:, 0, 0:3] = X / w[:, None]
    B[:, 1, 3:6] = X / w[:, None]
    B[:, 0, 6:8] = -(uv[:, 0] / w)[:, None] * X[:, :2]
    B[:, 1, 6:8] = -(uv[:, 1] / w)[:, None] * X[:, :2]
    J = np.empty((n, 2, 10))
    J[:, :, :8] = A @ B
    J[:, :, 8] = q * r2[:, None]
    J[:, :, 9] = q * (r2 * r2)[:, None]
    return J.reshape(2 * n, 10)


def fit_lattice(X: np.ndarray, x: np.ndarray, image_size: tuple[int, int], cfg: dict[str, Any],
                start: tuple[np.ndarray, np.ndarray, float] | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Soft-L1 fit of board-lattice coordinates X [n,2] (column, row) to image points x [n,2]: a
    homography plus radial k1 r² + k2 r⁴ about the image centre. Returns (parameters, centre,
    scale) for ``lattice_points``, or None when the fit fails. ``start``: an earlier fit of the
    same lattice to start from (a growing grid: a few iterations instead of a fresh start)."""
    X3 = np.column_stack([X, np.ones(len(X))])
    w, h = image_size
    centre = np.array([w / 2.0, h / 2.0])
    scale = 0.5 * float(np.hypot(w, h))
    if start is not None:
        p0 = np.asarray(start[0], dtype=np.float64)
    else:
        H, _ = cv2.findHomography(X3[:, :2], x, 0)
        if H is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
            return None
        H = H / H[2, 2]
        p0 = np.append(H.ravel()[:8], [0.0, 0.0])
    try:
        sol = least_squares(lambda p: (_lattice_model(p, X3, centre, scale) - x).ravel(), p0,
                            jac=lambda p: _lattice_jacobian(p, X3, centre, scale), loss="soft_l1",
                            f_scale=float(cfg.get("geometry_fscale_px", 1.0)), max_nfev=200)
    except (ValueError, np.linalg.LinAlgError):
        return None
    return (sol.x, centre, scale) if np.all(np.isfinite(sol.x)) else None


def lattice_points(fit: tuple[np.ndarray, np.ndarray, float], X: np.ndarray) -> np.ndarray:
    """Image points [n,2] of lattice coordinates X [n,2] under a ``fit_lattice`` result."""
    X = np.asarray(X, dtype=np.float64).reshape(-1, 2)
    return _lattice_model(fit[0], np.column_stack([X, np.ones(len(X))]), fit[1], fit[2])


def geometry_check(g: np.ndarray, image_size: tuple[int, int], cfg: dict[str, Any]) -> tuple[np.ndarray, float]:
    """Per corner: close to a homography + radial (r², r⁴) fit of the lattice, on a grid that runs
    one way along rows and columns without folding; and the fit's RMS residual (px)."""
    r, c = g.shape[:2]
    jj, ii = np.meshgrid(np.arange(c, dtype=float), np.arange(r, dtype=float))
    X = np.column_stack([jj.ravel(), ii.ravel()])
    x = g.reshape(-1, 2)
    fit = fit_lattice(X, x, image_size, cfg)
    if fit is None:
        return np.zeros((r, c), bool), float("inf")
    res = (lattice_points(fit, X) - x).reshape(r, c, 2)
    err = np.linalg.norm(res, axis=2)
    u, v = _neighbour_vectors(g)
    spacing = np.minimum(np.linalg.norm(u, axis=2), np.linalg.norm(v, axis=2))
    # a corner is off the lattice when it is further from the fit than a fraction of its spacing
    # and than a multiple of the grid's median residual (a wide lens leaves a smooth misfit that one
    # radial term cannot take up; a grown row along a plate's edge stands out against it)
    lim = np.minimum(float(cfg.get("max_residual_ratio", 0.08)) * spacing,
                     float(cfg.get("max_residual_median_factor", 4.0)) * float(np.median(err)))
    ok = err <= np.maximum(lim, float(cfg.get("max_residual_min_px", 0.75)))
    # monotonic: every step along a row/column points the way of that row's/column's mean step,
    # and every cell has the same handedness (no fold)
    if c > 1:
        du = np.diff(g, axis=1)
        along = np.sum(du * du.mean(axis=1, keepdims=True), axis=2) > 0
        bad = ~along
        ok[:, 1:] &= ~bad
        ok[:, :-1] &= ~bad
    if r > 1:
        dv = np.diff(g, axis=0)
        along = np.sum(dv * dv.mean(axis=0, keepdims=True), axis=2) > 0
        bad = ~along
        ok[1:, :] &= ~bad
        ok[:-1, :] &= ~bad
    if r > 1 and c > 1:
        a = g[:-1, 1:] - g[:-1, :-1]
        b = g[1:, :-1] - g[:-1, :-1]
        cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        hand = np.sign(np.median(cross))
        bad = np.sign(cross) != hand
        for di in (0, 1):
            for dj in (0, 1):
                ok[di:r - 1 + di, dj:c - 1 + dj] &= ~bad
    return ok, float(np.sqrt(np.mean(np.sum(res ** 2, axis=2))))


def _check_all(gray: np.ndarray, g: np.ndarray, cfg: dict[str, Any]) -> tuple[np.ndarray, dict[str, np.ndarray], float]:
    size = (gray.shape[1], gray.shape[0])
    col, _ = colour_check(gray, g, cfg)
    edge = edge_check(gray, g, cfg)
    sad = saddle_check(gray, g, cfg)
    geo, rms = geometry_check(g, size, cfg)
    return col & edge & sad & geo, {"colour": ~col, "edge": ~edge, "saddle": ~sad, "geometry": ~geo}, rms


def verify_grid(gray: np.ndarray, grid: np.ndarray, cfg: dict[str, Any], min_cols: int = 3,
                min_rows: int = 3) -> GridCheck:
    """Verify a corner grid [rows, cols, 2] (px, full resolution) against ``gray`` (uint8); trim
    failing border rows/columns. ``cfg`` is the ``verification:`` section of configs/calibrate.yaml."""
    g = np.asarray(grid, dtype=np.float64)
    r0, c0 = 0, 0
    first_failed: dict[str, int] = {}
    for _ in range(g.shape[0] + g.shape[1]):
        if g.shape[0] < min_rows or g.shape[1] < min_cols:
            return GridCheck(None, reason="too few verified rows/columns", failed=first_failed)
        ok, why, rms = _check_all(gray, g, cfg)
        if not first_failed:
            first_failed = {k: int(v.sum()) for k, v in why.items() if v.any()}
        if ok.all():
            return GridCheck(g, (r0, c0), rms, failed=first_failed)
        bad = ~ok
        # the border line with the largest share of failures goes first
        lines = {"top": bad[0].mean(), "bottom": bad[-1].mean(), "left": bad[:, 0].mean(), "right": bad[:, -1].mean()}
        side = max(lines, key=lines.get)
        if lines[side] == 0:
            worst = max(first_failed, key=first_failed.get) if first_failed else "geometry"
            return GridCheck(None, reason=f"corners inside the grid fail the {worst} check", failed=first_failed)
        if side == "top":
            g, r0 = g[1:], r0 + 1
        elif side == "bottom":
            g = g[:-1]
        elif side == "left":
            g, c0 = g[:, 1:], c0 + 1
        else:
            g = g[:, :-1]
    return GridCheck(None, reason="no verified corners", failed=first_failed)


def failure_text(failed: dict[str, int]) -> str:
    """'colour 12, saddle 7' — how many corners failed each check."""
    return ", ".join(f"{k} {v}" for k, v in sorted(failed.items(), key=lambda kv: -kv[1])) or "none"


def board_continues(gray: np.ndarray, g: np.ndarray, cfg: dict[str, Any]) -> list[str]:
    """Sides (``top``, ``bottom``, ``left``, ``right`` of the grid's rows/columns) beyond which the
    chessboard goes on: on the line of corners extrapolated one lattice step outwards (2·edge −
    next line), at least ``continue_fraction`` of the points pass the colour or the saddle check.

    Past a board's last inner corners lie the outer squares' outer edges (print margin, plate or
    tape beyond): two of the four quadrants there are the same colour and the ring crosses its
    mid level twice, so the checks fail. On a larger board than the grid they pass: the grid is
    a sub-grid and a detector that can grow (SB with ``CALIB_CB_LARGER``) must cross-check it."""
    frac = float(cfg.get("continue_fraction", 0.75))
    out = []
    for side, axis, first in (("top", 0, True), ("bottom", 0, False), ("left", 1, True), ("right", 1, False)):
        if g.shape[axis] < 2:
            continue
        m = np.moveaxis(g, axis, 0)
        ext = 2 * m[0] - m[1] if first else 2 * m[-1] - m[-2]
        e = np.concatenate([ext[None], m], axis=0) if first else np.concatenate([m, ext[None]], axis=0)
        e = np.moveaxis(e, 0, axis)
        col, _ = colour_check(gray, e, cfg)
        sad = saddle_check(gray, e, cfg)
        k = 0 if first else -1
        # either check suffices: a lit board's margin or a cluttered background beyond it can fail
        # the colour check on real squares (opencv_stereo_chessboard left02: the 9th column of its
        # 9x6 board, sought as 8x6); a false "goes on" only costs the SB cross-check
        if max(np.moveaxis(col, axis, 0)[k].mean(), np.moveaxis(sad, axis, 0)[k].mean()) >= frac:
            out.append(side)
    return out
