"""``vbm markers``: fiducial-marker camera poses (ground truth) for every frame of a video."""
from __future__ import annotations

import time
from pathlib import Path

import click

from cli.common import frame_bar, info

EPILOG = """\b
Examples:
  vbm markers dive.mp4 --camera camera.yaml --layout markers_layout.yaml -o markers.csv
  vbm markers frames/ --camera camera.yaml --layout markers_layout.yaml -o markers.csv --stride 2

\b
markers.csv has one row per frame: frame,timestamp,x,y,z,qx,qy,qz,qw,markers,reproj_rmse_px —
the camera-to-world pose (m, unit quaternion) in the layout's world frame, the number of
markers seen and the reprojection RMS (px). Frames without markers have empty pose fields.
Detection and pose settings: configs/markers.yaml.
"""


@click.command("markers", epilog=EPILOG, short_help="Fiducial-marker camera poses (ground truth) from a video.")
@click.argument("video", type=click.Path(path_type=str))
@click.option("--camera", "-c", "camera", required=True, type=click.Path(path_type=str),
              help="Camera file: vbm camera.yaml (any model, flatport included), OpenCV FileStorage YAML "
                   "or COLMAP cameras.txt, calibrated for this video's resolution.")
@click.option("--layout", "-l", "layout", required=True, type=click.Path(path_type=str),
              help="markers_layout.yaml: dictionaries, marker sizes and world corners, ChArUco boards (m).")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="markers.csv to write (atomically; an interrupted run keeps the frames done).")
@click.option("--start", type=click.FloatRange(min=0.0), default=None, metavar="S",
              help="First video time to process (s).  [default: the start]")
@click.option("--end", type=click.FloatRange(min=0.0), default=None, metavar="S",
              help="Stop before this video time (s).  [default: the end]")
@click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True,
              help="Process every N-th frame.")
@click.option("--fps", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="RATE",
              help="Frames per second of real time for an input without times of its own (image folders without "
                   "EXIF times: default 30); give the value given to vbm track.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=str), default=None,
              help="YAML deep-merged over configs/markers.yaml (detection and pose settings).")
@click.option("--topic", type=str, default=None,
              help="ROS bag input: the image topic (optional when the bag has one image topic).")
def command(video: str, camera: str, layout: str, output: str, start: float | None, end: float | None,
            stride: int, fps: float | None, config_path: str | None, topic: str | None) -> None:
    """Detect the fiducials of LAYOUT in every frame of VIDEO and write the camera pose of each frame.

    One pose per frame from all visible marker corners jointly (ArUco, AprilTag and ChArUco,
    OpenCV dictionaries): PnP, then Levenberg–Marquardt on the pixel reprojection error
    through the camera model itself, so refractive (flatport) housings are exact. A lone
    marker's planar-ambiguity flip is rejected by reprojection error and by the previous pose.
    VIDEO may be a video file, an image folder, a glob or a ROS 1 / ROS 2 bag (--topic).
    """
    from vbm.config import load_user_config
    from vbm.markers import estimate_marker_poses

    from vbm.io.paths import check_output_file

    check_output_file(output, {"VIDEO": video, "--camera": camera, "--layout": layout, "--config": config_path})
    overrides = load_user_config("markers", config_path) or None
    from vbm.io.atomic import check_writable
    check_writable(Path(output).parent)
    t0 = time.perf_counter()
    info(f"vbm markers: {video}")
    try:
        with frame_bar("vbm markers") as bar:
            def progress(done: int, posed: int, index: int) -> None:
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"{posed} with a pose")

            df = estimate_marker_poses(video, camera, layout, start=start, end=end, stride=stride,
                                       config=overrides, progress=progress, out_path=output, topic=topic,
                                       fps=fps)
    except KeyboardInterrupt:
        info(f"vbm markers: interrupted; the frames done so far are in {output}")
        raise
    n = len(df)
    posed = int(df["x"].notna().sum())
    dt = time.perf_counter() - t0
    click.echo(f"{posed} of {n} frames got a pose ({n - posed} without: "
               f"{int((df['markers'].fillna(0) == 0).sum())} saw no marker"
               + (f", {df.attrs['rejected']} over the reprojection limit" if df.attrs.get("rejected") else "")
               + f") in {dt:.1f} s ({n / max(dt, 1e-9):.1f} frames/s)")
    if df.attrs.get("ambiguous"):
        click.echo(f"{df.attrs['ambiguous']} poses from a lone marker kept the lower-error planar solution "
                   "without confirmation (no recent pose to compare)")
    if df.attrs.get("failed"):
        click.echo(f"{len(df.attrs['failed'])} frames could not be decoded and were skipped")
    ok = df[df["x"].notna()]
    if 0 < len(ok) <= 5:
        import numpy as np

        from vbm.geometry.quaternion import quat_to_matrix
        for _, r in ok.iterrows():
            R = quat_to_matrix(np.array([r.qx, r.qy, r.qz, r.qw]))
            origin_cam = -R.T @ np.array([r.x, r.y, r.z])  # the layout's world origin in the camera frame
            click.echo(f"frame {int(r.frame)} t={r.timestamp:.3f} s: camera at x={r.x:.4f} y={r.y:.4f} z={r.z:.4f} m, "
                       f"q=({r.qx:.5f}, {r.qy:.5f}, {r.qz:.5f}, {r.qw:.5f}) (camera-to-world); world origin at "
                       f"({origin_cam[0]:.4f}, {origin_cam[1]:.4f}, {origin_cam[2]:.4f}) m in the camera frame, "
                       f"{np.linalg.norm(origin_cam):.3f} m away; {int(r.markers)} markers, "
                       f"reprojection RMS {r.reproj_rmse_px:.3f} px")
    elif len(ok):
        click.echo(f"reprojection RMS: median {ok.reproj_rmse_px.median():.3f} px, max {ok.reproj_rmse_px.max():.3f} px")
    click.echo(f"wrote {output}")
    if posed == 0:
        from vbm.errors import DataError
        why = ("no frames in the selected range" if n == 0 else
               "no marker of the layout was seen in any frame" if int((df['markers'].fillna(0) == 0).sum()) == n
               else "no frame's markers gave a pose within the reprojection limit")
        raise DataError(f"no ground truth: {why} (check --layout's dictionary and marker size, and --camera)",
                        path=video)
