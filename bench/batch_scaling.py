"""Campaign throughput: dives/min with 1 and 2 local workers, and through a real Dask scheduler.

The campaign is N short dives cut from sample_data/ (default 6 × 4 s). The cluster path
starts `dask scheduler` and two `dask worker` processes on 127.0.0.1 and runs the same
campaign through `vbm batch --scheduler tcp://127.0.0.1:PORT`, to show it works end to end.

    .venv/bin/python bench/batch_scaling.py [--dives 6] [--seconds 4]
"""
from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd
import yaml

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"
BIN = Path(sys.executable).parent


def make_campaign(folder: Path, dives: int, seconds: float) -> Path:
    duration = 15.0
    entries = []
    for i in range(dives):
        start = (i * seconds) % max(duration - seconds, 1.0)
        entries.append({"name": f"dive-{i:02d}", "start": round(start, 3), "end": round(start + seconds, 3)})
    doc = {"defaults": {"video": str(SAMPLE / "video.mp4"), "camera": str(SAMPLE / "camera_true.yaml"),
                        "overrides": {"camera": {"flatport_working_distance_m": 0.15}}},
           "dives": entries}
    path = folder / "campaign.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def run(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dives", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=4.0, help="length of each dive clip (s of video)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="vbm-batch-bench-"))
    try:
        campaign = make_campaign(tmp, args.dives, args.seconds)
        rows = []
        for workers in (1, 2):
            out = tmp / f"local{workers}"
            secs = run([str(BIN / "vbm"), "-q", "batch", str(campaign), "-o", str(out), "--workers", str(workers)])
            ok = (pd.read_csv(out / "campaign.csv")["status"] == "ok").sum()
            rows.append((f"LocalCluster, {workers} worker(s)", secs, ok))
        port = free_port()
        procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                   "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        time.sleep(3)
        for _ in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", f"tcp://127.0.0.1:{port}",
                                           "--nthreads", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        time.sleep(5)
        try:
            out = tmp / "scheduler"
            secs = run([str(BIN / "vbm"), "-q", "batch", str(campaign), "-o", str(out),
                        "--scheduler", f"tcp://127.0.0.1:{port}"])
            ok = (pd.read_csv(out / "campaign.csv")["status"] == "ok").sum()
            rows.append(("dask scheduler + 2 dask worker processes (loopback)", secs, ok))
        finally:
            for p in procs[::-1]:
                p.terminate()
            for p in procs:
                p.wait(timeout=30)
        video_s = args.dives * args.seconds
        print(f"campaign: {args.dives} dives × {args.seconds:g} s of 640×480 video ({video_s:g} s in all), "
              f"{__import__('os').cpu_count()} cores")
        print("| cluster | wall time (s) | dives ok | dives/min | video s per wall s |")
        print("|---|---|---|---|---|")
        for name, secs, ok in rows:
            print(f"| {name} | {secs:.1f} | {ok}/{args.dives} | {60 * args.dives / secs:.2f} | {video_s / secs:.2f} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
