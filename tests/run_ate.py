"""ATE of a vbm run folder against the simulator's true poses (shared by the tracking tests)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from vbm.geometry.umeyama import umeyama_alignment


def run_ate(run: Path, T_gt: np.ndarray, length_of: str = "all") -> tuple[float, float, np.ndarray, pd.DataFrame]:
    """(ATE RMSE after Sim(3) alignment, path length, posed mask, trajectory table) of ``run``.

    ``length_of="all"`` measures the true path over every frame, ``"posed"`` over the posed
    frames only (what a percentage-of-path bound on a strided run needs).
    """
    df = pd.read_csv(Path(run) / "trajectory.csv")
    ok = df["x"].notna().to_numpy()
    est = df[["x", "y", "z"]].to_numpy()[ok]
    gt = T_gt[df["frame"].to_numpy()[ok], :3, 3]
    R, t, c = umeyama_alignment(est, gt, with_scale=True)
    err = np.linalg.norm((c * (R @ est.T)).T + t - gt, axis=1)
    path = gt if length_of == "posed" else T_gt[:, :3, 3]
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    return float(np.sqrt(np.mean(err ** 2))), length, ok, df
