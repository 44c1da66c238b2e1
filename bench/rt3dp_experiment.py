"""The experiment of seed 000 §4 (RT-3DP, Table 1) replayed on vbm's data.

Background A: the rig moves 250 mm +x, 150 mm +y, 250 mm −x, 150 mm −y; background B: it turns
−20° then +40° about z. Each is tracked 10 times with different GA seeds; per run we take the
mean |error| and the standard deviation of the error of x, y, z (mm) and ε3 (°) of the rig centre
Σ_H against the truth, both in Σ_W = Σ_H of the first frame (the paper's frames), and print the
averages over the runs beside the paper's Table 1, and the time per frame. The monocular feature
tracker (vbm.slam.track_video, left video, Sim(3)-aligned by vbm.evaluate) runs on the same data
for comparison when it is available.

Data: ``vbm simulate``'s ``seafloor`` scenario when it is there (--source sim), else the exact
plane renderings of vbm.stereo.synthetic with the same rig (--source synthetic). Timings on the
shared 2-core machine are pessimistic.

    .venv/bin/python bench/rt3dp_experiment.py [--runs 10] [--source auto|sim|synthetic] [--work DIR]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vbm.config import load_config, merge  # noqa: E402
from vbm.io.camera_file import load_rig  # noqa: E402
from vbm.io.trajectory import read_trajectory  # noqa: E402
from vbm.stereo import track_stereo  # noqa: E402
from vbm.stereo.rig_frame import hand_frame  # noqa: E402

PAPER = {  # Table 1 of seed 000: mean error, mean std of error; x y z mm, ε3 deg
    "A": {"mean": (15.5, 10.6, 20.7, 2.9), "std": (11.5, 5.7, 9.7, 1.7)},
    "B": {"mean": (8.8, 6.4, 11.1, 2.0), "std": (3.5, 2.9, 9.8, 1.7)},
}


def get_dataset(background: str, source: str, work: Path, seed: int) -> tuple[Path, str]:
    """The dataset folder for one background, generated once and cached under ``work``."""
    folder = work / f"seafloor_{background}"
    if (folder / "right.mp4").is_file() and (folder / "ground_truth.csv").is_file() \
            and (folder / ".source").is_file():
        return folder, (folder / ".source").read_text().strip()
    if source in ("auto", "sim"):
        try:
            from vbm.simulate import generate_dataset
            generate_dataset(_sim_scenario(background), folder, seed=seed)
            (folder / ".source").write_text("sim\n")
            return folder, "sim"
        except (ImportError, AttributeError, FileNotFoundError) as err:
            if source == "sim":
                raise
            print(f"# vbm simulate's seafloor scenario is not available ({type(err).__name__}: {err}); "
                  "using vbm.stereo.synthetic renderings of the same rig and paths", file=sys.stderr)
        except Exception as err:  # noqa: BLE001 - a user-facing scenario error also means fall back
            if source == "sim":
                raise
            print(f"# seafloor scenario failed ({type(err).__name__}: {err}); using synthetic renderings",
                  file=sys.stderr)
    from vbm.stereo.synthetic import make_paper_dataset
    make_paper_dataset(folder, background, seed=seed + (0 if background == "A" else 1))
    (folder / ".source").write_text("synthetic\n")
    return folder, "synthetic"


def _sim_scenario(background: str):
    """The seafloor scenario with background A or B (a dict override of configs/simulate/seafloor.yaml)."""
    from vbm.config import load_yaml
    for cand in (ROOT / "configs" / "simulate" / f"seafloor_{background.lower()}.yaml",):
        if cand.is_file():
            return cand
    base = ROOT / "configs" / "simulate" / "seafloor.yaml"
    if base.is_file():
        d = load_yaml(base)
        d["background"] = background
        return d
    return "seafloor"


def true_rig_poses(gt_path: Path, T_LH: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps, ᴴ⁰T_Hn [N,4,4]) of the rig centre from the left camera's ground truth."""
    gt = read_trajectory(gt_path)
    T_wh = gt.poses() @ T_LH
    return gt.timestamps, np.linalg.inv(T_wh[0]) @ T_wh


def phi_of(T: np.ndarray) -> np.ndarray:
    """(x, y, z, ε3) [N,4] of poses [N,4,4] (ε3 = yaw about z)."""
    return np.column_stack([T[:, :3, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])])


