"""``vbm calibrate``: camera or stereo-rig calibration from board images, in air or under water."""
from __future__ import annotations

from pathlib import Path

import click

from cli.common import info, warn

EPILOG = """\b
Examples:
  vbm calibrate 'left*.jpg' --board 9x6 --square 25mm --fix-aspect-ratio -o camera.yaml
  vbm calibrate sim/calib/water --board-file sim/calib/board.yaml --in-air sim/calib/air --water fresh -o camera.yaml
  vbm calibrate calib/water/ --board 9x6 --square 60mm --model flatport --in-air calib/air/ \\
                --water sea --glass acrylic --glass-thickness 8 -o camera.yaml --report calib_report/
  vbm calibrate 'left*.jpg' --right 'right*.jpg' --board 9x6 --square 25mm -o rig.yaml
  vbm calibrate board_video.mp4 --board 6x4 --board-type charuco --square 40mm --marker 30mm -o camera.yaml

\b
INPUT is any mix of image files, folders (their images, sorted by name), quoted globs and
videos; from a video a well-spread subset of sharp frames is chosen and listed.
Units: --square/--marker take mm, cm or m (a bare number is metres); --glass-thickness
takes millimetres (or a length with a unit). Files are in metres and radians.
Writes OUTPUT (camera.yaml, or rig.yaml with --right) with a calibration: block, and with
--report DIR: report.md, per_image.csv, parameters.csv, model_choice.csv, residuals.png,
coverage.png.
"""


@click.command("calibrate", epilog=EPILOG,
               short_help="Calibrate a camera or stereo rig from board images, in air or under water.")
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option("--board", default=None, metavar="COLSxROWS|auto|board.yaml",
              help="Inner corners of the board (a 10×7-square chessboard is 9x6), auto (found from the "
                   "images: the verified grid size in most of them), or a board.yaml "
                   "(type, inner_corners or squares, square, marker, dictionary) as vbm simulate writes.")
@click.option("--board-file", default=None, type=click.Path(dir_okay=False, path_type=str),
              help="A board.yaml (as calib/board.yaml of vbm simulate); the same as --board FILE.")
@click.option("--square", default=None, metavar="LENGTH",
              help="Side of one board square, e.g. 25mm, 2.5cm, 0.025m (required unless --board is a file).")
@click.option("--board-type", type=click.Choice(["chessboard", "charuco"]), default="chessboard",
              show_default=True, help="Plain chessboard or ChArUco board (--board still counts inner corners: a 7×5-square "
                   "ChArUco board is 6x4).")
@click.option("--marker", default=None, metavar="LENGTH",
              help="ChArUco only: ArUco marker side.  [default: 0.75 × square]")
@click.option("--dictionary", default=None, metavar="NAME",
              help="ChArUco only: cv2.aruco dictionary name.  [default: DICT_4X4_50]")
@click.option("--model", type=click.Choice(["auto", "pinhole", "opencv", "rational", "fisheye", "flatport"]),
              default="auto", show_default=True,
              help="Camera model. auto picks the lowest held-out (leave-images-out) reprojection error, "
                   "trying flatport too when the images are under water (--water/--glass/--in-air given).")
@click.option("--fix-aspect-ratio", is_flag=True, help="Keep fx = fy (OpenCV's CALIB_FIX_ASPECT_RATIO, as its sample's -a).")
@click.option("--in-air", "in_air", multiple=True, metavar="AIR_INPUT",
              help="Board images of the same lens out of the water (repeatable; globs/folders/videos): "
                   "they pin the lens of the flat-port model, fitted together with the water images "
                   "(flatport.air_mode: joint; 'fixed' takes the lens from them alone).")
@click.option("--water", default=None, metavar="fresh|sea|INDEX",
              help="Water refractive index or preset (fresh 1.333, sea 1.340).  [default: sea]")
@click.option("--glass", default=None, metavar="acrylic|glass|INDEX",
              help="Port material refractive index or preset (acrylic 1.49, glass 1.52).  [default: acrylic]")
@click.option("--glass-thickness", default=None, metavar="MM",
              help="Port thickness in millimetres (or with a unit: 0.8cm).  [default: 5]")
@click.option("--right", multiple=True, metavar="RIGHT_INPUT",
              help="The right camera's images (repeatable; paired with INPUT by position or video frame): "
                   "calibrates both cameras and the rig and writes rig.yaml.")
@click.option("--in-air-right", "in_air_right", multiple=True, metavar="AIR_INPUT",
              help="With --right and --in-air: the right camera's in-air board images (repeatable).")
@click.option("--detector", type=click.Choice(["auto", "sb", "classic"]), default=None,
              help="Chessboard detector: auto = findChessboardCornersSB then the classic one; classic = "
                   "findChessboardCorners + cornerSubPix exactly as OpenCV's calibration sample.  [default: auto]")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="camera.yaml (or rig.yaml with --right) to write.")
@click.option("--report", "report_dir", default=None, type=click.Path(file_okay=False, path_type=str),
              help="Folder for the calibration report (created).")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False, path_type=str),
              help="YAML overrides of configs/calibrate.yaml.")
@click.option("--topic", default=None, metavar="TOPIC",
              help="ROS bag inputs: the image topic (optional when a bag has one image topic).")
