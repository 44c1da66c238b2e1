"""CPU and size of the keyframe images of the COLMAP export (colmap/images/, ``vbm.io.colmap_images``).

Each keyframe is undistorted to colmap/cameras.txt's PINHOLE camera (a remap, skipped when the
lens has no distortion) and written as PNG, by a low-priority thread while tracking and the rest
beside the offline refinement: its CPU is part of every run that exports images. This takes every
``--every``-th of the first ``--frames`` frames of each video and prints the thread CPU per image
(remap and PNG apart) and the file size.

    .venv/bin/python bench/colmap_images_speed.py                  # the real clips and the rendered surveys
    .venv/bin/python bench/colmap_images_speed.py --video V.mp4 CAMERA.yaml

The surveys are those of ``bench/track_speed.py --sweep`` (bench/out/sweep, rendered there first).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

CLIPS = REPO.parent / "shared" / "data" / "real_underwater_clips"
SWEEP = REPO / "bench" / "out" / "sweep"
DEFAULT_CASES = [(CLIPS / "sparus_snippet.mp4", CLIPS / "sparus_camera.yaml"),
                 (CLIPS / "aqualoc_snippet.mp4", CLIPS / "aqualoc_camera.yaml"),
                 (REPO / "sample_data" / "video.mp4", REPO / "sample_data" / "camera_true.yaml")] + [
    (SWEEP / f"planar_survey_{s}_300" / "video.mp4", SWEEP / f"planar_survey_{s}_300" / "camera_true.yaml")
    for s in ("1920x1080", "3840x2160")]


def measure(video: Path, camera: Path, frames: int, every: int) -> str:
    import cv2
    import numpy as np

    from vbm.io import colmap_images as ci
    from vbm.io.camera_file import load_camera
    from vbm.slam.frontend import central_model

    cv2.setNumThreads(1)   # as in a run (opencv_threads: 1)
    cam = load_camera(camera)
    if not cam.is_central:   # a flat port: the export's camera is its central model (vbm track's default fit)
        cam = central_model(cam, 2.0).central
    cap = cv2.VideoCapture(str(video))
    imgs = []
    for i in range(frames):
        ok, img = cap.read()
        if not ok:
            break
        if i % every == every - 1:
            imgs.append(img)
    cap.release()
    if not imgs:
        return f"{video}: no frame read"
    h, w = imgs[0].shape[:2]
    if cam.image_size != (w, h):
        cam, _ = cam.fitted_to(w, h, 0.01)
    ci._forget_map()
    ci._undistortion_map(cam)          # the kernels compiled / loaded, as at a run's set-up
    ci._forget_map()
    t0 = time.thread_time()
    src = ci._undistortion_map(cam)
    t_map = time.thread_time() - t0
    remap = png = 0.0
    size = 0
    with tempfile.TemporaryDirectory() as d:
        for k, img in enumerate(imgs):
            t0 = time.thread_time()
            und = img if src is None else cv2.remap(img, src, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            t1 = time.thread_time()
            ci._write_undistorted(Path(d), k, und, None)   # the same file as with the map: PNG only here
            t2 = time.thread_time()
            remap += t1 - t0
            png += t2 - t1
            size += (Path(d) / ci.image_name(k)).stat().st_size
    ci._forget_map()
    n = len(imgs)
    return (f"{video.name} {w}x{h}: {1000 * (remap + png) / n:.1f} ms CPU per image (remap {1000 * remap / n:.1f}, "
            f"PNG {1000 * png / n:.1f}), {size / n / 1e6:.2f} MB each, {n} images; map "
            f"{'identity (no remap)' if src is None else f'{1000 * t_map:.0f} ms once per run'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", nargs=2, action="append", metavar=("VIDEO", "CAMERA"), help="a video and its camera file")
    ap.add_argument("--frames", type=int, default=60, help="frames read from each video's start")
    ap.add_argument("--every", type=int, default=6, help="every n-th of them is a keyframe image")
    a = ap.parse_args()
    cases = [(Path(v), Path(c)) for v, c in a.video] if a.video else DEFAULT_CASES
    for video, camera in cases:
        if not video.is_file() or not camera.is_file():
            print(f"{video}: missing (skipped)")
            continue
        print(measure(video, camera, a.frames, a.every))


if __name__ == "__main__":
    main()
