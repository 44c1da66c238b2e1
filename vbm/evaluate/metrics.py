"""Absolute and relative pose errors, with exactly evo's definitions, vectorised.

APE (Kümmerle et al. 2009, as ``evo.core.metrics.APE``): translation error e_i = p_est,i - p_gt,i
(signed per axis, and its norm, the "radius"); rotation error = angle of R_est,iᵀ R_gt,i.
RPE (Sturm et al. 2012, as ``evo.core.metrics.RPE``): E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j) for pose pairs
(i, j) j - i = delta frames; and over path-length windows (Zhang & Scaramuzza 2018,
rpg_trajectory_evaluation): pairs whose ground-truth path length between them is d, giving
translation drift in % of d and rotation drift in deg/m.
Statistics follow evo's ``PE.get_statistic``: rmse = sqrt(mean e²), std = population std.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from vbm.errors import DataError

STAT_NAMES = ("max", "min", "mean", "rmse", "std", "median", "n")


def statistics(e: np.ndarray) -> dict[str, float]:
    """max, min, mean, rmse, std, median and n of an error array (evo's formulas); NaN when empty."""
    e = np.asarray(e, dtype=float).ravel()
    if len(e) == 0:
        return {k: (0 if k == "n" else float("nan")) for k in STAT_NAMES}
    return {"max": float(np.max(e)), "min": float(np.min(e)), "mean": float(np.mean(e)),
            "rmse": float(np.sqrt(np.mean(e * e))), "std": float(np.std(e)),
            "median": float(np.median(e)), "n": int(len(e))}


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """Angles (rad, in [0, π]) of rotation matrices [N,3,3], accurate near 0 and π.

    atan2(|vee(R - Rᵀ)|/2, (tr R - 1)/2): the same angle as scipy's rotvec norm used by evo,
    without arccos' loss of precision at small angles.
    """
    R = np.asarray(R, dtype=float)
    cos = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5
    sx = R[..., 2, 1] - R[..., 1, 2]
    sy = R[..., 0, 2] - R[..., 2, 0]
    sz = R[..., 1, 0] - R[..., 0, 1]
    sin = 0.5 * np.sqrt(sx * sx + sy * sy + sz * sz)
    return np.arctan2(sin, cos)


def _mtm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Aᵀ B for stacks of 3×3 matrices [N,3,3] (matmul: ~2× faster than einsum on small stacks)."""
    return np.matmul(np.swapaxes(A, -1, -2), B)


def _mtv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Aᵀ v for stacks of 3×3 matrices [N,3,3] and vectors [N,3]."""
    return np.matmul(v[:, None, :], A)[:, 0]


def _rel_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of Raᵀ Rb per pair, from rotations [N,3,3] (without forming big 4×4 stacks)."""
    return rotation_angles(_mtm(Ra, Rb))


@dataclass
class APEResult:
    """Per-pose absolute errors after alignment: signed xyz (m), radius (m), rotation (deg)."""

    signed: np.ndarray      # [N,3] p_est - p_gt, metres
    radius: np.ndarray      # [N] norm of signed
    rotation_deg: np.ndarray  # [N]

    def summary(self) -> dict[str, dict[str, float]]:
        """Rows x, y, z, radius (m) and rotation_deg (deg) of statistics, DESIGN.md's summary.csv.

        Computed once (medians of a million errors are not free); the arrays are not meant to change.
        """
        if getattr(self, "_summary", None) is None:
            rows = {ax: statistics(self.signed[:, k]) for k, ax in enumerate("xyz")}
            rows["radius"] = statistics(self.radius)
            rows["rotation_deg"] = statistics(self.rotation_deg)
            self._summary = rows
        return {k: dict(v) for k, v in self._summary.items()}


def ape(gt_positions: np.ndarray, gt_rotations: np.ndarray,
        est_positions: np.ndarray, est_rotations: np.ndarray) -> APEResult:
    """APE of aligned, matched poses: translation as evo's ``translation_part``, angle as ``rotation_angle_deg``."""
    signed = np.asarray(est_positions, float) - np.asarray(gt_positions, float)
    radius = np.sqrt(np.einsum("ij,ij->i", signed, signed))
    rot = np.degrees(_rel_angle(np.asarray(est_rotations, float), np.asarray(gt_rotations, float)))
    return APEResult(signed, radius, rot)


@dataclass
class RPEResult:
    """Relative errors of pose pairs (i, j): translation (m, and % of the window), rotation (deg, deg/m)."""

    kind: str               # "frames" (evo: j - i = delta) or "path" (rpg: path length = delta m)
    delta: float            # frames or metres
    i: np.ndarray
    j: np.ndarray
    trans_m: np.ndarray
    rot_deg: np.ndarray
    path_m: np.ndarray      # ground-truth path length between i and j
    label: str = ""
    est_path_m: np.ndarray | None = None  # the aligned estimate's path length between i and j

    @property
    def scale_pct(self) -> np.ndarray:
        """Scale drift per pair: estimate path length / ground-truth path length − 1, in %
        (rpg_trajectory_evaluation's scale error; NaN for zero-length pairs)."""
        if self.est_path_m is None:
            return np.full(len(self.i), np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.path_m > 0, 100.0 * (self.est_path_m / self.path_m - 1.0), np.nan)

    @property
    def trans_pct(self) -> np.ndarray:
        """Translation error in % of the ground-truth path length of each pair (rpg's 'trans. %')."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.path_m > 0, 100.0 * self.trans_m / self.path_m, np.nan)

    @property
    def rot_deg_per_m(self) -> np.ndarray:
        """Rotation error per metre of ground-truth path (deg/m)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.path_m > 0, self.rot_deg / self.path_m, np.nan)

    def summary(self) -> dict[str, dict[str, float]]:
        """Statistics of each quantity (NaN entries, e.g. zero-length pairs, are left out of % and deg/m)."""
        if getattr(self, "_summary", None) is None:
            self._summary = self._compute_summary()
        return {k: dict(v) for k, v in self._summary.items()}

    def _compute_summary(self) -> dict[str, dict[str, float]]:
        out = {"trans_m": statistics(self.trans_m), "rot_deg": statistics(self.rot_deg)}
        tp, rp = self.trans_pct, self.rot_deg_per_m
        out["trans_pct"] = statistics(tp[np.isfinite(tp)])
        out["rot_deg_per_m"] = statistics(rp[np.isfinite(rp)])
        if self.kind == "path":
            sp = self.scale_pct
            out["scale_pct"] = statistics(sp[np.isfinite(sp)])
        return out


