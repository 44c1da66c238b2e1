"""`vbm demo`: the whole chain on sample_data/, with a short summary of what it found."""
from __future__ import annotations

from pathlib import Path

import click

from cli.common import info


@click.command(name="demo")
@click.option("-o", "--output", "out_dir", default="demo_out", show_default=True,
              type=click.Path(file_okay=False, path_type=Path), help="Folder for everything the demo writes.")
@click.option("--data", "data_dir", default=None, type=click.Path(file_okay=False, path_type=Path),
              help="A dataset folder made by `vbm simulate` (default: the repository's sample_data/).")
def command(out_dir: Path, data_dir: Path | None) -> None:
    """Run calibrate → track → markers → evaluate on sample_data/ and print the results.

    Calibrates the flat-port camera from the under-water board images, tracks the dive video,
    measures fiducial-marker ground truth, aligns the two with a 7-parameter Sim(3) and prints
    the per-axis error table (mm), as a user would do with their own dive.

    Example: vbm demo -o demo_out
    """
    from vbm.demo import run_demo

    result = run_demo(data_dir, out_dir, progress=lambda m: info(f"vbm demo: {m}"))
    click.echo(f"\nvbm demo on {result.data_dir}")
    for s in result.steps:
        click.echo(f"  {s.name:<10} {s.status:<8} {s.seconds:6.1f} s  {s.detail}")
    n = result.numbers
    if result.evaluation is not None:
        summ = result.evaluation.summary()
        click.echo("\nTrajectory error after Sim(3) alignment to the marker ground truth (mm):")
        click.echo(f"  {'':<7}{'max':>8}{'mean':>8}{'rmse':>8}{'std':>8}{'median':>8}{'n':>6}")
        for row in ("x", "y", "z", "radius"):
            r = summ[row]
            click.echo(f"  {row:<7}" + "".join(f"{1e3 * r[k]:8.2f}" for k in ("max", "mean", "rmse", "std", "median"))
                       + f"{int(r['n']):6d}")
        if "rotation_deg" in summ:
            click.echo(f"  rotation RMSE {summ['rotation_deg']['rmse']:.3f} deg")
        if "ate_rmse_exact_m" in n:
            click.echo(f"  against the simulator's exact poses: ATE RMSE {1e3 * n['ate_rmse_exact_m']:.2f} mm")
    click.echo("\nFiles:")
    for s in result.steps:
        for f in s.files:
            click.echo(f"  {f}")
    if not result.ok:
        missing = [s.name for s in result.steps if s.status != "ok"]
        click.echo(f"\nnot completed: {', '.join(missing)} (see above)")
        raise SystemExit(1)
