"""Point-cloud renderings to PNG without a display.

Open3D's OffscreenRenderer needs a GPU/EGL or Vulkan stack that headless machines (and this
project's CI) lack, so this draws with matplotlib (Agg): an oblique 3D view and a top view,
points in their own colours, optionally with the camera path.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from vbm.io.atomic import atomic_write_bytes
from vbm.io.ply import read_point_cloud


def render_point_cloud(ply_path: str | Path, png_path: str | Path, trajectory_xyz: np.ndarray | None = None,
                       max_points: int = 60000, title: str | None = None) -> Path:
    """Write a two-panel PNG (oblique 3D view, top view) of a PLY point cloud; returns the path.

    Points are subsampled evenly (deterministically) to ``max_points`` for speed; axes are
    equal so shapes are not distorted; the camera path, if given, is drawn in red.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz, rgb, _ = read_point_cloud(ply_path)
    if len(xyz) > max_points:
        keep = np.linspace(0, len(xyz) - 1, max_points).astype(int)
        xyz = xyz[keep]
        rgb = rgb[keep] if rgb is not None else None
    colours = (np.asarray(rgb, float) / 255.0) if rgb is not None else None
    fig = plt.figure(figsize=(11, 5), dpi=110)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    if len(xyz):
        c = colours if colours is not None else xyz[:, 2]
        ax3.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=c, s=0.6, depthshade=False, linewidths=0)
        ax2.scatter(xyz[:, 0], xyz[:, 1], c=c, s=0.8, linewidths=0)
    if trajectory_xyz is not None and len(trajectory_xyz):
        t = np.asarray(trajectory_xyz, float)
        t = t[np.all(np.isfinite(t), axis=1)]
        ax3.plot(t[:, 0], t[:, 1], t[:, 2], "r-", lw=1.0, label="camera path")
        ax2.plot(t[:, 0], t[:, 1], "r-", lw=1.0, label="camera path")
        ax2.legend(loc="upper right", fontsize=8)
        pts = np.vstack([xyz, t]) if len(xyz) else t
    else:
        pts = xyz
    if len(pts):
        lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
        centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6)
        for setter, k in ((ax3.set_xlim, 0), (ax3.set_ylim, 1), (ax3.set_zlim, 2)):
            setter(centre[k] - half, centre[k] + half)
        ax3.invert_zaxis()  # camera frame: z forward (down into the seabed for a downward camera)
        ax3.view_init(elev=-60, azim=-90)
    ax3.set_xlabel("x")
    ax3.set_ylabel("y")
    ax3.set_zlabel("z")
    ax3.set_title("oblique view")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.invert_yaxis()  # image-like: y down
    ax2.set_xlabel("x")
    ax2.set_ylabel("y")
    ax2.set_title("top view")
    fig.suptitle(title or f"{Path(ply_path).name}: {len(xyz)} points shown")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(png_path, buf.getvalue())
