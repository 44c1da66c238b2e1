"""Aligning an estimated trajectory to ground truth: Sim(3), SE(3), scale only, or none.

The fit is evo's Umeyama (``vbm.geometry.umeyama.umeyama_alignment``) on matched positions,
estimate -> ground truth, over all matched poses, the first N, or a time window (the seed
paper fits its seven parameters on ~150 of ~1000 frames); it is then applied to every pose
the way evo's ``PosePath3D.align`` does: positions p -> s R p + t, orientations R_i -> R R_i.

``sim3_view`` (for placing a *map*, not for scoring a path the evo way) fits the same Sim(3) on
the camera centres and on the points the cameras look at: each centre moved along its optical
axis by the viewing distance. Positions alone leave the roll about a straight survey line to the
few millimetres of lateral noise (a camera rolled by θ and one shifted by θ·h look alike from
altitude h), and a map built from the cameras' orientations is then tilted by that much; the
viewed points carry the orientations with the weight of the lever arm they have on the seabed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vbm.errors import ConfigError, DataError
from vbm.geometry.umeyama import umeyama_alignment

METHODS = ("sim3", "se3", "scale", "none", "sim3_view")


@dataclass
class Alignment:
    """dst ≈ scale · R · src + t, and which matched pairs the fit used."""

    method: str
    R: np.ndarray            # 3×3
    t: np.ndarray            # 3, metres (ground-truth frame)
    scale: float
    used: np.ndarray         # indices into the matched pairs that the fit used
    selection: str = "all"   # how ``used`` was chosen, for the report

    def matrix(self) -> np.ndarray:
        """The 4×4 Sim(3) matrix [[s R, t], [0, 1]]."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """Map points [N,3] (e.g. map.ply) from the estimate's frame into the ground truth's."""
        P = np.asarray(points, dtype=float)
        return self.scale * (P @ self.R.T) + self.t

    def apply_rotations(self, rotations: np.ndarray) -> np.ndarray:
        """Orientations [N,3,3] of camera-to-world poses after alignment: R · R_i."""
        Rs = np.asarray(rotations, dtype=float)
        n = len(Rs)
        # one 3×3 @ 3×3N product instead of N small ones (an order of magnitude faster at 1e6 poses)
        wide = np.ascontiguousarray(Rs.transpose(1, 0, 2)).reshape(3, 3 * n)
        return np.ascontiguousarray((self.R @ wide).reshape(3, n, 3).transpose(1, 0, 2))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields for alignment.json."""
        return {"method": self.method, "R": self.R.tolist(), "t": self.t.tolist(),
                "scale": float(self.scale), "matrix": self.matrix().tolist(),
                "poses_used": int(len(self.used)), "selection": self.selection}


def select_fit_pairs(n_pairs: int, est_times: np.ndarray, frames: int | None = None,
                     time_window: tuple[float, float] | None = None) -> tuple[np.ndarray, str]:
    """Indices of the matched pairs to fit on: all, the first ``frames``, or those in ``time_window``.

    The window is in the estimate's time (s, after ``t_offset``), i.e. the dive video's clock.
    """
    if frames is not None and time_window is not None:
        raise ConfigError("give either align_frames or align_time, not both", field="align_frames")
    if frames is not None:
        if int(frames) < 1:
            raise ConfigError(f"align_frames must be a positive number of poses, got {frames}",
                              field="align_frames")
        n = min(int(frames), n_pairs)
        return np.arange(n), f"first {n} matched poses"
    if time_window is not None:
        t0, t1 = map(float, time_window)
        if not t1 > t0:
            raise ConfigError(f"align_time must be T0:T1 with T1 > T0 (seconds), got {t0:g}:{t1:g}",
                              field="align_time")
        times = np.asarray(est_times, dtype=float)
        idx = np.flatnonzero((times >= t0) & (times <= t1))
        if len(idx) == 0:
            raise DataError(f"no matched poses in the alignment window {t0:g}..{t1:g} s "
                            f"(matched poses span {times.min():.6g}..{times.max():.6g} s)",
                            field="align_time")
        return idx, f"{len(idx)} matched poses in {t0:g}..{t1:g} s"
    return np.arange(n_pairs), f"all {n_pairs} matched poses"


