"""The map's frame: the markers' metric frame (from alignment.json or a Sim(3) fitted to markers.csv), or the run's.

``alignment.json`` (written by ``vbm evaluate``) holds ``matrix``: ground truth ≈ S · estimate.
With ``markers.csv`` the same fit is made here by ``vbm.evaluate.evaluate`` without writing a
report, so the two routes give the same transform for the same inputs.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vbm.errors import ConfigError, InputError


@dataclass
class MapFrame:
    """map = S · run (4×4 Sim(3)); ``name`` is "markers" or "run"; ``metric`` if lengths are metres."""

    S: np.ndarray
    name: str
    metric: bool
    source: str

    @property
    def scale(self) -> float:
        return float(np.cbrt(np.linalg.det(self.S[:3, :3])))

    def apply(self, P: np.ndarray) -> np.ndarray:
        return np.asarray(P, float) @ self.S[:3, :3].T + self.S[:3, 3]

    def describe(self) -> str:
        if self.name == "markers":
            return f"the markers' metric frame (metres; {self.source})"
        unit = "metres" if self.metric else "the run's arbitrary monocular scale (not metres)"
        return f"the run's frame (first keyframe's camera, {unit})"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "metric": self.metric, "source": self.source, "scale": self.scale,
                "S_map_from_run": self.S.tolist(), "description": self.describe()}


def frame_from_alignment(path: str | Path) -> MapFrame:
    """The Sim(3) of a ``vbm evaluate`` alignment.json."""
    p = Path(path)
    if not p.is_file():
        raise InputError("alignment file not found (expected REPORT/alignment.json of vbm evaluate)", path=p,
                         field="align")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"not valid JSON ({err.msg}, line {err.lineno})", path=p, field="align") from None
    M = d.get("matrix") if isinstance(d, dict) else None
    try:
        S = np.asarray(M, float).reshape(4, 4)
    except (TypeError, ValueError):
        raise InputError("expected 'matrix': a 4×4 Sim(3) (as vbm evaluate writes)", path=p, field="matrix") from None
    if not np.all(np.isfinite(S)) or abs(np.linalg.det(S[:3, :3])) < 1e-18:
        raise InputError("the alignment matrix is not a valid Sim(3)", path=p, field="matrix")
    return MapFrame(S, "markers", True, f"alignment {p.name}, {d.get('method', 'sim3')}")


def frame_from_markers(run_dir: str | Path, markers: str | Path, cfg: dict[str, Any] | None = None) -> MapFrame:
    """Fit the run's trajectory to the marker poses (as ``vbm evaluate`` does) and return that frame."""
    from vbm.evaluate import evaluate

    cfg = cfg or {}
    res = evaluate(run_dir, markers, None, align=str(cfg.get("method", "sim3")),
                   t_max_diff=float(cfg.get("t_max_diff", 0.02)), plots=False)
    return MapFrame(res.alignment.matrix(), "markers",  True,
                    f"{res.alignment.method} fit to {Path(markers).name} on {len(res.alignment.used)} poses")


def resolve_frame(run_dir: str | Path, run_metric: bool, align: str | Path | None = None,
                  markers: str | Path | None = None, cfg: dict[str, Any] | None = None) -> MapFrame:
    """The frame for ``vbm map``'s options (``align`` and ``markers`` exclude each other)."""
    if align is not None and markers is not None:
        raise ConfigError("give either --align or --markers, not both", field="align")
    if align is not None:
        return frame_from_alignment(align)
    if markers is not None:
        return frame_from_markers(run_dir, markers, cfg)
    return MapFrame(np.eye(4), "run", bool(run_metric), "no alignment given")
