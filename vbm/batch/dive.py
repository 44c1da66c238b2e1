"""One dive as one task: track, then (with ground truth) markers and evaluate.

The dive's run folder is exactly what ``vbm track`` writes, plus ``markers.csv`` and
``report/`` when there is ground truth; a completion marker is written last, so a campaign
that is killed can resume without redoing finished dives or trusting half-written ones.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vbm.batch.campaign import Dive
from vbm.errors import VbmError
from vbm.io.atomic import atomic_write_text

COMPLETE_MARKER = "vbm_complete.json"


@dataclass
class DiveOutcome:
    """A campaign.csv row: how one dive went."""

    dive: str
    status: str                # ok, failed, skipped (already complete, with --resume) or interrupted
    frames: int | None = None
    tracked_pct: float | None = None
    fps: float | None = None
    ate_m: float | None = None
    error: str = ""
    seconds: float | None = None


def dive_is_complete(run_dir: str | Path) -> bool:
    """True when the run folder carries a valid completion marker of a successful dive."""
    marker = Path(run_dir) / COMPLETE_MARKER
    try:
        return json.loads(marker.read_text()).get("status") == "ok"
    except (OSError, ValueError, AttributeError):
        return False


def read_completed_outcome(run_dir: str | Path) -> DiveOutcome:
    """The outcome recorded in a completed run folder, marked ``skipped``."""
    data = json.loads((Path(run_dir) / COMPLETE_MARKER).read_text())
    data["status"] = "skipped"
    fields = DiveOutcome.__dataclass_fields__
    return DiveOutcome(**{k: v for k, v in data.items() if k in fields})


def _localise(url: str, cache: Path) -> str:
    """A local path for ``url``: plain paths pass through; fsspec URLs are copied to ``cache``."""
    if "://" not in url or url.startswith("file://"):
        return url.removeprefix("file://")
    import fsspec  # dask brings it; only needed for object-store / remote inputs

    target = cache / Path(url.split("://", 1)[1]).name
    with fsspec.open(url, "rb") as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, length=16 << 20)
    return str(target)


def summarise_run(run_dir: Path) -> dict[str, Any]:
    """Frames, tracked percentage and fps of a finished tracking run folder."""
    table = pd.read_csv(run_dir / "trajectory.csv")
    frames = int(len(table))
    posed = int(np.isfinite(table["x"].to_numpy(dtype=float)).sum()) if frames else 0
    fps = None
    run_json = run_dir / "run.json"
    if run_json.exists():
        info = json.loads(run_json.read_text())
        fps = info.get("fps") or (info.get("timings", {}) or {}).get("fps")
    return {"frames": frames, "tracked_pct": 100.0 * posed / frames if frames else 0.0,
            "fps": None if fps is None else float(fps)}


def run_dive(dive: Dive, out_root: str | Path) -> DiveOutcome:
    """Run one dive into ``out_root/<dive.name>``; never raises for a dive that fails.

    A failure is returned as an outcome with ``status='failed'`` and the error's one-line
    message (user errors) or its last traceback line (bugs), so one bad dive does not stop
    the campaign.
    """
    started = time.perf_counter()
    run_dir = Path(out_root) / dive.name
    try:
        outcome = _run(dive, run_dir)
    except VbmError as err:
        outcome = DiveOutcome(dive=dive.name, status="failed", error=str(err))
    except Exception as err:  # a bug or an unexpected failure: record it, keep the campaign going
        last = traceback.format_exception_only(type(err), err)[-1].strip()
        outcome = DiveOutcome(dive=dive.name, status="failed", error=last)
    outcome.seconds = round(time.perf_counter() - started, 3)
    if outcome.status == "ok":
        atomic_write_text(run_dir / COMPLETE_MARKER, json.dumps(asdict(outcome), indent=2) + "\n")
    return outcome


def _run(dive: Dive, run_dir: Path) -> DiveOutcome:
    from vbm.config import load_config, merge
    from vbm.io.camera_file import load_camera
    from vbm.slam import track_video

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / COMPLETE_MARKER).unlink(missing_ok=True)  # a rerun invalidates an old marker
    with tempfile.TemporaryDirectory(prefix="vbm-dive-") as tmp:
        cache = Path(tmp)
        video = _localise(dive.video, cache)
        camera_path = _localise(dive.camera, cache)
        camera = load_camera(camera_path)
        config = merge(load_config(dive.config or "track"), dive.overrides)
        track_video(video, camera, config, run_dir, start=dive.start, end=dive.end, stride=dive.stride)
        row = summarise_run(run_dir)
        if not row["tracked_pct"]:
            # the run folder is kept for inspection, but a dive with no pose is not a result
            return DiveOutcome(dive=dive.name, status="failed", error=f"no frame could be given a pose "
                               f"({row['frames']} frames read; see {run_dir / 'run.json'})", **row)
        ate = None
        ground_truth = _localise(dive.ground_truth, cache) if dive.ground_truth else None
        if ground_truth is None and dive.layout:
            from vbm.io.trajectory import write_markers_csv
            from vbm.markers import estimate_marker_poses

            table = estimate_marker_poses(video, camera, _localise(dive.layout, cache))
            ground_truth = str(run_dir / "markers.csv")
            write_markers_csv(ground_truth, table)
        if ground_truth is not None:
            from vbm.evaluate import evaluate

            result = evaluate(str(run_dir), ground_truth, run_dir / "report")
            ate = _ate_rmse(run_dir / "report" / "summary.csv", result)
        if dive.map:
            from vbm.dense import build_map

            alignment = run_dir / "report" / "alignment.json"
            build_map(run_dir, run_dir / "map", align=alignment if ground_truth is not None else None,
                      camera=camera_path, video=video)
    return DiveOutcome(dive=dive.name, status="ok", ate_m=ate, **row)


def _ate_rmse(summary_csv: Path, result: Any) -> float | None:
    """ATE RMSE (m) of the radius row of an evaluation's summary.csv."""
    for attr in ("ate_rmse", "ate_rmse_m"):
        if hasattr(result, attr):
            return float(getattr(result, attr))
    table = pd.read_csv(summary_csv, index_col=0)
    return float(table.loc["radius", "rmse"])