def path_lengths(positions: np.ndarray) -> np.ndarray:
    """Accumulated path length [N] from the first position (evo's ``accumulated_distances``)."""
    P = np.asarray(positions, dtype=float)
    steps = np.sqrt(np.sum(np.diff(P, axis=0) ** 2, axis=1))
    return np.concatenate([[0.0], np.cumsum(steps)])


@numba.njit(cache=True)
def _relative_kernel(gp, gR, ep, eR, ii, jj, trans, angle):  # pragma: no cover - compiled
    """Per pair k: |t_E| and angle(R_E) of E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j), without temporaries.

    One pass over the pairs: numpy's batched 3×3 products allocate and loop ~10× slower.
    """
    for k in range(ii.shape[0]):
        i, j = ii[k], jj[k]
        RQ = np.empty((3, 3))
        RP = np.empty((3, 3))
        dq = np.empty(3)
        dp = np.empty(3)
        for a in range(3):
            dq[a] = gp[j, a] - gp[i, a]
            dp[a] = ep[j, a] - ep[i, a]
        tQ = np.zeros(3)
        tP = np.zeros(3)
        for a in range(3):
            for b in range(3):
                sq = 0.0
                sp = 0.0
                for c in range(3):
                    sq += gR[i, c, a] * gR[j, c, b]
                    sp += eR[i, c, a] * eR[j, c, b]
                RQ[a, b] = sq
                RP[a, b] = sp
                tQ[a] += gR[i, b, a] * dq[b]
                tP[a] += eR[i, b, a] * dp[b]
        # E = (RQᵀ RP, RQᵀ (tP − tQ)); only its translation norm and rotation angle are needed
        tn = 0.0
        tr = 0.0
        m = np.empty((3, 3))
        for a in range(3):
            v = 0.0
            for b in range(3):
                v += RQ[b, a] * (tP[b] - tQ[b])
                x = 0.0
                for c in range(3):
                    x += RQ[c, a] * RP[c, b]
                m[a, b] = x
            tn += v * v
            tr += m[a, a]
        sx = m[2, 1] - m[1, 2]
        sy = m[0, 2] - m[2, 0]
        sz = m[1, 0] - m[0, 1]
        trans[k] = np.sqrt(tn)
        angle[k] = np.arctan2(0.5 * np.sqrt(sx * sx + sy * sy + sz * sz), 0.5 * (tr - 1.0))


def _relative_errors(gt_p, gt_R, est_p, est_R, i, j) -> tuple[np.ndarray, np.ndarray]:
    """Translation norm and angle (deg) of E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j), as evo's ``rpe_base``."""
    trans = np.empty(len(i))
    ang = np.empty(len(i))
    _relative_kernel(np.ascontiguousarray(gt_p, dtype=float), np.ascontiguousarray(gt_R, dtype=float),
                     np.ascontiguousarray(est_p, dtype=float), np.ascontiguousarray(est_R, dtype=float),
                     np.ascontiguousarray(i, dtype=np.int64), np.ascontiguousarray(j, dtype=np.int64), trans, ang)
    return trans, np.degrees(ang)


