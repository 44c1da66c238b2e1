"""How much of what the keyframes see well lit a ``vbm map`` covers, and its DEM against COLMAP's points.

Coverage: the ortho/DEM grid cells that lie inside the union of the keyframes' *well-lit*
footprints (each cell's surface point — its DEM height, else a smooth fill of the heights
around it — projected into every keyframe of the map's plan; a keyframe pixel is well lit where
its grey, blurred over 2 % of the image width, is at least 25 % of the image's 95th percentile:
the vehicle's lights fall off into a dark corner and a vignetted rim, where no map is
expected), and the fraction of those cells that have a height. Accuracy (``--colmap MODEL``, a
COLMAP sparse model of the same frames, e.g. the one ``bench/real_clips.py`` caches in
bench/out/real_clips/CLIP/colmap/sparse/0): COLMAP's points (track ≥ 3, reprojection error
< 2 px) placed in the run's frame by the Sim(3) of COLMAP's camera centres onto the run's, then
onto the map's ground frame; the DEM height at each point minus the point's height, in % of the
keyframes' median scene depth. Neither is truth: they say whether the map is where an offline
SfM puts the surface.

    .venv/bin/python bench/map_coverage.py RUN MAP [--colmap bench/out/real_clips/aqualoc/colmap/sparse/0]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    import cv2

    from vbm.config import load_config
    from vbm.dense.depth import virtual_camera
    from vbm.dense.fusion import camera_in_map
    from vbm.dense.keyframes import plan_keyframes, stream_keyframes
    from vbm.dense.run_input import load_run
    from vbm.geometry.umeyama import umeyama_alignment
    from vbm.io.raster import read_geotiff

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("map", type=Path)
    ap.add_argument("--colmap", type=Path, default=None, help="a COLMAP sparse model folder of the same frames")
    a = ap.parse_args()
    info = json.loads((a.map / "map.json").read_text())
    S = np.array(info["frame"]["S_map_from_run"], float)
    Rg, og = np.array(info["ground"]["R_ground_from_map"]), np.array(info["ground"]["origin_in_map"])
    dem, grid = read_geotiff(a.map / "dem.tif")
    dem = np.asarray(dem, float)
    finite = np.isfinite(dem)
    run = load_run(a.run, None, None)
    cfg = load_config("map", None)
    wd = (run.info.get("camera") or {}).get("working_distance_m")
    vcam = virtual_camera(run.camera, float(cfg["depth"]["scale"]), wd, exact_rays=False)
    plans = plan_keyframes(run, vcam, cfg["depth"])
    # cells without a height are projected at a smooth fill of the heights around them
    sigma = max(3.0, 0.05 * max(dem.shape))
    num = cv2.GaussianBlur(np.where(finite, dem, 0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(finite.astype(np.float32), (0, 0), sigma)
    z = np.where(finite, dem, np.where(den > 1e-3, num / np.maximum(den, 1e-6), np.nanmedian(dem)))
    xs, ys = grid.centres()
    gx, gy = np.meshgrid(xs, ys)
    P = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1) @ Rg + og        # map frame
    lit_any = np.zeros(dem.size, bool)
    pose = {int(f): T for f, T in zip(run.frames, run.T_wc)}
    K = vcam.K
    for plan, colour, _, _ in stream_keyframes(run, plans, vcam, depth=False):
        grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY).astype(np.float32)
        blur = cv2.GaussianBlur(grey, (0, 0), 0.02 * vcam.width)
        lit = vcam.valid & (blur >= 0.25 * np.percentile(blur[vcam.valid], 95))
        T, _ = camera_in_map(pose[plan.frame], S)
        Xc = (P - T[:3, 3]) @ T[:3, :3]
        front = Xc[:, 2] > 0
        zc = np.where(front, Xc[:, 2], 1.0)
        u, v = K[0, 0] * Xc[:, 0] / zc + K[0, 2], K[1, 1] * Xc[:, 1] / zc + K[1, 2]
        inside = front & (u >= 0) & (v >= 0) & (u <= vcam.width - 1) & (v <= vcam.height - 1)
        ui = np.clip(np.round(u), 0, vcam.width - 1).astype(int)
        vi = np.clip(np.round(v), 0, vcam.height - 1).astype(int)
        lit_any |= inside & lit[vi, ui]
    lit_any = lit_any.reshape(dem.shape)
    cov = float((finite & lit_any).sum() / max(int(lit_any.sum()), 1))
    filled = info.get("holes_filled") or {}
    print(f"coverage of the keyframes' well-lit footprint: {100 * cov:.1f} % of {int(lit_any.sum())} cells "
          f"(mapped outside it: {int((finite & ~lit_any).sum())}; filled holes: {filled.get('filled_pixels', 0)} px)")
    if a.colmap is None:
        return
    from vbm._pycolmap import pycolmap
    depth = float(np.median([p.median_depth for p in plans])) * float(info["frame"].get("scale", 1.0))
    rec = pycolmap.Reconstruction(str(a.colmap))
    frames, centres = [], []
    for im in rec.images.values():
        if im.has_pose:
            cw = im.cam_from_world()
            frames.append(int(Path(im.name).stem))
            centres.append(-cw.rotation.matrix().T @ cw.translation)
    common, ia, ib = np.intersect1d(run.frames, np.array(frames), return_indices=True)
    R, t, s = umeyama_alignment(np.array(centres)[ib], run.T_wc[ia, :3, 3], with_scale=True)   # COLMAP -> run
    pts = np.array([p.xyz for p in rec.points3D.values() if p.track.length() >= 3 and p.error < 2.0])
    Pr = (s * (R @ pts.T)).T + t
    Pm = Pr @ S[:3, :3].T + S[:3, 3]
    G = (Pm - og) @ Rg.T
    col = np.floor((G[:, 0] - grid.x0) / grid.gsd).astype(int)
    row = np.floor((grid.y0 - G[:, 1]) / grid.gsd).astype(int)
    inside = (col >= 0) & (row >= 0) & (col < grid.width) & (row < grid.height)
    rc, cc = np.clip(row, 0, grid.height - 1), np.clip(col, 0, grid.width - 1)
    in_lit = inside & lit_any[rc, cc]
    d = np.where(inside, dem[rc, cc], np.nan) - G[:, 2]
    ok = np.isfinite(d)
    e = 100 * np.abs(d[ok]) / depth
    print(f"DEM vs COLMAP: {len(pts)} points on {len(common)} common frames, {int(in_lit.sum())} in the well-lit "
          f"footprint, {int(ok.sum())} on the DEM ({100 * ok.sum() / max(int(in_lit.sum()), 1):.1f} %); |DEM - point| "
          f"median {np.median(e):.2f} %, p90 {np.percentile(e, 90):.2f} %, RMS {np.sqrt(np.mean(e ** 2)):.2f} % of the "
          f"{depth:.3g} scene depth; median signed {100 * np.median(d[ok]) / depth:+.2f} %")


if __name__ == "__main__":
    main()
