"""vbm markers on a `vbm simulate` video (the basin scenario of seed 001): poses match the exact
ground truth within 2 mm / 0.2°. Slow (renders 60 frames), so marked ``slow``."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from vbm.geometry.lie import rotation_angle
from vbm.geometry.quaternion import quat_to_matrix

pytestmark = pytest.mark.slow


def test_markers_on_simulated_basin_video(tmp_path):
    simulate = pytest.importorskip("vbm.simulate")
    from vbm.markers import estimate_marker_poses

    ds = simulate.generate_dataset("basin", tmp_path / "ds", seed=0, frames=60)
    df = estimate_marker_poses(ds / "video.mp4", ds / "camera_true.yaml", ds / "markers_layout.yaml")
    gt = pd.read_csv(ds / "ground_truth.csv")
    assert len(df) == len(gt) == 60
    ok = df["x"].notna().to_numpy()
    assert ok.sum() >= 5, "the first 60 frames of the basin dive see markers in their last third"
    # no pose where no marker is seen, never a made-up one
    assert np.all(df["markers"].to_numpy()[ok] >= 1)
    dp = np.linalg.norm(df[["x", "y", "z"]].to_numpy()[ok] - gt[["x", "y", "z"]].to_numpy()[ok], axis=1)
    Rm = quat_to_matrix(df[["qx", "qy", "qz", "qw"]].to_numpy()[ok])
    Rg = quat_to_matrix(gt[["qx", "qy", "qz", "qw"]].to_numpy()[ok])
    da = np.degrees(rotation_angle(np.swapaxes(Rm, 1, 2) @ Rg))
    assert dp.max() < 0.002 and da.max() < 0.2, (dp, da)
    assert df["reproj_rmse_px"].to_numpy()[ok].max() < 0.5


def test_evaluate_markers_against_simulated_truth(tmp_path):
    """The chain markers -> evaluate on a simulated dive: no alignment needed, errors in mm."""
    simulate = pytest.importorskip("vbm.simulate")
    from vbm.evaluate import evaluate
    from vbm.markers import estimate_marker_poses

    ds = simulate.generate_dataset("basin", tmp_path / "ds", seed=0, frames=60)
    estimate_marker_poses(ds / "video.mp4", ds / "camera_true.yaml", ds / "markers_layout.yaml",
                          out_path=tmp_path / "markers.csv")
    res = evaluate(tmp_path / "markers.csv", ds / "ground_truth.csv", tmp_path / "report", align="none")
    assert res.association.est_unposed > 0 and "had no pose" in res.association.describe()
    assert res.summary()["radius"]["max"] < 0.002 and res.summary()["rotation_deg"]["max"] < 0.2
