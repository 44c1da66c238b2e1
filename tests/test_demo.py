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
    # Mapping (issue 17): in the markers' frame, checked against sample_data's true surface and orthophoto.
    assert "  map        ok" in printed, printed
    import json
    m = json.loads((out / "map" / "map.json").read_text())
    assert m["frame"]["name"] == "markers" and m["frame"]["metric"]
    for f in ("dense.ply", "mesh.ply", "ortho.png", "ortho.tif", "ortho.pgw", "dem.png", "dem.tif", "dem.tfw",
              "rugosity.png", "map.md"):
        assert (out / "map" / f).exists(), f
    # >= 50x the points tracking mapped (the offline refinement adds its own, vbm/slam/densify.py:
    # 2.5k -> 9.5k on this dive, so map.ply is no longer what "sparse" meant here)
    tracked = json.loads((out / "run" / "run.json").read_text())["refinement"]["before"]["points"]
    assert tracked <= m["sparse_points"] and m["dense_points"] >= 50 * tracked, (tracked, m["sparse_points"])
    from vbm.evaluate.dem import compare_dem
    from vbm.evaluate.map_accuracy import ReferenceSurface, map_accuracy
    from vbm.evaluate.ortho import register_orthophoto
    surface = ReferenceSurface(sample_data_dir() / "scene.ply")
    assert map_accuracy(out / "map" / "dense.ply", surface, None).summary()["rmse"] <= 1.5e-3
    assert map_accuracy(out / "map" / "mesh.ply", surface, None).summary()["rmse"] <= 2e-3
    dem = compare_dem(out / "map" / "dem.tif", sample_data_dir() / "orthophoto_height.tif",
                      m["rugosity"]["resolution_m"])
    assert abs(dem["rugosity_error_pct"]) <= 5.0, dem
    # the map is placed by the fiducials as ground control points (placed by the trajectory's
    # alignment to the marker poses, the orthomosaic was ~3-4.6 px off: the poses' depth bias)
    assert m["ground_control"]["corners_used"] >= 8 and m["ground_control"]["residual_rms_m"] < 1e-3
    reg = register_orthophoto(out / "map" / "ortho.tif", sample_data_dir() / "orthophoto.tif").summary()
    assert reg["tiles"] >= 5, reg
    assert m["reference_checks"]["ortho"]["rms_px"] == pytest.approx(reg["rms_px"])   # vbm map's own check
    assert m["reference_checks"]["dem"]["height_rmse_m"] == pytest.approx(dem["height_rmse_m"])
    assert reg["rms_px"] <= 2.0, reg
    # coverage of the seabed >= 2 keyframes saw well lit (vbm.dense.coverage): ~49 % here, the rest the
    # fiducials' white borders, the dive's ends and the map's ragged edge; filling adds to it, never removes
    cov = m["coverage"]
    assert cov["footprint_cells"] > 10_000 and 0.35 <= cov["measured_fraction"] <= cov["mapped_fraction"] <= 1.0, cov
