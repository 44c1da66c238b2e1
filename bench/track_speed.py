"""Speed and memory of ``vbm track`` at 640×480: per-stage costs, and time/memory vs video length.

    .venv/bin/python bench/track_speed.py --dataset /tmp/vbm_bench/basin_600_s0    # a simulated dive
    .venv/bin/python bench/track_speed.py --minutes 1 2 5                          # length scaling
    .venv/bin/python bench/track_speed.py --minutes 5 20 60                        # the issue's curve (long)

Length runs use a fast planar-seabed renderer (``vbm.slam.synthetic``) written to an mp4 first,
so decoding is part of the measurement and rendering is not. Each run is a fresh subprocess
(its own peak RSS). On this shared 2-core machine wall-clock fps is pessimistic; CPU-time fps
(process time of all threads plus the BA worker process) is printed next to it. Profile with ``--profile`` (pyinstrument).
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

from vbm.slam import peak_rss_mb  # noqa: E402  (VmHWM: a child's own peak, not its parent's)




def make_long_video(minutes: float, root: Path, fps: float = 30.0) -> Path:
    out = root / f"lawnmower_{minutes:g}min"
    if (out / "done").is_file():
        return out
    from vbm.io.camera_file import save_camera
    from vbm.io.video import VideoWriter
    from vbm.slam.synthetic import PlanarClip, default_camera, lawnmower_path
    n = int(round(minutes * 60 * fps))
    cam = default_camera()
    out.mkdir(parents=True, exist_ok=True)
    clip = PlanarClip(cam, lawnmower_path(n), fps=fps)
    with VideoWriter(out / "video.mp4", fps, cam.image_size) as w:
        for f in clip:
            w.write(f.image)
    save_camera(out / "camera.yaml", cam)
    (out / "done").write_text(str(n))
    return out


SWEEP_SIZES = ((640, 480), (1280, 720), (1920, 1080), (3840, 2160))


def sweep_dataset(size: tuple[int, int], frames: int, root: Path, seed: int = 0) -> Path:
    """The ``survey`` scenario rendered at ``size`` (same 70° horizontal field of view), cached."""
    w, h = size
    out = root / f"survey_{w}x{h}_{frames}_s{seed}"
    if (out / "dataset.json").is_file():
        return out
    from vbm.simulate import generate_dataset, load_scenario
    cfg, _ = load_scenario("survey")
    cfg["camera"]["lens"].update(width=w, height=h)
    for k in ("water", "air"):   # the sweep tracks the video only: a token calibration set
        cfg["calib"][k]["count"] = 1
    generate_dataset(cfg, out, seed=seed, frames=frames)
    return out


def worker(video: Path, camera: Path, out: Path, profile: bool, config: dict | None = None) -> dict:
    from vbm.slam import track_video
    prof = None
    if profile:
        from pyinstrument import Profiler
        prof = Profiler()
        prof.start()
    t0, c0 = time.perf_counter(), time.process_time()
    res = track_video(video, camera, {}, out)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)   # the BA worker process, after it exited
    cpu += ch.ru_utime + ch.ru_stime
    if prof is not None:
        prof.stop()
        (out / "profile.txt").write_text(prof.output_text(unicode=False, color=False))
    info = json.loads((out / "run.json").read_text())
    return {"frames": res.n_frames, "wall_s": wall, "cpu_s": cpu, "loop_s": info["loop_time_s"],
            "posed_pct": 100 * res.posed_fraction, "keyframes": res.n_keyframes, "points": res.n_map_points,
            "ms_per_frame": info["timings_ms_per_frame"],
            "peak_mb": peak_rss_mb()}


def run(video: Path, camera: Path, out: Path, profile: bool) -> dict:
    p = subprocess.run([sys.executable, __file__, "--worker", str(video), str(camera), str(out)]
                       + (["--profile"] if profile else []), capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(p.stderr)
    return json.loads(p.stdout.strip().splitlines()[-1])


def show(label: str, r: dict) -> None:
    print(f"{label}: {r['frames']} frames, {r['posed_pct']:.1f} % posed, {r['keyframes']} keyframes, "
          f"{r['points']} points")
    print(f"  wall {r['wall_s']:.1f} s ({r['frames'] / r['wall_s']:.1f} fps end to end, "
          f"{r['frames'] / r['loop_s']:.1f} fps in the frame loop); CPU {r['cpu_s']:.1f} s "
          f"({r['frames'] / r['cpu_s']:.1f} fps); peak memory {r['peak_mb']:.0f} MB")
    print("  ms/frame: " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["ms_per_frame"].items(), key=lambda kv: -kv[1])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, nargs="*", default=[], help="vbm simulate folders (video.mp4, camera_true.yaml)")
    ap.add_argument("--minutes", type=float, nargs="*", default=[], help="synthetic dive lengths")
    ap.add_argument("--data", type=Path, default=Path("/tmp/vbm_bench"))
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(Path(a.worker[0]), Path(a.worker[1]), Path(a.worker[2]), a.profile)))
        return
    if not a.dataset and not a.minutes:
        a.minutes = [1.0]
    for ds in a.dataset:
        show(ds.name, run(ds / "video.mp4", ds / "camera_true.yaml", a.data / f"speed_{ds.resolve().name}",
                          a.profile))
    curve = []
    for mnt in a.minutes:
        d = make_long_video(mnt, a.data)
        r = run(d / "video.mp4", d / "camera.yaml", d / "run", a.profile)
        show(f"{mnt:g} min synthetic survey", r)
        curve.append((mnt, r))
    if curve:
        print(f"{'minutes':>8s} {'frames':>7s} {'wall s':>8s} {'ms/frame':>9s} {'cpu ms/frame':>12s} {'peak MB':>8s}")
        for mnt, r in curve:
            print(f"{mnt:8g} {r['frames']:7d} {r['wall_s']:8.1f} {1000 * r['wall_s'] / r['frames']:9.2f} "
                  f"{1000 * r['cpu_s'] / r['frames']:12.2f} {r['peak_mb']:8.0f}")


if __name__ == "__main__":
    main()
