"""Speed and memory of ``vbm track``: per-stage costs, time/memory vs video length, and vs resolution.

    .venv/bin/python bench/track_speed.py --dataset /tmp/vbm_bench/basin_600_s0    # a simulated dive
    .venv/bin/python bench/track_speed.py --sweep 300      # 640×480 .. 3840×2160 at auto and 640 px processing
    .venv/bin/python bench/track_speed.py --sweep 300 --no-refine   # the same without the offline refinement pass
    .venv/bin/python bench/track_speed.py --video ../shared/data/real_underwater_clips/aqualoc_snippet.mp4 \
        ../shared/data/real_underwater_clips/aqualoc_camera.yaml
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


def sweep_dataset(size: tuple[int, int], frames: int, root: Path) -> Path:
    """One planar lawn-mower survey rendered at ``size``, cached (``vbm.slam.synthetic``'s scene).

    The same seabed (a 4096² texture, 2 mm texels), path and 70° horizontal field of view at
    every size, so sizes differ only in pixels. Frames are the plane-induced homography of
    ``PlanarClip`` plus sensor noise drawn once per size (drawing fresh 4K noise per frame
    would dominate the rendering); written with vbm's mp4 writer (MPEG-4 part 2: OpenCV's
    wheels carry no H.264 encoder), so decoding is part of the measurement.
    """
    import math

    import numpy as np

    from vbm.camera.pinhole import PinholeCamera
    from vbm.io.atomic import atomic_write_text
    from vbm.io.camera_file import save_camera
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv
    from vbm.io.video import VideoWriter
    from vbm.slam.synthetic import PlanarClip, lawnmower_path
    w, h = size
    out = root / f"planar_survey_{w}x{h}_{frames}"
    if (out / "dataset.json").is_file():
        return out
    out.mkdir(parents=True, exist_ok=True)
    f = (w / 2) / math.tan(math.radians(70 / 2))
    cam = PinholeCamera(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    # 2 cm/frame at 30 fps (0.6 m/s), lines 4 m long and 0.7 m apart: a turn within 300 frames
    T = lawnmower_path(frames, speed=0.02, line_m=4.0)
    clip = PlanarClip(cam, T, texture_size=4096, metres_per_texel=0.002, noise=0.0)
    rng = np.random.default_rng(0)
    noise = [rng.normal(0, 2.0, (h, w, 3)).astype(np.int16) for _ in range(7)]
    with VideoWriter(out / "video.mp4", 30.0, (w, h)) as wr:
        for i in range(frames):
            img = clip.render(i).astype(np.int16) + noise[i % 7]
            wr.write(np.clip(img, 0, 255).astype(np.uint8))
    save_camera(out / "camera_true.yaml", cam)
    write_trajectory_csv(out / "ground_truth.csv",
                         trajectory_table(np.arange(frames), np.arange(frames) / 30.0, T, ["tracked"] * frames))
    atomic_write_text(out / "dataset.json", json.dumps({"scenario": "planar lawn-mower survey", "frames": frames,
                                                        "size": [w, h]}) + "\n")
    return out


def ate_mm(run: Path, ds: Path) -> tuple[float, float]:
    """(ATE RMSE after Sim(3) alignment in mm, % frames posed) against the rendered poses."""
    import numpy as np
    import pandas as pd

    from vbm.geometry.umeyama import umeyama_alignment
    est = pd.read_csv(run / "trajectory.csv")
    gt = pd.read_csv(ds / "ground_truth.csv").set_index("frame")
    ok = est["x"].notna().to_numpy()
    P = est[["x", "y", "z"]].to_numpy()[ok]
    G = gt.loc[est["frame"].to_numpy()[ok], ["x", "y", "z"]].to_numpy()
    R, t, c = umeyama_alignment(P, G, with_scale=True)
    err = np.linalg.norm((c * (R @ P.T)).T + t - G, axis=1)
    return 1000 * float(np.sqrt(np.mean(err ** 2))), 100 * float(ok.mean())


def sweep(frames: int, root: Path, sizes: list[tuple[int, int]], base: dict | None = None) -> None:
    """Each size tracked at the auto processing width and at 640 px ("640×480-equivalent detail")."""
    rows = []
    for size in sizes:
        ds = sweep_dataset(size, frames, root)
        for label, pw in (("auto", None), ("640", 640)):
            if pw is not None and size[0] <= 640:
                continue
            from vbm.config import merge
            cfg = merge(base or {}, {} if pw is None else {"frontend": {"process_width": pw}})
            r = run(ds / "video.mp4", ds / "camera_true.yaml", root / f"run_{size[0]}x{size[1]}_{label}", False, cfg)
            r["ate_mm"], r["posed_pct"] = ate_mm(root / f"run_{size[0]}x{size[1]}_{label}", ds)
            show(f"{size[0]}×{size[1]} at process width {label} ({r['processing'][0]}×{r['processing'][1]})", r)
            rows.append((size, label, r))
    print()
    print("fps wall = end to end: decoding, tracking, global BA, the offline refinement and the run folder (what "
          "`vbm track` takes); fps loop = the frame loop alone (decode-ahead, tracking, local mapping). Wall fps are "
          "pessimistic on a shared machine, CPU ms/frame is the cost. 'main' = the tracking thread's CPU, "
          "'decode' = the decode-ahead thread's.")
    print(f"{'input':>10s} {'process':>9s} {'posed %':>8s} {'ATE mm':>7s} {'ATE/640':>8s} {'fps wall':>9s} "
          f"{'fps loop':>9s} {'CPU ms/f':>9s} {'loop CPU':>9s} {'main ms/f':>10s} {'decode ms/f':>12s} {'refine ms/f':>12s} "
          f"{'refine all':>11s} {'load':>9s}")
    ref = {s: r["ate_mm"] for s, lab, r in rows if lab == "640" or s[0] <= 640}
    for size, label, r in rows:
        ratio = r["ate_mm"] / ref[size] if ref.get(size) else float("nan")
        print(f"{size[0]:>5d}×{size[1]:<4d} {r['processing'][0]:>5d}×{r['processing'][1]:<4d}{r['posed_pct']:7.1f} "
              f"{r['ate_mm']:7.2f} {ratio:8.2f} {r['frames'] / r['wall_s']:9.1f} {r['frames'] / r['loop_s']:9.1f} "
              f"{1000 * r['cpu_s'] / r['frames']:9.1f} {r['loop_cpu_ms']:9.1f} {r['main_cpu_ms']:10.1f} {sum(r['decode_ms'].values()):12.1f} "
              f"{r['ms_per_frame'].get('refinement', 0.0):12.1f} {r.get('refine_cpu_ms', 0.0):11.1f} "
              f"{r['load'][0]:4.1f}-{r['load'][1]:<4.1f}")
    print("CPU ms/f: the whole run (all threads and the BA child; fps wall = end to end); loop CPU: the frame loop's "
          "threads (fps loop); refine ms/f: the offline refinement's tracking-thread CPU, part of the whole run only (its global BA is "
          "solved in the BA child, not on this thread); refine all: the pass's CPU in every thread of the process (its re-matching "
          "threads, refinement.threads, and the keyframe images written beside it) and the BA child's solve; "
          "load: the machine's 1-minute load average at the run's start and end (2 cores: above 2, wall fps measure the other load too)")


def _thread_cpu() -> dict[int, tuple[str, float]]:
    """{native thread id: (name, CPU s)} of this process's live threads (Linux /proc; {} elsewhere).

    Python names are used where the thread is a Python one, the kernel's otherwise (FFmpeg's
    decoder threads: ``av:mpeg4:df0``...)."""
    import os
    import threading
    names = {t.native_id: t.name for t in threading.enumerate()}
    tck = os.sysconf("SC_CLK_TCK")
    out = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            st = Path(f"/proc/self/task/{tid}/stat").read_text()
            comm = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
        except OSError:   # the thread ended meanwhile
            continue
        f = st.rsplit(")", 1)[1].split()
        out[int(tid)] = (names.get(int(tid), comm), (int(f[11]) + int(f[12])) / tck)
    return out


def _sched() -> tuple[float, float, float] | None:
    """(wall, on-CPU, run-queue wait) seconds of the calling thread: Linux schedstat, else None."""
    try:
        f = Path("/proc/thread-self/schedstat").read_text().split()
    except OSError:
        return None
    return time.perf_counter(), int(f[0]) / 1e9, int(f[1]) / 1e9


def _pid_cpu(pid: int) -> float:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / __import__("os").sysconf("SC_CLK_TCK")


def worker(video: Path, camera: Path, out: Path, profile: bool, config: dict | None = None) -> dict:
    import re
    import types

    import vbm.slam.system as system
    from vbm.slam import track_video
    # the stage timers count the tracking thread's CPU time, not wall time (the machine is shared)
    system.time = types.SimpleNamespace(perf_counter=time.thread_time)
    # the tracking thread's own CPU per frame, measured on it: the stage timers' "orb" is the ORB
    # thread's time when a keyframe's extraction ran ahead (SlamSystem._orb_ahead), not this thread's
    process, spent = system.SlamSystem.process, [0.0]
    by_kind: dict[str, list[float]] = {}
    sched = [0.0, 0.0, 0.0]   # the tracking thread in process(): wall, on a core, runnable waiting for one (s)
    # the frame loop's CPU per thread: /proc/self/task read at the first frame, every 5th frame
    # (a thread that ends before the loop does, the decode-ahead one, keeps its last reading) and
    # at the loop's end; and the local-BA child's CPU over the same span
    first: dict[int, tuple[str, float]] = {}
    last: dict[int, tuple[str, float]] = {}
    child = {"pid": None, "start": 0.0, "end": 0.0}
    count = [0]

    def timed_process(self, *a, **k):
        if count[0] % 5 == 0:
            snap = _thread_cpu()
            if count[0] == 0:
                first.update(snap)
                if self.ba_worker is not None:
                    child["pid"] = self.ba_worker._proc.pid
                    child["start"] = _pid_cpu(child["pid"])
            last.update(snap)
        count[0] += 1
        t = time.thread_time()
        s0 = _sched()
        rec = None
        try:
            rec = process(self, *a, **k)
            return rec
        finally:
            dt = time.thread_time() - t
            spent[0] += dt
            s1 = _sched()
            if s0 is not None and s1 is not None:
                for i in range(3):
                    sched[i] += s1[i] - s0[i]
            # split by what the frame was: a keyframe (local mapping), a tracked frame, or the rest
            # (initialisation, lost, relocalised)
            kind = ("keyframe" if rec.keyframe else "tracked" if rec.state == "tracked" else "other") \
                if rec is not None else "other"
            by_kind.setdefault(kind, []).append(dt)
    system.SlamSystem.process = timed_process
    finish = system.SlamSystem.finish

    def timed_finish(self, *a, **k):
        last.update(_thread_cpu())
        if child["pid"] is not None:
            child["end"] = _pid_cpu(child["pid"])
        return finish(self, *a, **k)
    system.SlamSystem.finish = timed_finish
    load0 = __import__("os").getloadavg()[0]
    prof = None
    if profile:
        from pyinstrument import Profiler
        prof = Profiler()
        prof.start()
    t0, c0 = time.perf_counter(), time.process_time()
    res = track_video(video, camera, config or {}, out)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)   # the BA worker process, after it exited
    cpu += ch.ru_utime + ch.ru_stime
    if prof is not None:
        prof.stop()
        (out / "profile.txt").write_text(prof.output_text(unicode=False, color=False))
    info = json.loads((out / "run.json").read_text())
    threads: dict[str, float] = {}
    for tid, (name, c) in last.items():
        key = re.sub(r"_\d+$", "", name)   # a pool's workers together
        threads[key] = threads.get(key, 0.0) + 1000 * (c - first.get(tid, (name, 0.0))[1]) / max(1, res.n_frames)
    if child["pid"] is not None:
        threads["local-BA child"] = 1000 * (child["end"] - child["start"]) / max(1, res.n_frames)
    return {"frames": res.n_frames, "load": [round(load0, 1), round(__import__("os").getloadavg()[0], 1)],
            "thread_cpu_ms": {k: round(v, 2) for k, v in sorted(threads.items(), key=lambda kv: -kv[1]) if v >= 0.01}, "wall_s": wall, "cpu_s": cpu, "loop_s": info["loop_time_s"],
            "loop_cpu_ms": 1000 * info["loop_cpu_s"] / max(1, res.n_frames),
            "posed_pct": 100 * res.posed_fraction, "keyframes": res.n_keyframes, "points": res.n_map_points,
            "ms_per_frame": info["timings_ms_per_frame"],
            "main_cpu_ms": 1000 * spent[0] / max(1, res.n_frames),
            "main_by_kind": {k: [len(v), 1000 * sum(v) / len(v)] for k, v in by_kind.items()},
            "main_wall_ms": [1000 * x / max(1, res.n_frames) for x in sched],
            "stage_sum_ms": sum(v for k, v in info["timings_ms_per_frame"].items()    # the loop only
                                if k not in ("decode", "global_ba", "final_merge", "refinement")),
            "decode_ms": info["timings_decode_thread_cpu_ms_per_frame"],
            # the pass's process CPU: its re-matching threads (refinement.threads) and what runs beside it
            "refine_cpu_ms": 1000 * float((info.get("refinement") or {}).get("cpu_s") or 0.0) / max(1, res.n_frames),
            "kf_images_loop_cpu_ms": 1000 * (info.get("timings_keyframe_images_loop_cpu_s") or 0.0) / max(1, res.n_frames),
            "processing": info["processing"]["processing_size"],
            "peak_mb": peak_rss_mb()}


def run(video: Path, camera: Path, out: Path, profile: bool, config: dict | None = None) -> dict:
    p = subprocess.run([sys.executable, __file__, "--worker", str(video), str(camera), str(out),
                        "--worker-config", json.dumps(config or {})]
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
    print(f"  frame loop CPU {r['loop_cpu_ms']:.1f} ms/frame (all threads of the process: tracking, decode-ahead, "
          f"OpenCV's pool, colmap/images' low-priority writer {r.get('kf_images_loop_cpu_ms', 0.0):.1f}; "
          "not the local-BA child)")
    print(f"  tracking thread CPU {r['main_cpu_ms']:.1f} ms/frame in the loop (measured on the thread; its stages "
          f"sum to {r.get('stage_sum_ms', 0.0):.1f} with the ORB thread's extraction); decode-ahead thread CPU "
          + ", ".join(f"{k} {v:.1f}" for k, v in r["decode_ms"].items()) + " ms/frame")
    w = r.get("main_wall_ms")
    if w and w[0] > 0:
        print(f"  tracking thread wall in process() {w[0]:.1f} ms/frame = on a core {w[1]:.1f} + runnable, waiting "
              f"for a core {w[2]:.1f} (other threads, other processes) + asleep {max(0.0, w[0] - w[1] - w[2]):.1f} "
              "(waiting for the keyframe ORB, the local BA, the GIL)")
    if r.get("main_by_kind"):
        print("  tracking thread CPU by frame kind: " + ", ".join(
            f"{k} {n} frames x {ms:.1f} ms" for k, (n, ms) in sorted(r["main_by_kind"].items())))
    if r.get("thread_cpu_ms"):
        print("  frame loop CPU by thread, ms/frame: " + ", ".join(f"{k} {v:.1f}" for k, v in r["thread_cpu_ms"].items())
              + f"; machine load average {r['load'][0]:.1f} at the start, {r['load'][1]:.1f} at the end")
    print("  stage ms/frame (tracking-thread CPU; decode = wall time waiting for a frame): " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["ms_per_frame"].items(), key=lambda kv: -kv[1])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, nargs="*", default=[], help="vbm simulate folders (video.mp4, camera_true.yaml)")
    ap.add_argument("--minutes", type=float, nargs="*", default=[], help="synthetic dive lengths")
    ap.add_argument("--data", type=Path, default=Path("/tmp/vbm_bench"))
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--sweep", type=int, default=0, metavar="FRAMES",
                    help="resolution sweep: a planar survey of FRAMES frames at 640x480, 1280x720, 1920x1080, 3840x2160")
    ap.add_argument("--sizes", nargs="*", default=None, help="sweep sizes as WxH (default: the four above)")
    ap.add_argument("--video", nargs=2, metavar=("VIDEO", "CAMERA"), help="one video and its camera file")
    ap.add_argument("--no-refine", action="store_true", help="every run without the offline refinement pass")
    ap.add_argument("--config", default="{}", help="a JSON dict merged over configs/track.yaml for every run")
    ap.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--worker-config", default="{}", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(Path(a.worker[0]), Path(a.worker[1]), Path(a.worker[2]), a.profile,
                                json.loads(a.worker_config))))
        return
    base = json.loads(a.config)
    if a.no_refine:
        base.setdefault("refinement", {})["enabled"] = False
    if a.video:
        v = Path(a.video[0])
        show(v.name, run(v, Path(a.video[1]), a.data / f"speed_{v.stem}", a.profile, base))
    if a.sweep:
        sizes = [tuple(int(x) for x in s.lower().split("x")) for s in a.sizes] if a.sizes else list(SWEEP_SIZES)
        sweep(a.sweep, a.data, sizes, base)
    if not a.dataset and not a.minutes and not a.sweep and not a.video:
        a.minutes = [1.0]
    for ds in a.dataset:
        show(ds.name, run(ds / "video.mp4", ds / "camera_true.yaml", a.data / f"speed_{ds.resolve().name}",
                          a.profile, base))
    curve = []
    for mnt in a.minutes:
        d = make_long_video(mnt, a.data)
        r = run(d / "video.mp4", d / "camera.yaml", d / "run", a.profile, base)
        show(f"{mnt:g} min synthetic survey", r)
        curve.append((mnt, r))
    if curve:
        print(f"{'minutes':>8s} {'frames':>7s} {'wall s':>8s} {'ms/frame':>9s} {'cpu ms/frame':>12s} {'peak MB':>8s}")
        for mnt, r in curve:
            print(f"{mnt:8g} {r['frames']:7d} {r['wall_s']:8.1f} {1000 * r['wall_s'] / r['frames']:9.2f} "
                  f"{1000 * r['cpu_s'] / r['frames']:12.2f} {r['peak_mb']:8.0f}")


if __name__ == "__main__":
    main()
