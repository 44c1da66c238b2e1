"""What RT-3DP tracking hands on: its result, and the snapshot of the tracker that the run
folder is written from (its own module, so outputs.py need not import the tracker)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vbm.stereo.maps import DenseMosaic, ModelMap


@dataclass
class StereoResult:
    """What ``track_stereo`` computed and where it wrote it."""

    out_dir: Path
    frames: np.ndarray            # source frame indices
    timestamps: np.ndarray        # s
    T_wh: np.ndarray              # [N,4,4] rig-centre poses in Σ_W = Σ_H(0) (NaN when lost)
    T_wc: np.ndarray              # [N,4,4] left-camera poses in the first left-camera frame (NaN when lost)
    phi_world: np.ndarray         # [N,4] (x, y, z, ε3) of Σ_H in Σ_W (m, rad)
    fitness: np.ndarray           # [N] best F of each frame
    state: list[str]
    model_frames: list[int]       # frames where a model was made
    depths: list[float]           # ẑ of each model
    timings: dict[str, float]     # seconds per stage, totals
    stopped_early: str | None = None
    files: dict[str, str] = field(default_factory=dict)

    @property
    def ms_per_frame(self) -> float:
        """Wall time per frame of the whole loop (decode included), ms."""
        n = max(len(self.frames), 1)
        return 1e3 * self.timings.get("total", 0.0) / n

    @property
    def steady_ms_per_frame(self) -> float:
        """Wall ms per frame after the first (which also loads the numba kernels and sweeps the depth)."""
        n = max(len(self.frames) - 1, 1)
        return 1e3 * self.timings.get("steady_total", 0.0) / n

    @property
    def cpu_ms_per_frame(self) -> float:
        """Process CPU time per frame (all threads, decode included), ms."""
        n = max(len(self.frames), 1)
        return 1e3 * self.timings.get("cpu", 0.0) / n


@dataclass(frozen=True)
class TrackerSnapshot:
    """The parts of an RT3DPTracker the run folder needs, after the last frame."""

    map: ModelMap                         # every model update's search-model points
    dense: DenseMosaic | None             # the dense 2D mosaic, if built
    T_LH: np.ndarray                      # [4,4] rig centre Σ_H -> left camera
    ga_evaluations: int                   # fitness evaluations of the whole run
    camera_distance_m: float | None       # left-camera distance to the first model's seabed plane
