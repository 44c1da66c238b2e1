"""``vbm track`` on a folder of stills with ground truth (``vbm simulate pool``): % posed, maps, ATE.

    .venv/bin/python bench/stills_accuracy.py /tmp/pool/s0 --out /tmp/pool/run_s0
    .venv/bin/python bench/stills_accuracy.py /tmp/pool/s1 --stride 2 --out /tmp/pool/run_s1_2

The dataset folder holds ``stills/``, ``camera_true.yaml`` and ``ground_truth.csv`` (render one
with ``vbm simulate pool --seed N -o DIR``). The run is tracked at ``--fps`` (1 by default, the
stills' rate; with ``--stride k`` the input rate is 1/k of it). A folder without ``stills/`` is
tracked from its ``video.mp4`` at the video's rate (a ``vbm simulate`` survey; ``--config`` with
``stills: {min_main_fraction: 1.01}`` forces the stills mode on). The ATE is after a Sim(3)
(Umeyama) alignment of the largest map's posed frames, and pooled over every map of 3 frames
or more (each aligned on its own), as ``bench/track_accuracy.py``'s ``evaluate``. CPU time is
of the ``vbm track`` child (user + system); wall time on a shared machine is pessimistic.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--fps", type=float, default=1.0)
    ap.add_argument("--config", type=str, default=None)
    ap.add_argument("--reuse", action="store_true", help="evaluate an existing run folder")
    a = ap.parse_args()
    import numpy as np

    from track_accuracy import evaluate
    from vbm.io.trajectory import read_trajectory_table
    wall = cpu = float("nan")
    if not a.reuse:
        stills = a.dataset / "stills"
        src = [str(stills), "--fps", str(a.fps)] if stills.is_dir() else [str(a.dataset / "video.mp4")]
        cmd = [str(Path(sys.executable).parent / "vbm"), "track", *src, "--camera",
               str(a.dataset / "camera_true.yaml"), "--stride", str(a.stride), "-o", str(a.out)]
        if a.config:
            cmd += ["--config", a.config]
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    t = read_trajectory_table(a.out / "trajectory.csv")
    ok = t["x"].notna().to_numpy()
    frames = t["frame"].to_numpy(int)
    seg = t["segment"].to_numpy(int, na_value=-1)
    pos = t[["x", "y", "z"]].to_numpy(float)
    pooled = evaluate(pos[ok], frames[ok], a.dataset, seg[ok])
    main = ok & (seg == 0)
    largest = evaluate(pos[main], frames[main], a.dataset)
    info = json.loads((a.out / "run.json").read_text())
    st = info.get("stills", {})
    n = len(t)
    print(f"{a.dataset.name} stride {a.stride}: {int(ok.sum())}/{n} posed ({100 * ok.sum() / n:.1f} %), "
          f"{pooled['maps']} maps, largest {int(main.sum())} frames; ATE largest map "
          f"{100 * largest['ate_m']:.2f} cm, pooled {100 * pooled['ate_m']:.2f} cm "
          f"(path {pooled['path_m']:.1f} m); stills mode used: {st.get('used')} ({st.get('reason')}); "
          f"wall {wall:.1f} s, CPU {cpu:.1f} s")
    print(json.dumps({"posed": int(ok.sum()), "frames": n, "maps": pooled["maps"], "largest": int(main.sum()),
                      "ate_largest_cm": 100 * largest["ate_m"], "ate_pooled_cm": 100 * pooled["ate_m"],
                      "wall_s": wall, "cpu_s": cpu, "stills": {k: v for k, v in st.items() if k != "reason"}},
                     default=lambda v: float(v) if isinstance(v, np.floating) else str(v)))


if __name__ == "__main__":
    main()