def run_background(background: str, folder: Path, runs: int, cfg: dict, work: Path) -> dict:
    rig = load_rig(folder / "rig_true.yaml")
    T_LH = hand_frame(rig)
    gt_t, gt_T = true_rig_poses(folder / "ground_truth.csv", T_LH)
    truth = phi_of(gt_T)
    means, stds, ms, lost, stage = [], [], [], [], []
    for r in range(runs):
        c = merge(cfg, {"ga": {"seed": r}})
        res = track_stereo(folder / "video.mp4", folder / "right.mp4", rig, c, work / f"run_{background}_{r}")
        idx = np.searchsorted(gt_t, res.timestamps - 1e-6)
        idx = np.clip(idx, 0, len(gt_t) - 1)
        err = res.phi_world - truth[idx]
        err[:, 3] = (err[:, 3] + np.pi) % (2 * np.pi) - np.pi
        err = err[np.all(np.isfinite(err), axis=1)]
        scale = np.array([1e3, 1e3, 1e3, np.degrees(1.0)])
        means.append(np.mean(np.abs(err), axis=0) * scale)
        stds.append(np.std(err, axis=0) * scale)
        ms.append((res.ms_per_frame, res.steady_ms_per_frame, res.cpu_ms_per_frame,
                   1e3 * res.timings["first_frame"]))
        lost.append(sum(s != "tracked" for s in res.state))
        stage.append({k: 1e3 * res.timings[k] / len(res.frames) for k in ("prepare", "ga", "model")})
        print(f"#   {background} run {r}: mean |err| x {means[-1][0]:.2f} y {means[-1][1]:.2f} "
              f"z {means[-1][2]:.2f} mm, ε3 {means[-1][3]:.3f}°; {res.ms_per_frame:.1f} ms/frame "
              f"({res.steady_ms_per_frame:.1f} after the first, CPU {res.cpu_ms_per_frame:.1f}); "
              f"{len(res.model_frames)} models; lost {lost[-1]}", file=sys.stderr)
    plot_run(background, work / f"run_{background}_0", gt_t, truth, work / f"rt3dp_{background}.png")
    st = {k: float(np.mean([s.get(k, 0.0) for s in stage])) for k in stage[0]}
    ms = np.array(ms)
    return {"mean": np.mean(means, axis=0), "std": np.mean(stds, axis=0), "ms": float(np.mean(ms[:, 0])),
            "ms_max": float(np.max(ms[:, 0])), "steady": float(np.mean(ms[:, 1])),
            "steady_max": float(np.max(ms[:, 1])), "cpu": float(np.mean(ms[:, 2])),
            "first": float(np.mean(ms[:, 3])), "lost": int(sum(lost)), "frames": len(truth), "stages": st,
            "run_mean_max": np.max(means, axis=0)}


