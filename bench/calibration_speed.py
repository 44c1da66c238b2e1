"""Speed (and, on rendered sets, accuracy) of `vbm calibrate` on high-resolution boards.

Cases: the two real sets in ../shared/data (opencv_stereo_chessboard's left images, 640×480;
gopro_chessboard_air, 2704×1520), `vbm simulate dome_board` with 74 views at 1440×1080 (an 8×6
board taped to a dark plate, hands, boards running out of the image, k1 = -0.38, haze and blur)
and, with --variant, a case nobody tuned on (1280×960, wider lens, k1 = -0.25, tangential terms,
30 views). Rendered sets are made once with `vbm simulate` into a cache folder (--cache, default
/tmp/vbm_bench_cache) and reused.

For each case it prints the images/s and the wall and CPU seconds of the board search and of the
fit (CPU: this process + its worker processes; on a shared machine the wall time is pessimistic),
the views used, RMS and fx; on rendered sets also the intrinsics' errors against the truth and the
share of the views showing at least half of the board that were used (issue 13's "must show":
≥ 95 %, intrinsics within 0.3 %). Targets (2 cores): 74 images of 1440×1080 in under 60 s, 20
images of 2704×1520 in under 20 s.

    .venv/bin/python bench/calibration_speed.py [--cases gopro,opencv,dome] [--variant]
        [--model opencv] [--workers 2] [--cache DIR]
"""
from __future__ import annotations

import argparse
import csv
import resource
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"

# A scenario nobody tuned the detector or the verification on: another resolution, a wider lens
# with weaker barrel distortion and tangential terms, less blur, closer boards.
VARIANT = """extends: dome_board
camera:
  lens: {width: 1280, height: 960, hfov_deg: 75, k1: -0.25, k2: 0.07, k3: 0.0, p1: 0.0005, p2: -0.0003}
sensor: {blur_sigma_px: 0.9}
calib:
  water: {count: 30, distance_m: [0.3, 0.9]}
"""


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def say(text: str) -> None:
    print(text, flush=True)


def rendered(cache: Path, name: str, scenario: str, count: int, seed: int) -> Path:
    """calib/ of a `vbm simulate` dataset in ``cache`` (rendered when missing; the scenario text is
    written beside it). Only the first video frame is rendered: the bench uses calib/water."""
    out = cache / f"{name}_{count}_seed{seed}"
    if (out / "dataset.json").is_file() and (out / "calib" / "water_visible.csv").is_file():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    scen = cache / f"{name}_{count}.yaml"
    scen.write_text(scenario)
    vbm = Path(sys.executable).parent / "vbm"
    say(f"(rendering {name}: {count} views with vbm simulate into {out}; once, then cached)")
    t0, c0 = time.perf_counter(), _cpu()
    subprocess.run([str(vbm), "-q", "simulate", str(scen), "-o", str(out), "--seed", str(seed), "--frames", "1"],
                   check=True, stdout=subprocess.DEVNULL)
    say(f"(rendered in {time.perf_counter() - t0:.0f} s wall, {_cpu() - c0:.0f} s CPU)")
    return out