def viewing_distance(positions: np.ndarray, axes: np.ndarray, points: np.ndarray,
                     max_poses: int = 200, min_points: int = 20) -> float | None:
    """Median distance along the optical axis to the map points each camera sees (a cone of
    ±31° about the axis), over up to ``max_poses`` evenly spread poses; None if no pose sees
    ``min_points``. Units of the inputs (the run's for an estimate and its map.ply)."""
    P = np.asarray(points, float)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < min_points:
        return None
    idx = np.unique(np.linspace(0, len(positions) - 1, min(max_poses, len(positions))).round().astype(int))
    found = []
    for c, z in zip(np.asarray(positions, float)[idx], np.asarray(axes, float)[idx]):
        v = P - c
        d = v @ z
        lateral = np.linalg.norm(v - d[:, None] * z, axis=1)
        seen = d[(d > 0) & (lateral < 0.6 * d)]
        if len(seen) >= min_points:
            found.append(np.median(seen))
    return float(np.median(found)) if found else None


def fit_alignment(est_positions: np.ndarray, gt_positions: np.ndarray, method: str = "sim3",
                  used: np.ndarray | None = None, selection: str = "all", *,
                  est_axes: np.ndarray | None = None, gt_axes: np.ndarray | None = None,
                  view_distance: float | None = None) -> Alignment:
    """Fit the alignment taking matched estimate positions [N,3] onto ground-truth ones [N,3].

    ``scale`` corrects only the scale (evo's ``correct_only_scale``: c from the Sim(3) fit,
    no rotation or translation). ``sim3_view`` also needs the optical axes [N,3] (third column
    of each camera-to-world rotation) of both and the estimate's ``view_distance`` (its units;
    ``viewing_distance``). Raises DataError on < 3 pairs or all-equal / collinear positions,
    where the rotation (and scale) are not determined.
    """
    if method not in METHODS:
        raise ConfigError(f"unknown alignment '{method}'; expected one of {', '.join(METHODS)}",
                          field="align")
    est = np.asarray(est_positions, dtype=float)
    gt = np.asarray(gt_positions, dtype=float)
    used = np.arange(len(est)) if used is None else np.asarray(used, dtype=np.int64)
    if method == "none":
        return Alignment("none", np.eye(3), np.zeros(3), 1.0, used, selection)
    src, dst = est[used], gt[used]
    if len(src) < 3:
        raise DataError(f"{method} alignment needs at least 3 matched poses, got {len(src)} "
                        f"({selection})", field="align")
    try:
        R, t, c = umeyama_alignment(src, dst, with_scale=method in ("sim3", "scale", "sim3_view"),
                                    names=("estimated", "ground-truth"))
    except DataError as err:
        raise DataError(f"{method} alignment on {selection}: {err} — the rotation is not "
                        f"determined; use --align none or more/other poses", field="align") from None
    if method == "scale":
        return Alignment("scale", np.eye(3), np.zeros(3), float(c), used, selection)
    if method == "sim3_view":
        if est_axes is None or gt_axes is None or not (view_distance is not None and view_distance > 0):
            raise DataError("sim3_view alignment needs the cameras' orientations and the run's viewing distance "
                            "(its map.ply beside the trajectory)", field="align")
        ea, ga = np.asarray(est_axes, float)[used], np.asarray(gt_axes, float)[used]
        src2 = np.vstack([src, src + float(view_distance) * ea])
        for _ in range(20):   # the ground truth's viewing distance is c × the estimate's: refit until c settles
            c_before = c
            R, t, c = umeyama_alignment(src2, np.vstack([dst, dst + c * float(view_distance) * ga]), with_scale=True,
                                        names=("estimated", "ground-truth"))
            if abs(c - c_before) <= 1e-12 * c:
                break
        selection = f"{selection}, with the points they view at {view_distance:.4g} run units"
    return Alignment(method, R, t, float(c), used, selection)
