"""Report plots (matplotlib, Agg backend): trajectories, error over time, histogram, map error.

Line plots draw an evenly decimated subset when there are many poses (the statistics always
use all of them); the figures are the seed paper's Fig. 6 (2D/3D trajectories) and Fig. 7
(position error over time), plus an error histogram and a map coloured by its error.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _decimate(n: int, max_points: int) -> np.ndarray:
    """Evenly spaced indices, at most ``max_points`` of range(n), always keeping the last."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


def _save(fig, path: Path, dpi: int) -> Path:
    from vbm.io.atomic import atomic_write

    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    _plt().close(fig)
    return path


def break_gaps(t: np.ndarray, P: np.ndarray, factor: float = 5.0) -> np.ndarray:
    """P [N,k] with a NaN row inserted wherever time jumps by > ``factor`` × the median step,
    so a plotted line does not draw a straight chord across a stretch with no matched poses."""
    if len(t) < 3:
        return P
    dt = np.diff(t)
    med = np.median(dt[dt > 0]) if np.any(dt > 0) else 0.0
    gaps = np.flatnonzero(dt > factor * med) + 1 if med > 0 else np.zeros(0, int)
    if len(gaps) == 0:
        return P
    return np.insert(np.asarray(P, float), gaps, np.nan, axis=0)


