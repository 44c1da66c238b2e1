"""Speed of `vbm calibrate` on high-resolution boards: images/s of the board search and of the
whole calibration (model fixed to opencv, so the figures do not include --model auto's
cross-validation), on both real sets in ../shared/data and on a rendered 1440×1080 set of an
8×6 board taped to a dark plate through a strongly distorting lens (k1 = -0.38).

Targets (2 cores): 74 images of 1440×1080 in under 60 s, 20 images of 2704×1520 in under 20 s.
Prints wall time and CPU time (this process + its worker processes): on a shared machine the
wall time is pessimistic.

    .venv/bin/python bench/calibration_speed.py [--rendered N] [--workers 2]
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vbm.calibrate import calibrate, make_board  # noqa: E402
from vbm.calibrate.frames import detect_inputs  # noqa: E402
from vbm.config import load_config, merge  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def render_taped(out: Path, n: int, seed: int = 5) -> tuple[list[str], dict]:
    """n views 1440×1080 of the taped 8×6 board (vbm.calibrate.synthetic), the true camera."""
    from vbm.calibrate.synthetic import random_board_poses, render_canvas, taped_board_canvas
    from vbm.camera import camera_from_dict
    true = {"model": "opencv", "width": 1440, "height": 1080, "fx": 1150.0, "fy": 1150.0, "cx": 722.0,
            "cy": 537.0, "k1": -0.38, "k2": 0.14, "p1": 0.0, "p2": 0.0, "k3": -0.02}
    cam = camera_from_dict(true)
    board = make_board("8x6", "30mm")
    canvas, origin = taped_board_canvas(board, px_per_square=60)
    rng = np.random.default_rng(seed)
    paths = []
    for i, (rv, t) in enumerate(random_board_poses(cam, board, n, (0.4, 1.0), 45, rng, margin_px=60)):
        p = out / f"taped{i:03d}.jpg"
        cv2.imwrite(str(p), render_canvas(cam, canvas, origin, 60 / 0.03, rv, t, supersample=1, blur_px=1.0,
                                          noise=2.5, rng=rng), [cv2.IMWRITE_JPEG_QUALITY, 92])
        paths.append(str(p))
    return paths, true


def run(name: str, inputs: list[str], board, workers: int, truth: dict | None = None) -> None:
    cfg = {"detection": {"workers": workers}}
    t0, c0 = time.perf_counter(), _cpu()
    det = detect_inputs(inputs, board, merge(load_config("calibrate"), cfg))
    t1, c1 = time.perf_counter(), _cpu()
    res = calibrate(inputs, board, "opencv", config=cfg)
    t2, c2 = time.perf_counter(), _cpu()
    n = det.searched
    print(f"{name}: {n} images {det.image_size[0]}x{det.image_size[1]}, boards {len(det.views)} "
          f"({sum(len(v.ids) < board.n_corners for v in det.views)} partial), detectors {det.detectors}")
    print(f"  search: {t1 - t0:.1f} s wall ({n / (t1 - t0):.2f} images/s), {c1 - c0:.1f} s CPU "
          f"({(c1 - c0) / n:.2f} s CPU/image)")
    print(f"  calibrate (search + opencv fit): {t2 - t1:.1f} s wall ({n / (t2 - t1):.2f} images/s), "
          f"{c2 - c1:.1f} s CPU; RMS {res.rms:.4f} px, {len(res.fit.view_names)} views, fx {res.fit.camera['fx']:.2f}")
    if truth:
        print(f"  fx error {100 * (res.fit.camera['fx'] / truth['fx'] - 1):+.3f} %, fy error "
              f"{100 * (res.fit.camera['fy'] / truth['fy'] - 1):+.3f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rendered", type=int, default=74, help="rendered 1440x1080 views (0: skip)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    gp = DATA / "gopro_chessboard_air"
    if gp.is_dir():
        run("gopro_chessboard_air", [str(gp)], make_board("9x6", "9.35mm"), a.workers)
    oc = DATA / "opencv_stereo_chessboard"
    if oc.is_dir():
        run("opencv_stereo_chessboard (left)", [str(oc / "left*.jpg")], make_board("9x6", "25mm"), a.workers)
    if a.rendered:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            paths, true = render_taped(Path(tmp), a.rendered)
            print(f"(rendered {len(paths)} taped-board views 1440x1080 in {time.perf_counter() - t0:.0f} s)")
            run("rendered taped board 1440x1080", paths, make_board("8x6", "30mm"), a.workers, true)


if __name__ == "__main__":
    main()
