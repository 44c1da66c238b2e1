"""The result of ``vbm evaluate``: what was matched, aligned and measured (its own module so
that core.py, which computes it, and report.py, which writes it, need not import each other)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vbm.evaluate.alignment import Alignment
from vbm.evaluate.association import Association
from vbm.evaluate.map_accuracy import MapAccuracy
from vbm.evaluate.metrics import APEResult, RPEResult


@dataclass
class EvaluationResult:
    """Everything ``vbm evaluate`` computed, in metres / degrees, and where it was written."""

    estimate_path: Path
    ground_truth_path: Path
    out_dir: Path
    association: Association
    alignment: Alignment
    ape: APEResult
    rpe: list[RPEResult]
    est_times: np.ndarray          # [M] matched estimate times (s, with t_offset applied)
    gt_times: np.ndarray           # [M]
    est_frames: np.ndarray | None  # [M] video frame of each matched estimate pose, if known
    gt_positions: np.ndarray       # [M,3]
    est_positions: np.ndarray      # [M,3] aligned
    step_trans_m: np.ndarray       # [M] RPE translation from the previous matched pose (NaN first)
    step_rot_deg: np.ndarray       # [M]
    maps: list[MapAccuracy] = field(default_factory=list)
    reference_surface: Path | None = None
    files: dict[str, Path] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def scale_error_pct(self) -> float:
        """How much larger the estimate is than the truth, in % ((1/s − 1)·100 for dst ≈ s·src)."""
        return (1.0 / self.alignment.scale - 1.0) * 100.0

    def summary(self) -> dict[str, dict[str, float]]:
        """APE statistics by row (x, y, z, radius in m; rotation_deg in deg)."""
        return self.ape.summary()

    def alignment_json(self) -> dict[str, Any]:
        """alignment.json: the transform, how it was fitted and with which poses."""
        al = self.alignment
        used = al.used
        d = al.to_dict()
        d.update({
            "direction": "ground_truth ≈ scale * R @ estimate + t",
            "scale_error_pct": self.scale_error_pct,
            "used_timestamps": {"first": float(self.est_times[used].min()) if len(used) else None,
                                "last": float(self.est_times[used].max()) if len(used) else None},
            "used_indices": used.tolist() if len(used) <= 100000 else None,
            "association": {"matched": self.association.n_matched, "estimate_poses": self.association.n_est,
                            "ground_truth_poses": self.association.n_gt,
                            "t_max_diff": self.association.t_max_diff, "t_offset": self.association.t_offset,
                            "unmatched": self.association.unmatched},
            "estimate": str(self.estimate_path), "ground_truth": str(self.ground_truth_path),
        })
        return d