def command(inputs: tuple[str, ...], board: str | None, board_file: str | None, square: str | None,
            board_type: str, marker: str | None, dictionary: str | None, model: str, fix_aspect_ratio: bool,
            in_air: tuple[str, ...], water: str | None, glass: str | None, glass_thickness: str | None,
            right: tuple[str, ...], in_air_right: tuple[str, ...], detector: str | None, output: str,
            report_dir: str | None, config_path: str | None, topic: str | None) -> None:
    """Calibrate a camera (or with --right a stereo rig) from views of a chessboard or ChArUco board.

    Prints the RMS reprojection error (px), the model chosen and why, the images where the
    board was not found, and (stereo) the baseline. Under water, the flatport model fits the
    lens and the housing (interface distance, window tilt) through the exact refraction.
    """
    from vbm.calibrate import calibrate
    from vbm.calibrate.board import make_board
    from vbm.config import load_user_config
    from vbm.errors import ConfigError

    from vbm.io.paths import check_output_file, check_output_folder

    given = {"board image": list(inputs), "--in-air image": list(in_air), "--right image": list(right),
              "--in-air-right image": list(in_air_right), "--board-file": board_file or board,
              "--config": config_path}
    check_output_file(output, given)
    if report_dir:
        check_output_folder(report_dir, given)
    cfg = load_user_config("calibrate", config_path)
    if topic is not None:
        cfg.setdefault("video", {})["topic"] = topic
    from vbm.io.atomic import check_writable
    check_writable(Path(output).parent)
    if report_dir:
        check_writable(report_dir)
    if detector:
        cfg.setdefault("detection", {})["detector"] = detector
    if board_file and board:
        raise click.UsageError("give --board or --board-file, not both")
    board = board or board_file
    if not board:
        raise click.UsageError("missing --board COLSxROWS (inner corners) or --board-file board.yaml")
    if board.strip().lower() == "auto":
        from vbm.calibrate.frames import find_board_size
        from vbm.config import load_config, merge
        (c, r), n, searched = find_board_size(list(inputs), merge(load_config("calibrate"), cfg))
        click.echo(f"board: {c}x{r} inner corners (a verified grid of that size in {n} of {searched} images searched)")
        board = f"{c}x{r}"
    if Path(board).suffix.lower() in (".yaml", ".yml"):
        brd = board
    else:
        if square is None:
            raise ConfigError("missing: give the square side, e.g. --square 25mm", field="square")
        dcfg = cfg.get("detection", {})
        brd = make_board(board, square, board_type, marker, dictionary,
                         marker_ratio=float(dcfg.get("charuco_marker_ratio", 0.75)))
    res = calibrate(list(inputs), brd, model, fix_aspect_ratio=fix_aspect_ratio, in_air=list(in_air) or None,
                    water=water, glass=glass, glass_thickness=glass_thickness, right=list(right) or None,
                    in_air_right=list(in_air_right) or None, output=output, report_dir=report_dir, config=cfg,
                    progress=lambda m: info(f"vbm calibrate: {m}..."))
    det = res.detections
    for line in res.notes:
        info(f"vbm calibrate: {line}")
    if det.not_found:
        click.echo(f"board not found in {len(det.not_found)} image(s): " + ", ".join(det.not_found))
    if det.failed_verification:
        click.echo(f"rejected by verification: {len(det.failed_verification)} image(s): "
                   + ", ".join(n for n, _ in det.failed_verification))
    if det.rejected:
        click.echo(f"dropped by the robust fit (RMS outliers): {len(det.rejected)} view(s): "
                   + ", ".join(f"{n} ({det.rejected_rms.get(n, float('nan')):.2f} px)" for n in det.rejected))
    if det.detectors:
        click.echo("detector per view: " + ", ".join(f"{k} {v}" for k, v in sorted(det.detectors.items())))
    if det.unreadable:
        click.echo(f"unreadable: {len(det.unreadable)} image(s): " + ", ".join(det.unreadable))
    if any(v.frame is not None for v in det.views):
        click.echo("video frames used: " + ", ".join(str(v.frame) for v in det.views if v.frame is not None))
    fit = res.fit
    click.echo(f"{res.board.describe()}: {len(fit.view_names)} views used of {det.searched} searched")
    click.echo(f"model: {res.model} — {res.reason}")
    click.echo(f"RMS reprojection error: {fit.rms:.4f} px over {fit.n_points} corners")
    cam = fit.camera
    s = fit.std
    click.echo(f"fx {cam['fx']:.3f} ± {s.get('fx', float('nan')):.3f}  fy {cam['fy']:.3f} ± "
               f"{s.get('fy', float('nan')):.3f}  cx {cam['cx']:.3f} ± {s.get('cx', float('nan')):.3f}  "
               f"cy {cam['cy']:.3f} ± {s.get('cy', float('nan')):.3f} px")
    if res.model == "flatport":
        import math
        h = cam["housing"]
        click.echo(f"housing: interface distance {1e3 * h['distance']:.2f} ± {1e3 * s.get('distance', math.nan):.2f} mm, "
                   f"tilt {math.degrees(fit.extra['tilt_rad']):.3f} ± {math.degrees(s.get('tilt', math.nan)):.3f}°, "
                   f"glass {1e3 * h['thickness']:g} mm n={h['n_glass']:g}, water n={h['n_water']:g}")
    if res.air_fit is not None:
        click.echo(f"lens (in air): {len(res.air_fit.view_names)} views, RMS {res.air_fit.rms:.4f} px")
    if res.stereo is not None:
        st = res.stereo
        click.echo(f"right camera: {len(res.right_fit.view_names)} views, RMS {res.right_fit.rms:.4f} px")
        click.echo(f"stereo: {len(st.pair_names)} pairs, baseline {1e3 * st.baseline:.2f} mm, RMS {st.rms:.4f} px "
                   f"(intrinsics fixed: {st.rms_fixed_intrinsics:.4f} px)")
    for w in res.warnings:
        warn(w)
    click.echo(f"wrote {res.output}" + (f" and the report in {res.report_dir}/" if res.report_dir else ""))