def run(name: str, inputs: list[str], board, model: str, workers: int, dataset: Path | None = None) -> None:
    from vbm.calibrate import calibrate
    marks: dict[str, tuple[float, float]] = {"start": (time.perf_counter(), _cpu())}

    def progress(msg: str) -> None:
        if "fitting" in msg or "choosing" in msg:
            marks.setdefault("fit", (time.perf_counter(), _cpu()))

    res = calibrate(inputs, board, model, config={"detection": {"workers": workers}}, progress=progress)
    t2, c2 = time.perf_counter(), _cpu()
    t0, c0 = marks["start"]
    t1, c1 = marks.get("fit", (t2, c2))
    det = res.detections
    n = det.searched
    used = set(res.fit.view_names)
    say(f"{name}: {n} images {det.image_size[0]}x{det.image_size[1]}, --model {model} -> {res.model}; "
        f"{len(used)} views used ({sum(len(v.ids) < board.n_corners for v in res.views)} partial), "
        f"no board {len(det.not_found)}, failed verification {len(det.failed_verification)}, "
        f"dropped by the robust fit {len(det.rejected)}, detectors {det.detectors}")
    say(f"  search: {t1 - t0:.1f} s wall ({n / max(t1 - t0, 1e-9):.2f} images/s), {c1 - c0:.1f} s CPU "
        f"({(c1 - c0) / n:.2f} s CPU/image)")
    say(f"  fit:    {t2 - t1:.1f} s wall, {c2 - c1:.1f} s CPU")
    say(f"  total:  {t2 - t0:.1f} s wall ({n / (t2 - t0):.2f} images/s), {c2 - c0:.1f} s CPU; "
        f"RMS {res.rms:.4f} px, fx {res.fit.camera['fx']:.2f}")
    if dataset is not None:
        import yaml
        true = yaml.safe_load((dataset / "camera_true.yaml").read_text())
        cam = res.fit.camera
        errs = ", ".join(f"{k} {100 * (cam[k] / true[k] - 1):+.3f} %" for k in ("fx", "fy"))
        errs += ", " + ", ".join(f"{k} {cam[k] - true[k]:+.2f} px" for k in ("cx", "cy"))
        if res.model == true.get("model"):
            errs += ", " + ", ".join(f"{k} {cam[k] - true[k]:+.4f}" for k in ("k1", "k2", "k3") if k in cam)
        say(f"  vs truth: {errs}")
        with open(dataset / "calib" / "water_visible.csv") as f:
            rows = list(csv.DictReader(f))
        half = [r["image"] for r in rows if int(r["visible_corners"]) >= 0.5 * int(r["corners"])]
        names = {Path(v).name for v in used}
        got = [h for h in half if h in names]
        missed = sorted(set(half) - set(got))
        say(f"  views showing >= half the board: {len(half)}, used {len(got)} ({100 * len(got) / max(len(half), 1):.1f} %)"
            + (f"; missed: {', '.join(missed)}" if missed else "")
            + f"; views showing less that were used: {len(names - set(half))}")
        # corners: those the renderer says are visible (inside the image, not under the hand) against
        # those used, in the views showing at least half the board
        vis = {r["image"]: int(r["visible_corners"]) for r in rows}
        n_used = {Path(v.name).name: len(v.ids) for v in res.views if v.name in used}
        say(f"  corners in those views: {sum(vis[h] for h in half)} visible, "
            f"{sum(n_used.get(h, 0) for h in half)} used "
            f"({100 * sum(n_used.get(h, 0) for h in half) / max(sum(vis[h] for h in half), 1):.1f} %); "
            f"partial views (visible < all): {sum(1 for h in half if vis[h] < board.n_corners)}, used "
            f"{sum(1 for h in half if vis[h] < board.n_corners and h in n_used)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="opencv,gopro,dome", help="comma-separated: opencv, gopro, dome")
    ap.add_argument("--variant", action="store_true", help="also the untuned 1280x960 rendered case")
    ap.add_argument("--rendered", type=int, default=74, help="views of the dome_board case")
    ap.add_argument("--model", default="opencv", help="--model of vbm calibrate (auto adds cross-validation)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/vbm_bench_cache"))
    a = ap.parse_args()
    from vbm.calibrate import make_board
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    todo = []
    if "opencv" in cases and (DATA / "opencv_stereo_chessboard").is_dir():
        todo.append(("opencv_stereo_chessboard (left)", lambda: ([str(DATA / "opencv_stereo_chessboard" / "left*.jpg")],
                                                                 make_board("9x6", "25mm"), None)))
    if "gopro" in cases and (DATA / "gopro_chessboard_air").is_dir():
        todo.append(("gopro_chessboard_air", lambda: ([str(DATA / "gopro_chessboard_air")],
                                                      make_board("9x6", "9.35mm"), None)))
    if "dome" in cases and a.rendered:
        def dome():
            ds = rendered(a.cache, "dome_board", "extends: dome_board\ncalib:\n  water:\n"
                          f"    count: {a.rendered}\n", a.rendered, 3)
            return [str(ds / "calib" / "water")], make_board("8x6", "30mm"), ds
        todo.append((f"vbm simulate dome_board ({a.rendered} views)", dome))
    if a.variant:
        def variant():
            ds = rendered(a.cache, "dome_variant", VARIANT, 30, 11)
            return [str(ds / "calib" / "water")], make_board("8x6", "30mm"), ds
        todo.append(("untuned variant of dome_board (1280x960, k1 -0.25, 30 views)", variant))
    for name, make in todo:
        try:
            inputs, board, ds = make()
            run(name, inputs, board, a.model, a.workers, ds)
        except Exception as err:  # one failing case must not hide the others' figures
            say(f"{name}: FAILED: {type(err).__name__}: {err}")
            traceback.print_exc(limit=3)


if __name__ == "__main__":
    main()
