"""`vbm map` time next to `vbm track` time on the same run, at the default GSD (target: map ≤ 2× track).

Tracks a dataset's video (sample_data/ by default), aligns it to its marker or exact poses, maps
it, and prints wall and CPU seconds of both and their ratio, with the map's peak memory.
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
    report = evaluate(run, data / "ground_truth.csv", work / "report", plots=False)
    del report
    t0, c0 = time.perf_counter(), cpu_now()
    res = build_map(run, work / "map", align=work / "report" / "alignment.json", camera=data / "camera_true.yaml",
                    video=data / "video.mp4")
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


if __name__ == "__main__":
    main()
