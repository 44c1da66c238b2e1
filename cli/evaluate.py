"""``vbm evaluate``: align a trajectory to ground truth and write the accuracy report."""
from __future__ import annotations

from pathlib import Path

import click

from cli.common import info

EPILOG = """\b
Examples:
  vbm evaluate run/ --ground-truth markers.csv -o report/
  vbm evaluate run/trajectory.tum --ground-truth gt.txt -o report/ --align se3 --t-max-diff 0.01
  vbm evaluate run/ --ground-truth markers.csv -o report/ --align-frames 150
  vbm evaluate run/ --ground-truth markers.csv -o report/ --reference-surface scene.ply

\b
Writes REPORT_DIR/summary.csv (rows x, y, z, radius in m and rotation_deg in deg; columns
max, min, mean, rmse, std, median, n), errors.csv (one row per matched pose), rpe.csv,
alignment.json (R, t, scale, poses used), report.md and PNG plots. With --reference-surface
also map_accuracy.csv and map_error.png.
"""


@click.command("evaluate", epilog=EPILOG,
               short_help="Align a trajectory to ground truth (Sim(3)) and report APE, RPE, drift, map error.")
@click.argument("estimate", type=click.Path(path_type=str))
@click.option("--ground-truth", "-g", "ground_truth", required=True, type=click.Path(path_type=str),
              help="Ground-truth trajectory: vbm markers.csv / trajectory.csv, TUM, EuRoC or KITTI file, or a "
                   "navigation log / tf export with named columns (time, x..qw, optional source/target).")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(path_type=str),
              help="Report folder to write (created; existing report files in it are replaced).")
@click.option("--align", type=click.Choice(["sim3", "se3", "scale", "none", "sim3_view"]), default=None,
              help="Alignment: sim3 = rotation+translation+scale (7 parameters, evo -as), se3 = rigid "
                   "(evo -a), scale = scale only (evo -s), none; sim3_view = sim3 fitted on the camera centres "
                   "and the seabed points they look at (the frame to place a map in: vbm map --align).  "
                   "[default: sim3, configs/evaluate.yaml]")
@click.option("--align-frames", type=click.IntRange(min=1), default=None, metavar="N",
              help="Fit the alignment on the first N matched poses only, then apply it to all. [default: all]")
@click.option("--align-time", default=None, metavar="T0:T1",
              help="Fit the alignment on matched poses with estimate time in [T0, T1] seconds only. [default: all]")
@click.option("--t-max-diff", type=click.FloatRange(min=0.0), default=None, metavar="S",
              help="Largest time difference (s) between paired poses.  [default: 0.02]")
@click.option("--t-offset", type=float, default=None, metavar="S",
              help="Seconds added to the estimate's timestamps before pairing.  [default: 0]")
@click.option("--format", "fmt", type=click.Choice(["auto", "csv", "tum", "euroc", "kitti", "table"]), default="auto",
              show_default=True, help="Format of the ground-truth file (auto sniffs it from its first lines).")
@click.option("--gt-times", type=click.Path(exists=True, dir_okay=False, path_type=str), default=None,
              help="KITTI only: times.txt giving the ground truth's timestamps (s). [default: frame index]")
@click.option("--reference-surface", type=click.Path(path_type=str), default=None,
              help="True surface (mesh PLY/OBJ/STL, or a point cloud PLY) in the ground truth's frame, metres: "
                   "report the distance of every aligned map point to it.")
@click.option("--map", "map_path", type=click.Path(path_type=str), default=None,
              help="Map to check against --reference-surface (map.ply; map_filtered.ply beside it is checked "
                   "too).  [default: ESTIMATE/map.ply when ESTIMATE is a run folder]")
@click.option("--no-plots", is_flag=True, help="Skip the PNG plots (faster for huge trajectories).")
def command(estimate: str, ground_truth: str, out_dir: str, align: str | None, align_frames: int | None,
            align_time: str | None, t_max_diff: float | None, t_offset: float | None, fmt: str,
            gt_times: str | None, reference_surface: str | None, map_path: str | None, no_plots: bool) -> None:
    """Compare ESTIMATE (a `vbm track` run folder or a trajectory file) with a ground truth.

    Poses are paired by nearest timestamp (as evo does), the estimate is aligned to the
    ground truth by Umeyama's least squares (evo's exact formula), and the absolute error
    (signed x, y, z and radius, rotation), the relative error / drift (per frame, and over
    10..50 % of the path length) and optionally the map's error are reported. Files are in
    metres (rotations in degrees); the printed table is in millimetres and degrees.
    """
    from vbm.evaluate import evaluate
    from vbm.io.paths import check_output_folder

    # the estimate may be the run folder holding OUTPUT (run/report/): only its files count
    check_output_folder(out_dir, {"--ground-truth": ground_truth, "--reference-surface": reference_surface,
                                  "ESTIMATE": estimate if Path(estimate).is_file() else None,
                                  "--map": map_path})
    from vbm.evaluate.report import summary_text

    if align_frames is not None and align_time is not None:
        raise click.UsageError("give either --align-frames or --align-time, not both")
    from vbm.io.atomic import check_writable
    check_writable(out_dir)
    res = evaluate(estimate, ground_truth, out_dir, align=align, align_frames=align_frames,
                   align_time=align_time, t_max_diff=t_max_diff, t_offset=t_offset, fmt=fmt,
                   reference_surface=reference_surface, map_path=map_path, plots=not no_plots,
                   gt_kwargs={"times": gt_times} if gt_times else None,
                   progress=lambda stage: info(f"vbm evaluate: {stage}..."))
    al = res.alignment
    click.echo(res.association.describe())
    line = f"alignment {al.method} on {al.selection}: scale {al.scale:.6f}"
    if al.method in ("sim3", "scale", "sim3_view"):
        line += f" (estimate scale error {res.scale_error_pct:+.3f} %)"
    click.echo(line)
    click.echo("\nAbsolute error after alignment (estimate - ground truth):")
    click.echo(summary_text(res))
    for r in res.rpe:
        s = r.summary()
        click.echo(f"RPE {r.label}: translation RMSE {1000 * s['trans_m']['rmse']:.2f} mm"
                   + (f", mean {s['trans_pct']['mean']:.2f} %" if r.kind == "path" else "")
                   + f"; rotation RMSE {s['rot_deg']['rmse']:.3f} deg"
                   + (f", mean {s['rot_deg_per_m']['mean']:.3f} deg/m; scale drift {s['scale_pct']['mean']:+.2f} %"
                      if r.kind == "path" else "")
                   + f" (n = {s['trans_m']['n']})")
    for m in res.maps:
        s = m.summary()
        pk = f"p{m.percentile:g}"
        click.echo(f"map {m.name}: {s['n']} points, mean {1000 * s['mean']:.2f} mm, RMSE {1000 * s['rmse']:.2f} mm, "
                   f"{m.percentile:g}th pct {1000 * s[pk]:.2f} mm, {100 * s['within']:.1f} % within "
                   f"{100 * m.within_threshold_m:g} cm")
    click.echo(f"\nreport: {res.files.get('report.md', res.out_dir)}")
