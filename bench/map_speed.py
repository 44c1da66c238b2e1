"""`vbm map` time next to `vbm track` time on the same run, at the default GSD (target: map ≤ 2× track),
and the map's accuracy where the dataset has the truth.

Tracks a dataset's video (sample_data/ by default), aligns it to its marker or exact poses
(`--align-method`, default sim3_view: the frame `vbm map --markers` fits), maps it, and prints
wall and CPU seconds of both and their ratio, with the map's peak memory. With the dataset's
scene.ply and orthophoto_height.tif (vbm simulate writes both) it also prints the dense cloud's
and the mesh's RMSE to the true surface and the DEM's height RMSE, in mm and in % of the true
viewing distance (each camera's optical axis ray-cast onto scene.ply; about the altitude for a
down-looking camera). Issue targets for the survey: dense and DEM ≤ 1 % of the altitude.
CPU time includes child processes (the tracker's bundle-adjustment worker). Wall times on a
shared machine are pessimistic; the CPU ratio is the figure to compare.

    .venv/bin/python bench/map_speed.py                         # sample_data (basin)
    .venv/bin/python bench/map_speed.py --data DATASET --run RUN   # an already tracked run of DATASET
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def cpu_now() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + ch.ru_utime + ch.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "sample_data", help="a vbm simulate dataset folder")
    ap.add_argument("--run", type=Path, default=None, help="its run folder, if already tracked (run.json timings used)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--working-distance", type=float, default=None, help="flat-port working distance (m)")
    ap.add_argument("--align-method", default="sim3_view", help="vbm evaluate alignment that places the map")
    args = ap.parse_args()

    import numpy as np

    from vbm.config import load_config, merge
    from vbm.dense import build_map
    from vbm.evaluate import evaluate
    from vbm.io.trajectory import read_trajectory
    from vbm.slam import track_video

    work = args.out or Path(tempfile.mkdtemp(prefix="vbm-map-speed-"))
    work.mkdir(parents=True, exist_ok=True)
    data = args.data
    run = args.run
    if run is None:
        run = work / "run"
        wd = args.working_distance
        if wd is None:
            gt = read_trajectory(data / "ground_truth.csv")
            wd = float(max(0.05, np.median(gt.positions[:, 2])))
        cfg = merge(load_config("track"), {"camera": {"flatport_working_distance_m": wd}})
        t0, c0 = time.perf_counter(), cpu_now()
        track_video(data / "video.mp4", data / "camera_true.yaml", cfg, run)
        track_wall, track_cpu = time.perf_counter() - t0, cpu_now() - c0
    else:
        info = json.loads((run / "run.json").read_text())
        track_wall, track_cpu = float(info["wall_time_s"]), float("nan")
    report = evaluate(run, data / "ground_truth.csv", work / "report", plots=False, align=args.align_method)
    del report
    ref_dem = data / "orthophoto_height.tif"
    t0, c0 = time.perf_counter(), cpu_now()
    res = build_map(run, work / "map", align=work / "report" / "alignment.json", camera=data / "camera_true.yaml",
                    video=data / "video.mp4", reference_dem=ref_dem if ref_dem.is_file() else None)
    map_wall, map_cpu = time.perf_counter() - t0, cpu_now() - c0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    n = res.numbers
    print(f"dataset {data} ({n['keyframes']['with_depth']} keyframes with depth, GSD {1e3 * n['gsd_m']:.3f} mm, "
          f"{n['dense_points']} dense points)")
    print(f"track: {track_wall:7.1f} s wall  {track_cpu:7.1f} s CPU")
    print(f"map:   {map_wall:7.1f} s wall  {map_cpu:7.1f} s CPU   (stages: "
          + ", ".join(f"{k} {v:.1f} s" for k, v in n["timings_s"].items()) + ")")
    print(f"map / track: {map_wall / track_wall:.2f} wall, {map_cpu / track_cpu:.2f} CPU (target <= 2)")
    print(f"peak memory of this process: {peak_mb:.0f} MB")
    if (data / "scene.ply").is_file():
        accuracy(data, res, args.align_method)


def true_viewing_distance(data: Path) -> float:
    """Median distance from the true camera poses along their optical axes to scene.ply."""
    import numpy as np
    import open3d as o3d

    from vbm.io.ply import read_triangle_mesh
    from vbm.io.trajectory import read_trajectory

    T = read_trajectory(data / "ground_truth.csv").poses()
    mesh = read_triangle_mesh(data / "scene.ply")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rays = np.hstack([T[:, :3, 3], T[:, :3, 2]]).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return float(np.median(hit[np.isfinite(hit)]))


def accuracy(data: Path, res, method: str) -> None:
    """Dense cloud, mesh and DEM against the truth, in mm and % of the viewing distance."""
    from vbm.evaluate.map_accuracy import ReferenceSurface, map_accuracy

    h = true_viewing_distance(data)
    surface = ReferenceSurface(data / "scene.ply")
    print(f"accuracy (map placed by the {method} alignment to the true poses; viewing distance {h:.3f} m):")
    for name in ("dense.ply", "mesh.ply"):
        if name in res.files:
            rmse = map_accuracy(res.files[name], surface, None).summary()["rmse"]
            print(f"  {name:9s} RMSE to scene.ply {1e3 * rmse:6.2f} mm = {100 * rmse / h:.2f} % of the viewing distance")
    dem = (res.numbers.get("reference_checks") or {}).get("dem")
    if dem:
        rmse = float(dem["height_rmse_m"])
        print(f"  DEM       height RMSE       {1e3 * rmse:6.2f} mm = {100 * rmse / h:.2f} % of the viewing distance "
              f"(mean {1e3 * float(dem['height_mean_m']):+.2f} mm, rugosity {dem['rugosity_error_pct']:+.2f} %)")


if __name__ == "__main__":
    main()
