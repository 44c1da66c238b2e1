"""How much of what the keyframes see well lit a ``vbm map`` covers, and its DEM against COLMAP's points.

Coverage: vbm map's own figure (``vbm.dense.coverage``, map.json ``coverage``), computed again
here from the map's DEM with configs/map.yaml's settings: the cells that ≥ 2 keyframes saw well lit
(the vehicle's lights fall off into a dark corner and a vignetted rim, where no map is expected),
over the raster's extent and the keyframes' own, and the fraction of them that have a height.
Accuracy (``--colmap MODEL``, a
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
    from vbm.config import load_config
    from vbm.dense.coverage import footprint_coverage
    from vbm.dense.depth import virtual_camera
    from vbm.dense.fusion import camera_in_map
    from vbm.dense.ground import GroundFrame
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
    run = load_run(a.run, None, None)
    cfg = load_config("map", None)
    wd = (run.info.get("camera") or {}).get("working_distance_m")
    vcam = virtual_camera(run.camera, float(cfg["depth"]["scale"]), wd, exact_rays=False)
    plans = plan_keyframes(run, vcam, cfg["depth"])
    pose = {int(f): T for f, T in zip(run.frames, run.T_wc)}
    views = ((colour, vcam.K, camera_in_map(pose[plan.frame], S)[0], vcam.valid)
             for plan, colour, _, _ in stream_keyframes(run, plans, vcam, depth=False))
    ground = GroundFrame(Rg, og, str(info["ground"].get("kind", "")))
    c = footprint_coverage(dem, dem, grid, ground, views, int(cfg["coverage"]["max_cells"]),
                           float(cfg["coverage"]["blur_fraction"]), float(cfg["coverage"]["lit_fraction"]),
                           int(cfg["coverage"]["min_views"]))
    filled = info.get("holes_filled") or {}
    print(f"coverage of the keyframes' well-lit footprint: {100 * c.mapped_fraction:.1f} % of {c.footprint_cells} "
          f"sampled cells, every {c.step} px (mapped outside it: {c.outside_cells}; filled holes: "
          f"{filled.get('filled_pixels', 0)} px); map.json's own: {info.get('coverage')}")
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
    in_lit = inside & c.at(row, col)
    d = np.where(inside, dem[rc, cc], np.nan) - G[:, 2]
    ok = np.isfinite(d)
    e = 100 * np.abs(d[ok]) / depth
    print(f"DEM vs COLMAP: {len(pts)} points on {len(common)} common frames, {int(in_lit.sum())} in the well-lit "
          f"footprint, {int(ok.sum())} on the DEM ({100 * ok.sum() / max(int(in_lit.sum()), 1):.1f} %); |DEM - point| "
          f"median {np.median(e):.2f} %, p90 {np.percentile(e, 90):.2f} %, RMS {np.sqrt(np.mean(e ** 2)):.2f} % of the "
          f"{depth:.3g} scene depth; median signed {100 * np.median(d[ok]) / depth:+.2f} %")


if __name__ == "__main__":
    main()
