"""Time `vbm evaluate` on a synthetic 1,000,000-pose trajectory pair (target: under 10 s).

Writes a TUM ground truth and a noisy, similarity-transformed TUM estimate (30 Hz, a
wandering survey path), then times `vbm.evaluate.evaluate()` end to end — reading both files,
association, Sim(3) alignment, APE, RPE (per frame and over 5 path windows), errors.csv and the
report — with and without plots, and prints the stage timings. On the shared 2-core machine
used for development, timings are pessimistic.

    .venv/bin/python bench/evaluate_speed.py [--poses 1000000] [--keep DIR]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from vbm.evaluate import evaluate
from vbm.geometry.lie import so3_exp
from vbm.geometry.quaternion import matrix_to_quat
from vbm.io.trajectory import Trajectory, write_tum


def make_pair(folder: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    """A ground truth and an estimate (Sim(3)-transformed, 5 mm noise, 1 % drift) as TUM files."""
    rng = np.random.default_rng(seed)
    t = 1.6e9 + np.arange(n) / 30.0
    p = np.cumsum(rng.normal(size=(n, 3)) * 0.003, axis=0)
    R = so3_exp(np.cumsum(rng.normal(size=(n, 3)) * 0.002, axis=0))
    gt = Trajectory(t, p, matrix_to_quat(R))
    Rs = so3_exp(np.array([0.3, -0.2, 1.0]))
    est_p = (0.5 * (p + rng.normal(size=p.shape) * 0.005) @ Rs.T) + [1.0, -2.0, 0.5]
    est_p *= (1.0 + 0.01 * np.arange(n) / n)[:, None]
    est = Trajectory(t + rng.uniform(-0.004, 0.004, n), est_p,
                     matrix_to_quat(np.einsum("ij,njk->nik", Rs, R)))
    write_tum(folder / "gt.tum", gt)
    write_tum(folder / "est.tum", est)
    return folder / "est.tum", folder / "gt.tum"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--keep", type=Path, default=None, help="keep the files and the report here")
    ap.add_argument("--reuse", action="store_true", help="reuse est.tum / gt.tum already in --keep")
    args = ap.parse_args()
    folder = args.keep or Path(tempfile.mkdtemp(prefix="vbm-bench-eval-"))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        if args.reuse and (folder / "est.tum").is_file() and (folder / "gt.tum").is_file():
            est, gt = folder / "est.tum", folder / "gt.tum"
            print(f"reusing {est} and {gt}")
        else:
            est, gt = make_pair(folder, args.poses)
            print(f"wrote a {args.poses:,}-pose pair in {time.perf_counter() - t0:.1f} s ({folder})")
        # warm-up on a tiny pair: numba compiles (cached) and imports, not part of the figure
        small = folder / "warm"
        small.mkdir(exist_ok=True)
        e2, g2 = make_pair(small, 1000)
        evaluate(e2, g2, small / "report")
        for plots in (False, True):
            t0, c0 = time.perf_counter(), time.process_time()
            res = evaluate(est, gt, folder / f"report_plots_{plots}", plots=plots)
            total, cpu = time.perf_counter() - t0, time.process_time() - c0
            stages = ", ".join(f"{k} {v:.2f} s" for k, v in res.timings.items() if k != "total")
            print(f"evaluate {'with' if plots else 'without'} plots: {total:.2f} s wall, {cpu:.2f} s CPU for "
                  f"{res.association.n_matched:,} matched poses ({stages})")
        s = res.summary()["radius"]
        print(f"APE radius RMSE {1000 * s['rmse']:.2f} mm, scale {res.alignment.scale:.6f}; "
              f"target < 10 s: {'met' if total < 10 else 'NOT met'} in wall time, "
              f"{'met' if cpu < 10 else 'NOT met'} in CPU time (shared machine: wall time is pessimistic; "
              f"CPU time includes BLAS threads)")
    finally:
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
