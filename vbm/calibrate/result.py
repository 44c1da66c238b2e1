"""The result of ``vbm calibrate`` (its own module, so that pipeline.py, which computes it, and
report.py, which writes it, need not import each other)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vbm.calibrate.board import Board
from vbm.calibrate.detection import Detections, View
from vbm.calibrate.fit_central import Fit
from vbm.calibrate.model_choice import ModelChoice
from vbm.calibrate.stereo import StereoFit


@dataclass
class CalibrationResult:
    """What ``calibrate`` found: the camera (or rig), the fit, why this model, and the evidence."""

    camera: Any                        # vbm.camera.CameraModel (the left one for a rig)
    fit: Fit
    model: str
    reason: str
    board: Board
    detections: Detections
    image_size: tuple[int, int]
    calibration: dict[str, Any]        # the camera.yaml ``calibration:`` block
    choice: ModelChoice | None = None
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    air_fit: Fit | None = None
    stereo: StereoFit | None = None
    rig: Any = None                    # vbm.camera.StereoRig
    right_fit: Fit | None = None
    right_detections: Detections | None = None
    output: Path | None = None
    report_dir: Path | None = None

    @property
    def views(self) -> list[View]:
        return self.detections.views

    @property
    def rms(self) -> float:
        return self.fit.rms
