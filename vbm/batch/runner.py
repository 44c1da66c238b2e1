"""Run a campaign on Dask: a LocalCluster sized to the machine, or the user's scheduler.

Each dive is one Dask task (``run_dive``). Dask re-runs a task whose worker died, so a lost
worker costs only the dive it was on; ``resume`` skips dives whose run folder is complete.
"""
from __future__ import annotations

import io
import os
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from vbm.batch.campaign import Campaign
from vbm.batch.dive import DiveOutcome, dive_is_complete, read_completed_outcome, run_dive
from vbm.errors import ConfigError
from vbm.io.atomic import atomic_write_bytes, atomic_write_text

CAMPAIGN_COLUMNS = ["dive", "status", "frames", "tracked_pct", "fps", "ate_m", "error"]
Update = Callable[[DiveOutcome, int, int], None]


def _client(workers: int | None, scheduler: str | None):
    """A dask.distributed Client: the user's scheduler, or a fresh LocalCluster."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:  # pragma: no cover - dask is in the [batch] extra
        raise ConfigError("vbm batch needs dask[distributed]: pip install 'vbm[batch]'") from err
    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as err:
            raise ConfigError(f"cannot reach the Dask scheduler ({err})", field="--scheduler") from None
    n = workers or max(1, os.cpu_count() or 1)
    # One thread per worker: a dive's tracker uses its own threads, and processes isolate dives.
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    return Client(cluster), cluster


def run_campaign(campaign: Campaign, out_dir: str | Path, workers: int | None = None,
                 scheduler: str | None = None, resume: bool = False,
                 on_update: Update | None = None, client=None) -> list[DiveOutcome]:
    """Run every dive of ``campaign`` into ``out_dir/<dive>/`` and write campaign.csv + report.

    ``on_update(outcome, n_done, n_total)`` is called as each dive finishes. Pass ``client``
    to reuse a Dask client (tests, notebooks); otherwise one is made and closed here.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    total = len(campaign.dives)
    outcomes: dict[str, DiveOutcome] = {}
    todo = []
    try:
        for dive in campaign.dives:
            if resume and dive_is_complete(out / dive.name):
                outcomes[dive.name] = read_completed_outcome(out / dive.name)
                if on_update:
                    on_update(outcomes[dive.name], len(outcomes), total)
            else:
                todo.append(dive)
        _run_todo(todo, out, workers, scheduler, outcomes, total, on_update, client)
    except KeyboardInterrupt:
        # the dives that finished are results: write their table before stopping
        partial = [outcomes.get(d.name) or DiveOutcome(dive=d.name, status="interrupted",
                                                       error="not finished when the campaign was interrupted")
                   for d in campaign.dives]
        from vbm.interrupts import deferred_interrupts
        with deferred_interrupts():   # a second Ctrl-C waits until the table is written
            write_campaign_table(out / "campaign.csv", partial)
            write_campaign_report(out, partial)
        raise
    ordered = [outcomes[d.name] for d in campaign.dives]
    write_campaign_table(out / "campaign.csv", ordered)
    write_campaign_report(out, ordered)
    return ordered


def _run_todo(todo: list, out: Path, workers: int | None, scheduler: str | None,
              outcomes: dict[str, DiveOutcome], total: int, on_update: Update | None, client) -> None:
    """Run the dives of ``todo`` on Dask, filling ``outcomes`` as each one finishes."""
    if todo:
        own = client is None
        cluster = None
        if own:
            client, cluster = _client(workers, scheduler)
        try:
            from dask.distributed import as_completed

            tag = uuid.uuid4().hex[:8]  # distinct keys: a rerun is never served a stale result
            futures = {client.submit(run_dive, dive, str(out.resolve()), key=f"vbm-dive-{dive.name}-{tag}",
                                     pure=False, retries=1): dive for dive in todo}
            for future in as_completed(futures):
                dive = futures[future]
                try:
                    outcome = future.result()
                except Exception as err:  # e.g. KilledWorker: the dive's worker died too often
                    outcome = DiveOutcome(dive=dive.name, status="failed",
                                          error=f"{type(err).__name__}: {err}".splitlines()[0])
                outcomes[dive.name] = outcome
                if on_update:
                    on_update(outcome, len(outcomes), total)
        finally:
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()


def write_campaign_table(path: Path, outcomes: list[DiveOutcome]) -> pd.DataFrame:
    """campaign.csv: one row per dive, columns ``dive,status,frames,tracked_pct,fps,ate_m,error``."""
    table = pd.DataFrame([asdict(o) for o in outcomes])[CAMPAIGN_COLUMNS]
    atomic_write_text(path, table.to_csv(index=False, float_format="%.6g"))
    return table


def write_campaign_report(out: Path, outcomes: list[DiveOutcome]) -> None:
    """campaign_report.md and ate_histogram.png: counts and the ATE distribution across dives."""
    counts = {s: sum(o.status == s for o in outcomes) for s in ("ok", "failed", "skipped", "interrupted")}
    ate = np.array([o.ate_m for o in outcomes if o.ate_m is not None], dtype=float)
    lines = ["# Campaign report", "",
             f"{len(outcomes)} dives: {counts['ok']} ok, {counts['skipped']} skipped (already complete), "
             f"{counts['failed']} failed" + (f", {counts['interrupted']} not finished (interrupted)"
                                              if counts["interrupted"] else "") + ".", ""]
    if ate.size:
        lines += ["## ATE RMSE across dives (after Sim(3) alignment)", "",
                  "| dives | min (mm) | median (mm) | mean (mm) | max (mm) |", "|---|---|---|---|---|",
                  f"| {ate.size} | {1e3 * ate.min():.2f} | {1e3 * np.median(ate):.2f} | "
                  f"{1e3 * ate.mean():.2f} | {1e3 * ate.max():.2f} |", "",
                  "![ATE histogram](ate_histogram.png)", ""]
        _ate_histogram(out / "ate_histogram.png", ate)
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:
        lines += ["## Failed dives", ""] + [f"- **{o.dive}**: {o.error}" for o in failed] + [""]
    lines += ["## Dives", "", "| dive | status | frames | tracked % | fps | ATE (mm) |", "|---|---|---|---|---|---|"]
    for o in outcomes:
        fmt = lambda v, f: "" if v is None else format(v, f)  # noqa: E731
        lines.append(f"| {o.dive} | {o.status} | {fmt(o.frames, 'd')} | {fmt(o.tracked_pct, '.1f')} | "
                     f"{fmt(o.fps, '.1f')} | {'' if o.ate_m is None else format(1e3 * o.ate_m, '.2f')} |")
    atomic_write_text(out / "campaign_report.md", "\n".join(lines) + "\n")


def _ate_histogram(path: Path, ate: np.ndarray) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.hist(1e3 * ate, bins=max(5, min(30, ate.size)), color="#2a7fb8", edgecolor="white")
    ax.set_xlabel("ATE RMSE per dive (mm)")
    ax.set_ylabel("dives")
    ax.set_title("Campaign: trajectory error across dives")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