def rpe_frames(gt_positions: np.ndarray, gt_rotations: np.ndarray, est_positions: np.ndarray,
               est_rotations: np.ndarray, delta: int = 1, all_pairs: bool = False) -> RPEResult:
    """evo's RPE with delta in frames: pairs (0, d), (d, 2d), ... or, with ``all_pairs``, (i, i + d)."""
    n = len(gt_positions)
    delta = int(delta)
    if delta < 1:
        raise DataError(f"RPE delta must be at least 1 frame, got {delta}", field="rpe_delta")
    if all_pairs:
        i = np.arange(0, max(n - delta, 0))
    else:
        ids = np.arange(0, n, delta)
        i = ids[:-1]
    j = i + delta
    if len(i) == 0:
        raise DataError(f"RPE with delta {delta} frames needs more than {delta} matched poses, got {n}",
                        field="rpe_delta")
    gp, gR = np.asarray(gt_positions, float), np.asarray(gt_rotations, float)
    trans, rot = _relative_errors(gp, gR, np.asarray(est_positions, float),
                                  np.asarray(est_rotations, float), i, j)
    acc = path_lengths(gp)
    return RPEResult("frames", float(delta), i, j, trans, rot, acc[j] - acc[i],
                     label=f"delta {delta} frame{'s' if delta != 1 else ''}")


def pairs_at_path_length(accum: np.ndarray, dist: float, max_dist_diff: float,
                         starts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For every start i (all poses, or ``starts``), the first j ≥ i whose path length from i is
    nearest to ``dist`` and within ``max_dist_diff`` (rpg_trajectory_evaluation's
    ``compute_comparison_indices_length``)."""
    acc = np.asarray(accum, dtype=float)
    n = len(acc)
    i = np.arange(n) if starts is None else np.asarray(starts, dtype=np.int64)
    target = acc[i] + dist
    k = np.searchsorted(acc, target, side="left")          # first index with acc >= target
    hi = np.minimum(k, n - 1)
    # the last value below the target, taken at its first occurrence (rpg keeps the earliest of ties)
    lo_val = acc[np.maximum(k - 1, 0)]
    lo = np.searchsorted(acc, lo_val, side="left")
    lo = np.maximum(lo, i)
    err_hi = np.where(k < n, np.abs(acc[hi] - target), np.inf)
    err_lo = np.where(k > 0, np.abs(acc[lo] - target), np.inf)
    use_lo = err_lo <= err_hi  # ties go to the earlier index, as rpg's strict "<" scan does
    j = np.where(use_lo, lo, hi)
    err = np.where(use_lo, err_lo, err_hi)
    ok = (err < max_dist_diff) & (j >= i)
    return i[ok], j[ok]


def rpe_path(gt_positions: np.ndarray, gt_rotations: np.ndarray, est_positions: np.ndarray,
             est_rotations: np.ndarray, dist: float, rel_tol: float = 0.1,
             max_pairs: int | None = None, accum: np.ndarray | None = None) -> RPEResult:
    """Relative error over ground-truth path-length windows of ``dist`` metres (rpg style).

    Every matched pose starts a window; its end is the pose whose ground-truth path length
    from the start is nearest to ``dist``, within ``rel_tol · dist``. With ``max_pairs``,
    only that many evenly spaced poses start windows (overlapping windows of a long
    trajectory carry little extra information). ``accum`` = ``path_lengths(gt_positions)``
    if already computed.
    """
    if not dist > 0:
        raise DataError(f"RPE path window must be positive, got {dist} m", field="rpe_windows")
    gp, gR = np.asarray(gt_positions, float), np.asarray(gt_rotations, float)
    acc = path_lengths(gp) if accum is None else np.asarray(accum, float)
    tol = rel_tol * dist
    starts = None
    if max_pairs is not None and max_pairs > 0:
        # only poses with at least dist - tol of path left can start a window (acc is monotone)
        last = int(np.searchsorted(acc, acc[-1] - dist + tol, side="right"))
        if last > max_pairs:
            starts = np.unique(np.linspace(0, last - 1, int(max_pairs)).round().astype(np.int64))
    i, j = pairs_at_path_length(acc, dist, tol, starts)
    trans, rot = _relative_errors(gp, gR, np.asarray(est_positions, float),
                                  np.asarray(est_rotations, float), i, j)
    acc_est = path_lengths(np.asarray(est_positions, float))
    return RPEResult("path", float(dist), i, j, trans, rot, acc[j] - acc[i],
                     label=f"window {dist:.4g} m", est_path_m=acc_est[j] - acc_est[i])
