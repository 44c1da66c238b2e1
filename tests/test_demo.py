"""`vbm demo` end to end on sample_data/: every output exists and the accuracy is within the
bounds the README documents (issue 8)."""
from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from cli.main import main
from vbm.demo import sample_data_dir
from vbm.io.camera_file import load_camera

pytestmark = pytest.mark.skipif(not (sample_data_dir() / "video.mp4").exists(), reason="sample_data/ missing")


def test_demo_runs_the_whole_chain_within_the_documented_bounds(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["-q", "demo", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    for step in ("calibrate", "track", "markers", "evaluate", "render"):
        assert f"  {step:<10} ok" in printed, printed
    for f in ("camera.yaml", "calibration/residuals.png", "run/trajectory.csv", "run/trajectory.tum",
              "run/map.ply", "run/map_filtered.ply", "run/colmap/points3D.txt", "run/run.json", "markers.csv",
              "report/summary.csv", "report/report.md", "report/error_over_time.png", "map.png"):
        assert (out / f).exists(), f
    # Calibration: sub-0.3 px and the port distance within 1 mm of the truth.
    cam, true = load_camera(out / "camera.yaml"), load_camera(sample_data_dir() / "camera_true.yaml")
    assert abs(cam.housing.distance - true.housing.distance) < 1e-3
    import yaml
    assert yaml.safe_load((out / "camera.yaml").read_text())["calibration"]["rms_px"] <= 0.3
    # Tracking: every frame posed; per-axis RMSE <= 1 mm against the markers (the README's bound).
    traj = pd.read_csv(out / "run" / "trajectory.csv")
    assert traj["x"].notna().mean() >= 0.99
    summary = pd.read_csv(out / "report" / "summary.csv", index_col=0)
    for axis in "xyz":
        assert summary.loc[axis, "rmse"] <= 1e-3, summary
    exact = pd.read_csv(out / "report_exact" / "summary.csv", index_col=0)
    assert exact.loc["radius", "rmse"] <= 1.5e-3