def plot_run(background: str, run_dir: Path, gt_t: np.ndarray, truth: np.ndarray, out: Path) -> None:
    """The paper's Fig. 10/11 for one run: x, y, z (mm) and ε3 (°) of Σ_H, estimate against truth."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    est = pd.read_csv(run_dir / "rig_trajectory.csv")
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    scale = (1e3, 1e3, 1e3, np.degrees(1.0))
    for k, (ax, name, unit) in enumerate(zip(axes, ("x", "y", "z", "ε3"), ("mm", "mm", "mm", "°"))):
        ax.plot(gt_t, truth[:, k] * scale[k], "r-", lw=1.5, label="true")
        ax.plot(est["timestamp"], est[["x", "y", "z", "e3"][k]] * scale[k], "k-", lw=0.8, label="RT-3DP")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[0].set_title(f"background {background}: rig centre Σ_H in Σ_W (GA seed 0)")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


def run_monocular(folder: Path, work: Path) -> str:
    """The feature tracker on the left video, evaluated by vbm.evaluate (Sim(3)); a one-line summary."""
    try:
        from vbm.io.camera_file import load_rig as _lr
        from vbm.slam import track_video
        from vbm.evaluate import evaluate
    except ImportError as err:
        return f"not available ({err})"
    try:
        cam = _lr(folder / "rig_true.yaml").left
        out = work / f"mono_{folder.name}"
        t0 = time.perf_counter()
        res = track_video(folder / "video.mp4", cam, None, out)
        dt = time.perf_counter() - t0
        ev = evaluate(out, folder / "ground_truth.csv", None, plots=False)
        s = ev.summary()
        n = getattr(res, "n_frames", None) or 1
        mae = 1e3 * np.mean(np.abs(ev.ape.signed), axis=0)
        return (f"{getattr(res, 'n_posed', '?')}/{n} frames posed; after Sim(3) alignment mean |err| "
                f"x {mae[0]:.1f} y {mae[1]:.1f} z {mae[2]:.1f} mm, APE rmse {1e3 * s['radius']['rmse']:.1f} mm, "
                f"rotation rmse {s['rotation_deg']['rmse']:.2f}°, scale error {ev.scale_error_pct:+.2f} %; "
                f"{1e3 * dt / n:.1f} ms/frame")
    except Exception as err:  # noqa: BLE001 - the comparison must not hide the stereo results
        return f"failed ({type(err).__name__}: {str(err)[:160]})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--source", choices=("auto", "sim", "synthetic"), default="auto")
    ap.add_argument("--work", type=Path, default=Path("/tmp/vbm_rt3dp_bench"))
    ap.add_argument("--seed", type=int, default=0, help="dataset seed")
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--no-mono", action="store_true", help="skip the monocular comparison")
    a = ap.parse_args()
    cfg = load_config("rt3dp")
    if a.config:
        from vbm.config import load_yaml
        cfg = merge(cfg, load_yaml(a.config))
    a.work.mkdir(parents=True, exist_ok=True)
    results, sources, mono = {}, {}, {}
    for bg in ("A", "B"):
        folder, sources[bg] = get_dataset(bg, a.source, a.work, a.seed)
        results[bg] = run_background(bg, folder, a.runs, cfg, a.work)
        if not a.no_mono:
            mono[bg] = run_monocular(folder, a.work)
    print(f"RT-3DP, seed 000 §4 replayed: {a.runs} runs per background (GA seeds 0..{a.runs - 1}); "
          f"data: A {sources['A']}, B {sources['B']}")
    print(f"{'':22s}{'mean error':^34s} | {'mean std of error':^34s}")
    print(f"{'':22s}{'(A) vbm':>9s}{'(A) paper':>10s}{'(B) vbm':>8s}{'(B) paper':>10s} |"
          f"{'(A) vbm':>9s}{'(A) paper':>10s}{'(B) vbm':>8s}{'(B) paper':>10s}")
    for i, name in enumerate(("x-axis [mm]", "y-axis [mm]", "z-axis [mm]", "ε3 [°]")):
        ra, rb = results["A"], results["B"]
        print(f"{name:22s}{ra['mean'][i]:9.2f}{PAPER['A']['mean'][i]:10.1f}{rb['mean'][i]:8.2f}"
              f"{PAPER['B']['mean'][i]:10.1f} |{ra['std'][i]:9.2f}{PAPER['A']['std'][i]:10.1f}"
              f"{rb['std'][i]:8.2f}{PAPER['B']['std'][i]:10.1f}")
    ok = all(np.all(results[b]["mean"] <= np.array(PAPER[b]["mean"])) for b in "AB")
    print(f"errors no larger than the paper's Table 1: {'yes' if ok else 'NO'}")
    for bg in "AB":
        r = results[bg]
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items())
        print(f"time per frame ({bg}, {r['frames']} frames, decode of both videos included): "
              f"{r['ms']:.1f} ms wall ({1e3 / r['ms']:.0f} frames/s), {r['steady']:.1f} ms after the first frame "
              f"(worst run {r['steady_max']:.1f}), CPU {r['cpu']:.1f} ms; first frame {r['first']:.0f} ms "
              f"(kernel load + depth sweep); stages ms/frame: {stages}; lost frames {r['lost']}")
    for bg, line in mono.items():
        print(f"monocular feature tracker ({bg}, left video): {line}")
    print(f"plots (the paper's Fig. 10/11): {a.work / 'rt3dp_A.png'}, {a.work / 'rt3dp_B.png'}")
    print("timings: 2-core machine shared with other jobs, so pessimistic")
    return 0


if __name__ == "__main__":
    sys.exit(main())
