"""The README's results table: every number in it is measured by this one script.

Runs the whole chain on sample_data/ (as `vbm demo` does), then the camera, evaluation and
RT-3DP benchmarks as subprocesses, and prints one Markdown table with the targets and the
seed papers' figures beside vbm's. Timings depend on how busy the 2 cores are.

    .venv/bin/python bench/results.py [--rt3dp-runs 10] [--skip-rt3dp]
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def bench_output(script: str, *args: str) -> str:
    """Run bench/<script> and return what it printed (fails loudly if it fails)."""
    proc = subprocess.run([sys.executable, str(REPO / "bench" / script), *args], capture_output=True,
                          text=True, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(f"bench/{script} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc.stdout


def grab(pattern: str, text: str, what: str) -> re.Match:
    m = re.search(pattern, text)
    if m is None:
        raise RuntimeError(f"could not find {what} in the benchmark output:\n{text}")
    return m


def chain_rows(work: Path) -> list[tuple[str, str, str]]:
    import json

    from vbm.demo import run_demo, sample_data_dir
    from vbm.io.camera_file import load_camera

    res = run_demo(sample_data_dir(), work)
    bad = [s for s in res.steps if s.status != "ok"]
    if bad:
        raise RuntimeError(f"the chain did not complete: {bad}")
    n = res.numbers
    true_cam = load_camera(sample_data_dir() / "camera_true.yaml")
    cam = load_camera(work / "camera.yaml")
    port_err_mm = 1e3 * abs(cam.housing.distance - true_cam.housing.distance)
    exact = res.exact_evaluation.summary()
    maps = {m.name: m for m in res.evaluation.maps} if res.evaluation.maps else {}
    run = json.loads((work / "run" / "run.json").read_text())
    rows = [
        ("calibration RMS under water, flat-port model (px)", f"{n['calibration_rms_px']:.3f}",
         "≤ 0.3 (mapping needs 0.2–0.5; seed 001: 1.9)"),
        ("flat-port interface distance recovered (error, mm)", f"{port_err_mm:.2f}", "≤ 1"),
        ("frames with a pose (%)", f"{100.0 * n['frames_tracked'] / n['frames_total']:.1f}", "≥ 99"),
        ("tracking speed, end to end incl. decoding (frames/s)", f"{n['fps']:.1f}", "≥ 30 (seed 001: ~2)"),
        ("per-axis RMSE x / y / z vs exact truth, Sim(3)-aligned (mm)",
         " / ".join(f"{1e3 * exact[a]['rmse']:.2f}" for a in "xyz"), "≤ 1 each (seed 001: 1.1 / 1.5 / 2.3)"),
        ("ATE RMSE vs fiducial-marker ground truth (mm)", f"{1e3 * n['ate_rmse_m']:.2f}", "—"),
        ("peak memory of tracking (MB)", f"{run['peak_memory_mb']:.0f}", "≤ 2000"),
    ]
    for name, m in maps.items():
        if "filtered" in str(name):
            st = m.summary()
            rows.append(("filtered map: RMSE distance to the true surface (mm)", f"{1e3 * st['rmse']:.2f}", "—"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rt3dp-runs", type=int, default=10)
    ap.add_argument("--skip-rt3dp", action="store_true")
    args = ap.parse_args()
    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory(prefix="vbm-results-") as tmp:
        rows += [("**sample_data (basin, seed 001's setup): calibrate → track → markers → evaluate**", "", "")]
        rows += chain_rows(Path(tmp) / "chain")

    out = bench_output("camera_speed.py")
    un = grab(r"unproject:\s+([\d.]+) M points/s", out, "unproject speed").group(1)
    # anchored at the line start: "project:" also matches inside the "unproject:" line above it
    pr = grab(r"(?m)^\s*project:\s+([\d.]+) M points/s", out, "project speed").group(1)
    rows += [("**cameras** (`bench/camera_speed.py`)", "", ""),
             ("flat-port project / unproject, 1 core (M points/s)", f"{pr} / {un}", "≥ 5 each")]

    out = bench_output("evaluate_speed.py", "--poses", "1000000")
    m = grab(r"evaluate without plots: ([\d.]+) s wall, ([\d.]+) s CPU", out, "evaluate time")
    rows += [("**evaluate** (`bench/evaluate_speed.py`)", "", ""),
             ("1,000,000-pose pair evaluated, wall / CPU (s)", f"{m.group(1)} / {m.group(2)}", "< 10")]

    if not args.skip_rt3dp:
        out = bench_output("rt3dp_experiment.py", "--runs", str(args.rt3dp_runs), "--no-mono")
        rows += [(f"**stereo RT-3DP** (`bench/rt3dp_experiment.py`, {args.rt3dp_runs} runs per background)", "", "")]
        for axis, unit in (("x", "mm"), ("y", "mm"), ("z", "mm"), ("ε3", "deg")):
            line = grab(rf"(?m)^{re.escape(axis)}[^\n]*", out, f"Table 1 row {axis}").group(0)
            nums = re.findall(r"-?\d+\.\d+", line)
            rows.append((f"mean error {axis}, background A / B ({unit})", f"{nums[0]} / {nums[2]}",
                         f"≤ {nums[1]} / {nums[3]} (seed 000, Table 1)"))
        for bg in ("A", "B"):
            ms = grab(rf"time per frame \({bg}[^:]*: ([\d.]+) ms", out, f"time per frame {bg}").group(1)
            rows.append((f"time per frame, background {bg} (ms)", ms, "≤ 33 (video rate)"))

    print("| measure | vbm | target / reference |")
    print("|---|---|---|")
    for name, value, ref in rows:
        print(f"| {name} | {value} | {ref} |")


if __name__ == "__main__":
    main()
