"""Throughput of the flat-port camera (OpenCV lens): project and unproject of 1,000,000 points.

One core (NUMBA_NUM_THREADS=1, no parallel kernels), after JIT warm-up; prints M points/s.
Target: ≥ 5 M points/s each. On a shared machine the figures are pessimistic.
Usage: python bench/camera_speed.py [--n 1000000] [--repeat 5]
"""
from __future__ import annotations

import os

os.environ["NUMBA_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from vbm.camera import FlatPortCamera, FlatPortHousing, OpenCVCamera  # noqa: E402


def best_time(fn, repeat: int) -> float:
    """Smallest wall time of ``repeat`` calls (the least disturbed by other processes)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    # A 640×480 webcam with mild barrel distortion behind a 5 mm acrylic port, 30 mm away, 2° tilt.
    lens = OpenCVCamera(640, 480, 417.0, 417.0, 319.5, 239.5, k1=-0.12, k2=0.03, p1=4e-4, p2=-3e-4, k3=-0.002)
    tilt = np.radians(2.0)
    cam = FlatPortCamera(lens, FlatPortHousing(normal=(np.sin(tilt), 0.0, np.cos(tilt)), distance=0.03,
                                               thickness=0.005, n_glass=1.49, n_water=1.333))
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.uniform(0, 639, args.n), rng.uniform(0, 479, args.n)])
    depth = rng.uniform(0.05, 20.0, args.n)

    cam.project(np.array([[0.0, 0.0, 1.0]]))  # JIT warm-up (compiled code is cached on disk)
    cam.unproject(px[:10])
    origins, dirs, valid = cam.unproject_valid(px)
    points = origins + depth[:, None] * dirs

    t_un = best_time(lambda: cam.unproject(px), args.repeat)
    t_pr = best_time(lambda: cam.project(points), args.repeat)
    q, qv = cam.project(points)
    err = np.abs(q[qv] - px[qv]).max()
    print(f"flat-port camera (opencv lens), {args.n:,} points, 1 thread, best of {args.repeat}:")
    print(f"  unproject: {args.n / t_un / 1e6:6.2f} M points/s  ({t_un * 1e3:.1f} ms)")
    print(f"  project:   {args.n / t_pr / 1e6:6.2f} M points/s  ({t_pr * 1e3:.1f} ms)")
    print(f"  round trip: {valid.mean() * 100:.1f}% valid, max |project(unproject(px)) - px| = {err:.2e} px")


if __name__ == "__main__":
    main()
