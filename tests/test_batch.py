"""`vbm batch`: a 3-dive campaign on a 2-worker LocalCluster survives a killed worker and
gives the same trajectories as `vbm track` run directly."""
from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml

from vbm.batch import load_campaign, run_campaign
from vbm.batch.dive import COMPLETE_MARKER, dive_is_complete
from vbm.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"

# Three short dives cut from the sample dive (seconds), so the campaign stays quick.
CLIPS = {"dive-a": (0.0, 3.0), "dive-b": (4.0, 7.0), "dive-c": (8.0, 11.0)}


def _campaign(tmp_path: Path, extra: dict | None = None) -> Path:
    dives = [{"name": n, "start": s, "end": e} for n, (s, e) in CLIPS.items()]
    dives[1]["ground_truth"] = str(SAMPLE / "ground_truth.csv")
    doc = {"defaults": {"video": str(SAMPLE / "video.mp4"), "camera": str(SAMPLE / "camera_true.yaml"),
                        "overrides": {"camera": {"flatport_working_distance_m": 0.15}}},
           "dives": dives + ([extra] if extra else [])}
    path = tmp_path / "campaign.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_campaign_file_errors_name_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "c.yaml"
    bad.write_text("dives:\n  - {name: a, video: v.mp4}\n")
    with pytest.raises(ConfigError, match=r"dives\[0\]\.camera"):
        load_campaign(bad)
    bad.write_text("dives:\n  - {name: 'a b', video: v.mp4, camera: c.yaml}\n")
    with pytest.raises(ConfigError, match=r"dives\[0\]\.name"):
        load_campaign(bad)
    bad.write_text("dives:\n  - {name: a, video: v.mp4, camera: c.yaml, colour: red}\n")
    with pytest.raises(ConfigError, match="colour"):
        load_campaign(bad)


@pytest.mark.skipif(not (SAMPLE / "video.mp4").exists(), reason="sample_data/ not generated")
def test_campaign_survives_a_killed_worker_and_matches_direct_tracking(tmp_path: Path) -> None:
    from dask.distributed import Client, LocalCluster

    from vbm.config import load_config, merge
    from vbm.slam import track_video

    broken = {"name": "dive-broken", "video": str(tmp_path / "missing.mp4")}
    campaign = load_campaign(_campaign(tmp_path, broken))
    out = tmp_path / "out"
    killed: list[int] = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=50) as cluster, Client(cluster) as client:
        pids = client.run(os.getpid)

        def kill_one_busy_worker() -> None:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not killed:
                busy = [w for w, tasks in client.processing().items() if tasks]
                if busy and busy[0] in pids:
                    time.sleep(1.0)  # let it get well into the dive
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    killed.append(pids[busy[0]])
                time.sleep(0.1)

        killer = threading.Thread(target=kill_one_busy_worker, daemon=True)
        killer.start()
        outcomes = run_campaign(campaign, out, client=client)
        killer.join(timeout=5)
    assert killed, "the test did not manage to kill a worker mid-run"
    status = {o.dive: o.status for o in outcomes}
    assert status == {"dive-a": "ok", "dive-b": "ok", "dive-c": "ok", "dive-broken": "failed"}
    broken_row = next(o for o in outcomes if o.dive == "dive-broken")
    assert "missing.mp4" in broken_row.error
    table = pd.read_csv(out / "campaign.csv")
    assert list(table.columns) == ["dive", "status", "frames", "tracked_pct", "fps", "ate_m", "error"]
    row_b = table.set_index("dive").loc["dive-b"]
    assert 0 < row_b["ate_m"] < 0.01  # ground truth given: evaluated, millimetre-level on a 3 s clip
    assert (out / "campaign_report.md").exists()

    # Identical to running the tracker directly on the same clip and settings.
    cfg = merge(load_config("track"), {"camera": {"flatport_working_distance_m": 0.15}})
    for name, (start, end) in CLIPS.items():
        direct = tmp_path / f"direct-{name}"
        track_video(str(SAMPLE / "video.mp4"), str(SAMPLE / "camera_true.yaml"), cfg, direct, start=start, end=end)
        assert (direct / "trajectory.csv").read_bytes() == (out / name / "trajectory.csv").read_bytes(), name
        assert dive_is_complete(out / name)


def test_resume_skips_complete_dives_and_redoes_incomplete_ones(tmp_path: Path) -> None:
    from vbm.batch.dive import DiveOutcome
    import json

    # A folder with a valid marker is skipped without touching the cluster; no client is made.
    camp = tmp_path / "c.yaml"
    camp.write_text(yaml.safe_dump({"dives": [{"name": "done", "video": "v.mp4", "camera": "c.yaml"}]}))
    out = tmp_path / "out"
    (out / "done").mkdir(parents=True)
    (out / "done" / COMPLETE_MARKER).write_text(json.dumps(
        {"dive": "done", "status": "ok", "frames": 10, "tracked_pct": 90.0, "fps": 40.0, "ate_m": 0.002}))
    outcomes = run_campaign(load_campaign(camp), out, resume=True, client=object())
    assert outcomes == [DiveOutcome(dive="done", status="skipped", frames=10, tracked_pct=90.0, fps=40.0,
                                    ate_m=0.002)]
    assert pd.read_csv(out / "campaign.csv")["status"].tolist() == ["skipped"]
    # A half-written marker does not count as complete.
    (out / "done" / COMPLETE_MARKER).write_text("{not json")
    assert not dive_is_complete(out / "done")


def test_ctrl_c_after_the_dives_finished_still_writes_campaign_csv(tmp_path: Path) -> None:
    import json

    camp = tmp_path / "c.yaml"
    camp.write_text(yaml.safe_dump({"dives": [{"name": n, "video": "v.mp4", "camera": "c.yaml"}
                                              for n in ("a", "b")]}))
    out = tmp_path / "out"
    for n in ("a", "b"):
        (out / n).mkdir(parents=True)
        (out / n / COMPLETE_MARKER).write_text(json.dumps(
            {"dive": n, "status": "ok", "frames": 10, "tracked_pct": 90.0, "fps": 40.0, "ate_m": 0.002}))

    def interrupt_at_the_last(outcome, done, total):
        if done == total:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(load_campaign(camp), out, resume=True, client=object(), on_update=interrupt_at_the_last)
    assert pd.read_csv(out / "campaign.csv")["status"].tolist() == ["skipped", "skipped"]
    assert "2 dives" in (out / "campaign_report.md").read_text()
