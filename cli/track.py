"""``vbm track``: camera path, 3D map and COLMAP export from a dive video."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from cli.common import frame_bar, info, is_verbose, say_where_the_partial_run_is, warn


EPILOG = """\b
Examples:
  vbm track dive.mp4 --camera camera.yaml -o run/
  vbm track GX010123.MP4 GX020123.MP4 --camera gopro.yaml -o run/      (chapters of one dive)
  vbm track 'GX0*0123.MP4' --camera gopro.yaml -o run/                   (the same, as a glob)
  vbm track dive.bag --topic /camera/image_raw/compressed --camera camera.yaml -o run/
  vbm track dive4k.mp4 --camera camera.yaml --process-width 1280 -o run/
"""


def _process_width(value: str | None) -> str | int | None:
    if value is None or value in ("auto", "native"):
        return value
    if value.isdigit() and int(value) >= 64:
        return int(value)
    raise click.BadParameter(f"expected 'auto', 'native' or a width in pixels >= 64, got {value!r}")


@click.command("track", epilog=EPILOG)
@click.argument("video", type=str, nargs=-1, required=True)
@click.option("--camera", "camera_path", type=click.Path(dir_okay=False), help="camera.yaml (vbm, OpenCV or COLMAP).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Tracker settings over configs/track.yaml (or configs/rt3dp.yaml for --method rt3dp).")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Run folder to write.")
@click.option("--start", type=float, default=None, help="Start at this time in the video (s).")
@click.option("--end", type=float, default=None, help="Stop before this time in the video (s).")
@click.option("--stride", type=int, default=1, show_default=True, help="Use every K-th frame.")
@click.option("--fps", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="RATE",
              help="Frames per second of real time for an input without times of its own: an image folder or "
                   "glob whose images carry no EXIF times (default 30), a video stream without a frame rate. "
                   "Keyframe and relocalisation timing follow it: give it for stills.")
@click.option("--mask", type=click.Path(dir_okay=False), default=None,
              help="Static-overlay mask image: white = use, black = ignore (burnt-in timestamps).")
@click.option("--working-distance", type=click.FloatRange(min=0.01), default=None, metavar="METRES",
              help="Flat-port cameras: typical camera-to-scene distance, where the central approximation "
                   "used for tracking is fitted (default: camera.flatport_working_distance_m of the config, 2 m).")
@click.option("--depth-range", type=str, default=None, metavar="MIN:MAX",
              help="Flat-port cameras: camera-to-scene distances the dive spans (m), over which the central "
                   "model is fitted (default: 0.5x-2x the working distance).")
@click.option("--refraction", type=click.Choice(["auto", "depth-range", "one-plane", "exact", "approx-exact"]),
              default=None,
              help="Flat-port cameras: depth-range (default) = the central model over the depth range; exact = "
                   "plus exact-refraction corrections (needs --altitude or --scale-markers; experimental); auto = exact when the scale "
                   "is metric; one-plane = fitted at the working distance only; approx-exact = depth-range while "
                   "tracking, then the map scaled to --working-distance (approximate, not metric) and refined "
                   "on exact refraction (experimental).")
@click.option("--scale-markers", "scale_markers", type=click.Path(exists=True, dir_okay=False, path_type=str),
              default=None, metavar="LAYOUT",
              help="markers_layout.yaml: fiducials of known size seen in both initialisation views make the map "
                   "metric (only their sizes are used, never their poses; vbm evaluate stays independent).")
@click.option("--altitude", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="METRES",
              help="Known camera-to-seabed distance at initialisation (the first keyframe's median scene "
                   "depth, e.g. from an altimeter): the outputs are in metres (and --refraction exact "
                   "becomes possible).")
@click.option("--refine/--no-refine", default=True, show_default=True,
              help="After the last frame, re-match every frame against the final map, bundle-adjust with "
                   "those observations and refine every pose (offline; recorded input only).")
@click.option("--method", type=click.Choice(["features", "rt3dp"]), default="features", show_default=True,
              help="features: monocular ORB SLAM; rt3dp: stereo RT-3DP (needs --right and --rig).")
@click.option("--right", type=str, default=None, help="Right video for --method rt3dp.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False), default=None, help="rig.yaml for --method rt3dp.")
@click.option("--topic", type=str, default=None,
              help="ROS bag input: the image topic (sensor_msgs/Image or CompressedImage); "
                   "optional when the bag has one image topic.")
@click.option("--process-width", "process_width", type=str, default=None, metavar="PX|auto|native",
              help="Width frames are tracked at (scaled once on decode; outputs stay in the input's pixels). "
                   "[default: frontend.process_width of the config: auto = 960 for inputs wider than 1200 px]")
@click.option("--no-colmap-images", "no_colmap_images", is_flag=True,
              help="Do not write colmap/images/ (the keyframes undistorted to colmap/cameras.txt's camera).")
def command(video: tuple[str, ...], camera_path: str | None, config_path: str | None, out_dir: str,
            start: float | None, end: float | None, stride: int, fps: float | None, mask: str | None,
            working_distance: float | None,
            depth_range: str | None, refraction: str | None, scale_markers: str | None, altitude: float | None,
            refine: bool,
            method: str,
            right: str | None, rig_path: str | None, topic: str | None, process_width: str | None,
            no_colmap_images: bool) -> None:
    """Track VIDEO into a run folder: a video file, several files (the chapters of one dive, in
    order, with continuous times), an image folder, a glob, or a ROS 1 / ROS 2 bag (--topic).

    Writes trajectory.csv / trajectory.tum (camera-to-world, metres at the map's scale),
    keyframes.csv, map.ply, map_filtered.ply, colmap/ and run.json. A flat-port camera is
    tracked through its best central model over --depth-range (or 0.5x-2x --working-distance;
    run.json gives its error over that range); with a metric scale (--altitude) also through its
    exact refraction if asked (--refraction exact). Poses are of the lens centre.
    """
    from vbm.errors import ConfigError, VbmError

    from vbm.io.paths import check_output_folder

    check_output_folder(out_dir, {"VIDEO": video, "--camera": camera_path, "--config": config_path,
                                  "--mask": mask, "--right": right, "--rig": rig_path, "--scale-markers": scale_markers})
    if method == "rt3dp":
        if right is None or rig_path is None:
            raise ConfigError("--method rt3dp needs --right RIGHT_VIDEO and --rig rig.yaml", field="method")
        from cli import track_rt3dp
        if len(video) != 1:
            raise ConfigError("--method rt3dp takes one left video", field="method")
        from vbm.io.atomic import check_writable
        check_writable(out_dir)
        rt_config: Any = config_path
        if no_colmap_images:
            rt_config = track_rt3dp.load_rt3dp_config(config_path)
            rt_config["maps"]["colmap_images"] = False
        track_rt3dp.run(left=video[0], right=right, rig=rig_path, out_dir=out_dir, config=rt_config,
                        start=start, end=end, stride=stride)
        return
    if camera_path is None:
        yamls = [v for v in video if Path(v).suffix.lower() in (".yaml", ".yml")]
        hint = f" ({yamls[0]} was given as a video: pass it as --camera {yamls[0]})" if yamls else ""
        raise ConfigError(f"--camera camera.yaml is required{hint}", field="camera")
    from vbm.config import load_user_config
    from vbm.slam import track_video

    config = load_user_config("track", config_path)
    if working_distance is not None:
        config.setdefault("camera", {})["flatport_working_distance_m"] = working_distance
    if depth_range is not None:
        try:
            lo, hi = (float(v) for v in depth_range.split(":"))
        except ValueError:
            raise ConfigError(f"expected MIN:MAX in metres, e.g. 0.5:3, got {depth_range!r}",
                              field="--depth-range") from None
        if not (0 < lo <= hi):
            raise ConfigError(f"expected 0 < MIN <= MAX, got {depth_range!r}", field="--depth-range")
        config.setdefault("camera", {})["flatport_depth_range_m"] = [lo, hi]
    if refraction is not None:
        config.setdefault("camera", {})["flatport_fit"] = refraction.replace("-", "_")
    if altitude is not None:
        config.setdefault("scale", {})["altitude_m"] = altitude
    if scale_markers is not None:
        config.setdefault("scale", {})["markers_layout"] = scale_markers
    pw = _process_width(process_width)
    if no_colmap_images:
        config.setdefault("outputs", {})["colmap_images"] = False
    if pw is not None:
        config.setdefault("frontend", {})["process_width"] = pw
    from vbm.io.atomic import check_writable
    existed = Path(out_dir).exists()
    check_writable(out_dir)   # a read-only folder fails now, not after the whole dive is tracked
    if not refine:
        config.setdefault("refinement", {})["enabled"] = False
    state = {"n": 0}
    try:
        with frame_bar("track") as bar:
            def progress(index: int, st: str, n_points: int) -> None:
                state["n"] += 1
                if bar is not None:
                    bar.update(1)
                    if state["n"] % 10 == 0:
                        bar.set_postfix_str(f"frame {index} {st} map {n_points}")

            source = video[0] if len(video) == 1 else list(video)
            res = track_video(source, camera_path, config, out_dir, start=start, end=end,
                              stride=stride, mask=mask, progress=progress, topic=topic,
                              on_note=info, fps=fps)
    except VbmError:
        if not existed and Path(out_dir).is_dir() and not any(Path(out_dir).iterdir()):
            Path(out_dir).rmdir()   # no run: leave no empty folder that looks like one
        raise
    except KeyboardInterrupt:
        say_where_the_partial_run_is(out_dir)
        raise
    for w in res.warnings:
        warn(w)
    c = res.counts
    info(f"{res.n_frames} frames: {c['tracked']} tracked, {c['relocalized']} relocalized, {c['lost']} lost, "
         f"{c['initializing']} initializing; {res.n_posed} with a pose ({100 * res.posed_fraction:.1f} %)")
    info(f"{res.n_keyframes} keyframes, {res.n_map_points} map points; {res.fps:.1f} frames/s; "
         f"{res.n_failed_frames} undecodable frames skipped")
    if is_verbose():
        for k, v in res.timings.items():
            info(f"  {k:12s} {v:8.3f} s")
    info(f"wrote {Path(out_dir)}")
    if res.n_posed == 0 and not res.interrupted:
        from vbm.errors import DataError
        raise DataError(f"no frame could be given a pose ({res.n_frames} frames read; see run.json's "
                        "initialization failures); the run folder is kept for inspection", path=out_dir)
