"""`vbm batch`: a campaign of many dives, on one machine or a Dask cluster."""
from __future__ import annotations

from pathlib import Path

import click

from cli.common import info


@click.command(name="batch")
@click.argument("campaign", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Campaign output folder: one run folder per dive, campaign.csv, campaign_report.md.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Local Dask workers (processes, one dive each at a time). Default: one per CPU core.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:8786",
              help="Address of an existing Dask scheduler; its workers need vbm installed and the "
                   "input paths reachable (a shared filesystem, or fsspec URLs such as s3://).")
@click.option("--resume", is_flag=True,
              help="Skip dives whose run folder is complete (its completion marker exists).")
def command(campaign: Path, out_dir: Path, workers: int | None, scheduler: str | None, resume: bool) -> None:
    """Run every dive of CAMPAIGN.yaml: track, and markers + evaluate where ground truth is given.

    Each dive is one Dask task writing OUTPUT/<dive>/ exactly as `vbm track` would; a failed
    dive is recorded and does not stop the others; a killed campaign loses nothing that
    finished (rerun with --resume). CAMPAIGN.yaml lists `dives:` (name, video, camera,
    config, ground_truth, layout, overrides, start, end, stride) with optional `defaults:`;
    relative paths are relative to the campaign file.

    Example: vbm batch survey2026.yaml -o campaign_out --workers 2 --resume
    """
    from vbm.batch import load_campaign, run_campaign

    from vbm.io.atomic import check_writable

    plan = load_campaign(campaign)
    check_writable(out_dir)
    where = scheduler or f"a local Dask cluster ({workers or 'one worker per core'})"
    info(f"vbm batch: {len(plan.dives)} dives on {where}")

    def report(outcome, done: int, total: int) -> None:
        detail = outcome.error if outcome.status == "failed" else (
            f"{outcome.frames} frames, {outcome.tracked_pct:.1f}% tracked"
            + ("" if outcome.ate_m is None else f", ATE {1e3 * outcome.ate_m:.2f} mm")
            if outcome.frames is not None else "")
        info(f"[{done}/{total}] {outcome.dive}: {outcome.status}" + (f" — {detail}" if detail else ""))

    outcomes = run_campaign(plan, out_dir, workers=workers, scheduler=scheduler, resume=resume,
                            on_update=report)
    failed = sum(o.status == "failed" for o in outcomes)
    click.echo(f"campaign: {len(outcomes) - failed} of {len(outcomes)} dives ok; "
               f"table {out_dir / 'campaign.csv'}, report {out_dir / 'campaign_report.md'}")
    if failed:
        raise SystemExit(1)
