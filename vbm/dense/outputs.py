"""The files of a map folder: PLYs, georeferenced rasters with their PNG views, map.json and map.md.

PNG views keep the raster's pixel grid (so the .pgw world file holds for them too): the scale
bar is drawn into the orthomosaic's corner, the DEM's colour bar is appended to its right.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vbm.io.atomic import atomic_write_text, write_image
from vbm.io.raster import RasterGrid, world_file_text, write_geotiff


def write_mesh(path: Path, mesh) -> Path:
    """Binary PLY of an open3d mesh, atomically (temporary name in the same folder, then rename)."""
    import open3d as o3d

    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.ply")
    if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False, print_progress=False):
        raise OSError(f"could not write {path}")
    os.replace(tmp, path)
    return path


def _nice_length(target: float) -> float:
    """1, 2 or 5 × 10^k closest below ``target``."""
    k = np.floor(np.log10(target))
    for m in (5, 2, 1):
        if m * 10 ** k <= target:
            return float(m * 10 ** k)
    return float(10 ** k)


def _length_label(v: float, metric: bool) -> str:
    if not metric:
        return f"{v:g} run units"
    if v >= 1:
        return f"{v:g} m"
    if v >= 0.01:
        return f"{100 * v:g} cm"
    return f"{1000 * v:g} mm"


def ortho_png(path: Path, rgb: np.ndarray, mapped: np.ndarray, grid: RasterGrid, metric: bool,
              bar_fraction: float) -> Path:
    """ortho.png: BGRA (unmapped transparent) with a scale bar in the lower-left corner, and ortho.pgw."""
    img = np.dstack([rgb[:, :, ::-1], np.where(mapped, 255, 0).astype(np.uint8)]).copy()
    H, W = mapped.shape
    length = _nice_length(bar_fraction * W * grid.gsd)
    n = max(1, int(round(length / grid.gsd)))
    th = max(2, H // 100)
    x0, y0 = max(4, W // 40), H - max(6, H // 30)
    fs = max(0.35, min(W, H) / 900)
    label = _length_label(length, metric)
    (tw, tht), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, fs, max(1, th // 2))
    pad = th * 2
    cv2.rectangle(img, (x0 - pad, y0 - tht - 3 * pad), (x0 + max(n, tw) + pad, y0 + pad), (255, 255, 255, 255), -1)
    cv2.rectangle(img, (x0, y0 - th), (x0 + n, y0), (0, 0, 0, 255), -1)
    cv2.putText(img, label, (x0, y0 - th - pad), cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0, 255), max(1, th // 2),
                cv2.LINE_AA)
    write_image(path, img)
    atomic_write_text(path.with_suffix(".pgw"), world_file_text(grid))
    return path


def _colourise(values: np.ndarray, lo: float, hi: float, cmap: str = "viridis") -> np.ndarray:
    import matplotlib

    cm = matplotlib.colormaps[cmap]
    t = np.clip((values - lo) / max(hi - lo, 1e-12), 0, 1)
    rgba = (cm(np.nan_to_num(t)) * 255).astype(np.uint8)
    rgba[~np.isfinite(values)] = (255, 255, 255, 0)
    return rgba


def _colour_bar(height_px: int, lo: float, hi: float, cmap: str, label_of, title: str) -> np.ndarray:
    """A vertical colour bar [height_px, w, 4] (BGRA) with ticks."""
    h = max(height_px, 120)
    w = max(90, h // 5)
    bar = np.full((h, w, 4), 255, np.uint8)
    top, bot = h // 12, h - h // 12
    vals = np.linspace(hi, lo, bot - top)[:, None]
    strip = _colourise(np.repeat(vals, w // 5, axis=1), lo, hi, cmap)
    bar[top:bot, 4:4 + w // 5] = strip[:, :, [2, 1, 0, 3]]
    fs = max(0.3, h / 1400)
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        y = int(bot - (bot - top) * k / 4)
        cv2.putText(bar, label_of(v), (8 + w // 5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0, 255), 1,
                    cv2.LINE_AA)
    cv2.putText(bar, title, (4, max(12, top - 4)), cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0, 255), 1, cv2.LINE_AA)
    return bar


def dem_png(path: Path, height: np.ndarray, grid: RasterGrid, metric: bool) -> Path:
    """dem.png: heights coloured (1–99 % range), a colour bar appended on the right, and dem.pgw."""
    z = height[np.isfinite(height)]
    lo, hi = (float(np.percentile(z, 1)), float(np.percentile(z, 99))) if len(z) else (0.0, 1.0)
    img = _colourise(height, lo, hi, "viridis")[:, :, [2, 1, 0, 3]]
    unit, mul = ("mm", 1000.0) if metric and hi - lo < 0.5 else (("m", 1.0) if metric else ("", 1.0))
    bar = _colour_bar(height.shape[0], lo, hi, "viridis", lambda v: f"{mul * v:.3g} {unit}".strip(), "height")
    if bar.shape[0] > img.shape[0]:
        img = np.vstack([img, np.zeros((bar.shape[0] - img.shape[0], img.shape[1], 4), np.uint8)])
    write_image(path, np.hstack([img, bar[:img.shape[0]]]))
    atomic_write_text(path.with_suffix(".pgw"), world_file_text(grid))
    return path


def rugosity_png(path: Path, per_cell: np.ndarray, cell_m: float, whole: float, metric: bool) -> Path:
    """rugosity.png: the per-cell index as a matplotlib image with a colour bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), dpi=110)
    Hc, Wc = per_cell.shape
    extent = (0, Wc * cell_m, 0, Hc * cell_m)
    finite = per_cell[np.isfinite(per_cell)]
    vmax = float(np.max(finite)) if len(finite) else 1.0
    im = ax.imshow(per_cell, extent=extent, cmap="magma", vmin=1.0, vmax=max(vmax, 1.01), origin="upper")
    fig.colorbar(im, ax=ax, label="rugosity (3D area / planar area)")
    unit = "m" if metric else "run units"
    ax.set_xlabel(f"x ({unit}, from the map's left edge)")
    ax.set_ylabel(f"y ({unit}, from the map's bottom edge)")
    ax.set_title(f"rugosity per {cell_m:g} {unit} cell (whole map {whole:.3f})")
    for r in range(Hc):
        for c in range(Wc):
            if np.isfinite(per_cell[r, c]) and Hc * Wc <= 400:
                ax.text((c + 0.5) * cell_m, (Hc - r - 0.5) * cell_m, f"{per_cell[r, c]:.2f}", ha="center",
                        va="center", color="w", fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def render_mesh(path: Path, mesh, ground, width: int = 800, height: int = 560, elevation_deg: float = 40.0,
                azimuth_deg: float = -60.0) -> Path:
    """An oblique, shaded view of the mesh (Open3D ray casting; no GPU or display needed)."""
    import open3d as o3d

    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles, np.int32)
    C = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(V), 3), 0.7)
    G = ground.to_ground(V)
    centre = 0.5 * (G.min(axis=0) + G.max(axis=0))
    G = G - centre
    radius = float(np.linalg.norm(G.max(axis=0) - G.min(axis=0))) * 0.5
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    eye = radius * 2.2 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(G.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    rays = scene.create_rays_pinhole(fov_deg=40.0, center=[0.0, 0.0, 0.0], eye=eye.tolist(), up=[0.0, 0.0, 1.0],
                                     width_px=width, height_px=height)
    ans = scene.cast_rays(rays)
    hit = np.isfinite(ans["t_hit"].numpy())
    prim = ans["primitive_ids"].numpy()
    uv = ans["primitive_uvs"].numpy()
    normals = ans["primitive_normals"].numpy()
    light = np.array([0.3, -0.4, 0.87])
    light /= np.linalg.norm(light)
    img = np.full((height, width, 3), 255.0)
    tri = F[prim[hit].astype(np.int64)]
    u, v = uv[hit][:, 0:1], uv[hit][:, 1:2]
    col = (1 - u - v) * C[tri[:, 0]] + u * C[tri[:, 1]] + v * C[tri[:, 2]]
    shade = 0.35 + 0.65 * np.abs(normals[hit] @ light)[:, None]
    img[hit] = np.clip(col * shade, 0, 1) * 255.0
    write_image(path, img[:, :, ::-1].astype(np.uint8))
    return path


def write_json(path: Path, d: dict[str, Any]) -> Path:
    return atomic_write_text(path, json.dumps(d, indent=2) + "\n")


def write_geotiffs(out: Path, rgb: np.ndarray | None, mapped: np.ndarray, height: np.ndarray | None,
                   grid: RasterGrid, frame_text: str) -> dict[str, Path]:
    files: dict[str, Path] = {}
    if rgb is not None:
        rgba = np.dstack([rgb, np.where(mapped, 255, 0).astype(np.uint8)])
        files["ortho.tif"] = write_geotiff(out / "ortho.tif", rgba, grid, f"vbm orthomosaic; {frame_text}")
    if height is not None:
        files["dem.tif"] = write_geotiff(out / "dem.tif", height.astype(np.float32), grid,
                                         f"vbm DEM (height, m); {frame_text}", nodata=float("nan"))
    return files