def plane_axes(gt_positions: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest ground-truth extent: a 'top view' for a survey path."""
    ext = np.ptp(gt_positions, axis=0) if len(gt_positions) else np.ones(3)
    a, b = sorted(np.argsort(ext)[::-1][:2])
    return int(a), int(b)


def plot_trajectories(gt: np.ndarray, est: np.ndarray, path_2d: Path, path_3d: Path,
                      used: np.ndarray | None = None, max_points: int = 20000, dpi: int = 120,
                      title: str = "", t: np.ndarray | None = None) -> list[Path]:
    """Top view and 3D view of the ground truth and the aligned estimate (metres)."""
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    a, b = plane_axes(gt)
    idx = _decimate(len(gt), max_points)
    gt_all, used_all = gt, used
    if t is not None:  # lines break where no poses matched, instead of drawing chords
        both = break_gaps(t[idx], np.hstack([gt[idx], est[idx]]))
        gt, est, idx = both[:, :3], both[:, 3:], np.arange(len(both))
    names = "xyz"
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(gt[idx, a], gt[idx, b], "-", color="0.2", lw=1.5, label="ground truth")
    ax.plot(est[idx, a], est[idx, b], "-", color="tab:blue", lw=1.0, label="estimate (aligned)")
    if used_all is not None and 0 < len(used_all) < len(gt_all):
        u = used_all[_decimate(len(used_all), max_points)]
        ax.plot(gt_all[u, a], gt_all[u, b], ".", color="tab:orange", ms=3, label="poses used for alignment")
    ax.plot(gt_all[0, a], gt_all[0, b], "o", color="tab:green", label="start")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "Trajectory, top view")
    fig.tight_layout()
    out = [_save(fig, path_2d, dpi)]

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(gt[idx, 0], gt[idx, 1], gt[idx, 2], "-", color="0.2", lw=1.5, label="ground truth")
    ax.plot(est[idx, 0], est[idx, 1], est[idx, 2], "-", color="tab:blue", lw=1.0, label="estimate (aligned)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    lo, hi = np.nanmin(np.vstack([gt, est]), axis=0), np.nanmax(np.vstack([gt, est]), axis=0)
    ext = hi - lo
    # true proportions, but no axis flatter than 15 % of the largest (its ticks would overlap)
    ax.set_box_aspect(np.maximum(ext, 0.15 * max(np.max(ext), 1e-9)))
    for axis, e in zip((ax.xaxis, ax.yaxis, ax.zaxis), ext):
        # short axes get fewer ticks, or their labels run into each other
        axis.set_major_locator(MaxNLocator(5 if e > 0.4 * max(np.max(ext), 1e-12) else 3))
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Trajectory, 3D")
    fig.tight_layout()
    out.append(_save(fig, path_3d, dpi))
    return out


def plot_error_over_time(t: np.ndarray, signed: np.ndarray, radius: np.ndarray, rotation_deg: np.ndarray,
                         path: Path, max_points: int = 20000, dpi: int = 120,
                         fit_window: tuple[float, float] | None = None) -> Path:
    """Signed x, y, z error and the radius over time (mm), and the rotation error (deg): the seed's Fig. 7."""
    plt = _plt()
    idx = _decimate(len(t), max_points)
    cols = break_gaps(t[idx], np.column_stack([t[idx], signed[idx], radius[idx], rotation_deg[idx]]))
    tt, signed, radius, rotation_deg = cols[:, 0] - t[0], cols[:, 1:4], cols[:, 4], cols[:, 5]
    idx = np.arange(len(cols))
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for k, (name, col) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
        ax.plot(tt, 1000.0 * signed[idx, k], "-", color=col, lw=0.9, label=name)
    ax.plot(tt, 1000.0 * radius[idx], "-", color="k", lw=1.2, label="radius")
    ax.axhline(0.0, color="0.5", lw=0.5)
    if fit_window is not None:
        ax.axvspan(fit_window[0] - t[0], fit_window[1] - t[0], color="tab:orange", alpha=0.12,
                   label="alignment poses")
    ax.set_ylabel("position error (mm)")
    ax.grid(True, alpha=0.3)
    # legend above the axes, beside a left-aligned title: it never hides a curve
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=5, fontsize=8, frameon=False,
              borderaxespad=0.2)
    ax.set_title("Position error after alignment (estimate − ground truth)", loc="left", fontsize=10)
    ax2.plot(tt, rotation_deg[idx], "-", color="tab:purple", lw=0.9)
    ax2.set_ylabel("rotation error (deg)")
    ax2.set_xlabel(f"time since the first matched pose (s; that pose is at t = {t[0]:.3f} s)")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_histogram(radius: np.ndarray, path: Path, bins: int = 50, dpi: int = 120) -> Path:
    """Histogram of the position error norm (mm) with its mean, median and RMSE marked."""
    plt = _plt()
    mm = 1000.0 * radius
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.hist(mm, bins=bins, color="tab:blue", alpha=0.75)
    for val, name, style in ((np.mean(mm), "mean", "--"), (np.median(mm), "median", ":"),
                             (np.sqrt(np.mean(mm ** 2)), "RMSE", "-")):
        ax.axvline(val, color="k", ls=style, lw=1.2, label=f"{name} {val:.3g} mm")
    ax.set_xlabel("position error, radius (mm)")
    ax.set_ylabel("poses")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Position error distribution ({len(mm)} poses)")
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_map_error(points: np.ndarray, distance: np.ndarray, path: Path, gt_positions: np.ndarray,
                   max_points: int = 200000, dpi: int = 120, title: str = "map.ply") -> Path:
    """Top view of the aligned map, each point coloured by its distance to the reference (mm)."""
    plt = _plt()
    rng = np.random.default_rng(0)  # seeded: the same report every run
    idx = np.arange(len(points)) if len(points) <= max_points else \
        np.sort(rng.choice(len(points), max_points, replace=False))
    a, b = plane_axes(points)  # the map's own plane: a seabed map is wide in two axes
    names = "xyz"
    d_mm = 1000.0 * distance[idx]
    vmax = float(np.percentile(d_mm, 95)) if len(d_mm) else 1.0
    fig, ax = plt.subplots(figsize=(7.5, 6))
    order = np.argsort(d_mm)  # draw the worst points last, on top
    sc = ax.scatter(points[idx[order], a], points[idx[order], b], c=d_mm[order], s=2, cmap="viridis",
                    vmin=0.0, vmax=max(vmax, 1e-6))
    ax.plot(gt_positions[:, a], gt_positions[:, b], "-", color="tab:red", lw=0.8, label="camera path (truth)")
    fig.colorbar(sc, ax=ax, label="distance to reference surface (mm; clipped at 95th pct)")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{title}: error against the reference surface")
    fig.tight_layout()
    return _save(fig, path, dpi)
