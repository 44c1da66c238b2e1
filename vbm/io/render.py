"""Point-cloud renderings to PNG without a display.

Open3D's OffscreenRenderer needs a GPU/EGL or Vulkan stack that headless machines (and this
project's CI) lack, so this draws with matplotlib (Agg): a top view in the points' own
colours and an oblique 3D view coloured by height, optionally with the camera path, in any
frame the caller chooses (e.g. the ground-truth world after Sim(3) alignment).
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from vbm.io.atomic import atomic_write_bytes
from vbm.io.ply import read_point_cloud


def _apply(T: np.ndarray | None, pts: np.ndarray) -> np.ndarray:
    return pts if T is None or not len(pts) else pts @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


def render_point_cloud(ply_path: str | Path, png_path: str | Path, trajectory_xyz: np.ndarray | None = None,
                       transform: np.ndarray | None = None, up: str = "-z", unit: str = "m",
                       max_points: int = 60000, title: str | None = None) -> Path:
    """Write a two-panel PNG (top view in RGB, oblique view by height) of a PLY point cloud.

    ``transform`` (4×4 SE(3)/Sim(3)) maps the cloud and the path into the frame to draw in;
    ``up`` names the axis pointing up in that frame (``-z`` for a camera frame looking down,
    ``z`` for a world frame with z up). Points are subsampled evenly (deterministically).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz, rgb, _ = read_point_cloud(ply_path)
    if len(xyz) > max_points:
        keep = np.linspace(0, len(xyz) - 1, max_points).astype(int)
        xyz, rgb = xyz[keep], (rgb[keep] if rgb is not None else None)
    xyz = _apply(transform, np.asarray(xyz, float))
    path = None
    if trajectory_xyz is not None:
        path = np.asarray(trajectory_xyz, float)
        path = _apply(transform, path[np.all(np.isfinite(path), axis=1)])
    axis = "xyz".index(up[-1])
    sign = -1.0 if up.startswith("-") else 1.0
    height = sign * xyz[:, axis] if len(xyz) else np.zeros(0)
    plane = [k for k in range(3) if k != axis]
    scale = {"m": 1.0, "cm": 100.0, "mm": 1000.0}[unit]

    fig = plt.figure(figsize=(12, 5.2), dpi=110)
    ax2 = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax2.set_facecolor("#202428")
    if len(xyz):
        colours = np.asarray(rgb, float) / 255.0 if rgb is not None else None
        order = np.argsort(height)  # draw low points first so the top surface shows
        a, b = scale * xyz[order][:, plane[0]], scale * xyz[order][:, plane[1]]
        ax2.scatter(a, b, c=colours[order] if colours is not None else height[order], s=4, linewidths=0)
        lo, hi = np.percentile(height, [2, 98])
        sc = ax3.scatter(a, b, scale * height[order], c=scale * height[order], cmap="viridis", s=2,
                         vmin=scale * lo, vmax=scale * hi, depthshade=False, linewidths=0)
        fig.colorbar(sc, ax=ax3, shrink=0.6, pad=0.1, label=f"height ({unit})")
        zlo, zhi = np.percentile(height, [0.5, 99.5])
        ax3.set_zlim(scale * zlo, scale * zhi + scale * 0.5 * (zhi - zlo))
    if path is not None and len(path):
        pa, pb, ph = (scale * path[:, plane[0]], scale * path[:, plane[1]], scale * sign * path[:, axis])
        ax2.plot(pa, pb, "-", color="#ff4040", lw=1.2, label="camera path")
        ax2.legend(loc="upper right", fontsize=8)
        ax3.plot(pa, pb, ph, "-", color="#ff4040", lw=1.2)
    names = "xyz"
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_xlabel(f"{names[plane[0]]} ({unit})")
    ax2.set_ylabel(f"{names[plane[1]]} ({unit})")
    ax2.set_title("top view, point colours")
    ax3.set_xlabel(f"{names[plane[0]]} ({unit})")
    ax3.set_ylabel(f"{names[plane[1]]} ({unit})")
    ax3.set_title("oblique view, coloured by height")
    ax3.view_init(elev=35, azim=-60)
    fig.suptitle(title or f"{Path(ply_path).name}: {len(xyz)} points")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(png_path, buf.getvalue())
