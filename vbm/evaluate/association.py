"""Timestamp association of an estimate with a ground truth, as evo's ``associate_trajectories``.

Each pose of the shorter trajectory is paired with the nearest-in-time pose of the longer
one if they are at most ``t_max_diff`` apart (evo's ``matching_time_indices``, vectorised with
one ``searchsorted``). ``t_offset`` is added to the estimate's timestamps first (evo's
``offset_2`` with the reference as the first trajectory). The result also says why the other
poses found no partner and, when none matched, what the two clocks suggest (units, offset).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vbm.errors import DataError


@dataclass
class Association:
    """Matched index pairs into the estimate and the ground truth, and why the rest did not match."""

    est_idx: np.ndarray          # [M] indices into the estimate's timestamps
    gt_idx: np.ndarray           # [M] indices into the ground truth's timestamps
    n_est: int
    n_gt: int
    t_max_diff: float
    t_offset: float
    unmatched: dict[str, int] = field(default_factory=dict)  # reason -> count (of the shorter side)
    shorter: str = "estimate"    # which side's poses were each looked up in the other
    est_unposed: int = 0         # estimate frames without a pose (not in n_est), when the file says so
    est_other_maps: int = 0      # estimate poses of maps other than the main one (own world frames), left out
    by_frame: bool = False       # paired by frame number (KITTI ground truth without timestamps)

    @property
    def n_matched(self) -> int:
        return int(len(self.est_idx))

    def describe(self) -> str:
        """One sentence: how many poses matched and why the others did not."""
        how = ("by frame number" if self.by_frame else
               f"t_max_diff {self.t_max_diff:g} s, t_offset {self.t_offset:g} s")
        s = (f"matched {self.n_matched} of {self.n_est} estimate poses with {self.n_gt} ground-truth "
             f"poses ({how})")
        reasons = [f"{n} {why}" for why, n in self.unmatched.items() if n]
        if reasons:
            s += f"; {self.shorter} poses without a partner: " + ", ".join(reasons)
        # distinct estimate poses used (bincount: O(N), np.unique sorts a million pairs)
        unpaired = self.n_est - int(np.count_nonzero(np.bincount(self.est_idx, minlength=self.n_est)))
        if self.shorter != "estimate" and unpaired:
            s += f"; {unpaired} estimate poses have no ground-truth pose within t_max_diff"
        if self.est_unposed:
            s += f"; {self.est_unposed} estimate frames had no pose"
        if self.est_other_maps:
            s += (f"; {self.est_other_maps} estimate poses of other maps (segment ≠ 0, their own world frames) "
                  "were left out")
        return s


def _nearest_within(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float
                    ) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """evo's matching_time_indices for sorted ``stamps_2``: (idx_1, idx_2, reasons for the rest)."""
    n2 = len(stamps_2)
    lo, hi = stamps_2[0] - max_diff, stamps_2[-1] + max_diff
    before = stamps_1 < lo
    after = stamps_1 > hi
    idx2 = np.searchsorted(stamps_2, stamps_1, side="right")
    idx2 = np.minimum(idx2, n2 - 1)
    diff_ub = stamps_2[idx2] - stamps_1
    prev = np.maximum(idx2 - 1, 0)
    diff_lb = np.where(idx2 > 0, stamps_1 - stamps_2[prev], np.inf)
    # same branch order as evo: the upper neighbour wins only when strictly closer
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = (take_ub | take_lb) & ~before & ~after
    best = np.where(take_ub, idx2, idx2 - 1)
    idx1 = np.flatnonzero(ok)
    reasons = {
        "before the other trajectory starts": int(np.count_nonzero(before)),
        "after the other trajectory ends": int(np.count_nonzero(after)),
        "in a gap (nearest pose further than t_max_diff)": int(np.count_nonzero(~ok & ~before & ~after)),
    }
    return idx1, best[ok].astype(np.int64), reasons


def match_timestamps(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = 0.01,
                     offset_2: float = 0.0) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Indices (i1, i2) with |stamps_1[i1] - (stamps_2[i2] + offset_2)| <= max_diff, nearest first.

    Same pairs as ``evo.core.sync.matching_time_indices``; unsorted ``stamps_2`` are sorted
    first (evo falls back to a linear scan there; the nearest neighbour is the same).
    """
    s1 = np.asarray(stamps_1, dtype=float)
    s2 = np.asarray(stamps_2, dtype=float) + offset_2
    if len(s1) == 0 or len(s2) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), {}
    if np.all(np.diff(s2) >= 0):
        return _nearest_within(s1, s2, max_diff)
    order = np.argsort(s2, kind="stable")
    i1, j, reasons = _nearest_within(s1, s2[order], max_diff)
    return i1, order[j], reasons


def associate(est_stamps: np.ndarray, gt_stamps: np.ndarray, t_max_diff: float = 0.02,
              t_offset: float = 0.0, est_name: str = "estimate", gt_name: str = "ground truth"
              ) -> Association:
    """Pair estimate and ground-truth poses by time as evo does; DataError with a hint if none pair.

    As in evo, the shorter trajectory is walked and each of its poses looks up the nearest
    pose of the longer one, so none of the shorter one's poses is lost.
    """
    est = np.asarray(est_stamps, dtype=float)
    gt = np.asarray(gt_stamps, dtype=float)
    if t_max_diff < 0 or not np.isfinite(t_max_diff):
        raise DataError(f"t_max_diff must be a non-negative number of seconds, got {t_max_diff}",
                        field="t_max_diff")
    if len(est) == 0:
        raise DataError(f"the {est_name} has no poses", path=est_name)
    if len(gt) == 0:
        raise DataError(f"the {gt_name} has no poses", path=gt_name)
    second_longer = len(est) > len(gt)  # evo: traj_1 = reference, traj_2 = estimate
    if second_longer:
        gi, ei, reasons = match_timestamps(gt, est, t_max_diff, t_offset)
        shorter = "ground-truth"
    else:
        ei, gi, reasons = match_timestamps(est, gt, t_max_diff, -t_offset)
        shorter = "estimate"
    # evo's pair order is that of the shorter trajectory; keep it so metrics match evo's index-for-index
    assoc = Association(est_idx=np.asarray(ei, np.int64), gt_idx=np.asarray(gi, np.int64),
                        n_est=len(est), n_gt=len(gt), t_max_diff=float(t_max_diff),
                        t_offset=float(t_offset), unmatched=reasons, shorter=shorter)
    if assoc.n_matched == 0:
        raise DataError(f"no matching timestamps between the {est_name} and the {gt_name} "
                        f"(t_max_diff {t_max_diff:g} s, t_offset {t_offset:g} s); "
                        + timestamp_hint(est + t_offset, gt, t_max_diff, t_offset), path=est_name,
                        field="timestamp")
    return assoc


def _median_step(s: np.ndarray) -> float:
    d = np.diff(np.sort(s))
    d = d[d > 0]
    return float(np.median(d)) if len(d) else 0.0


def timestamp_hint(est: np.ndarray, gt: np.ndarray, t_max_diff: float, t_offset: float = 0.0) -> str:
    """A guess at why two clocks do not line up: unit mismatch, a constant offset, or too tight a tolerance.

    ``est`` already includes ``t_offset``; a suggested offset is the total to pass instead.
    """
    e0, e1, g0, g1 = float(est.min()), float(est.max()), float(gt.min()), float(gt.max())
    ranges = f"estimate times {e0:.3f}..{e1:.3f} s, ground truth {g0:.3f}..{g1:.3f} s"
    step_e, step_g = _median_step(est), _median_step(gt)
    # Unit mismatch: the typical stamp, the span or the sampling step differ by a power of 1000.
    pairs = {"durations": (g1 - g0, e1 - e0), "sampling steps": (step_g, step_e)}
    if min(abs(g0), abs(e0)) > 10.0 * max(g1 - g0, e1 - e0, 1e-300):
        # epoch-like clocks (far from zero compared to their span): the stamps themselves compare
        pairs["stamps"] = (float(np.median(np.abs(gt))), float(np.median(np.abs(est))))
    for k in (3, 2, 1):
        unit = {1: "milliseconds", 2: "microseconds", 3: "nanoseconds"}[k]
        for what, (g, e) in pairs.items():
            for a, b, name_big in ((g, e, "ground truth"), (e, g, "estimate")):
                if a > 0 and b > 0 and abs(np.log10(a / b) - 3 * k) < 0.5:
                    return (f"{ranges}; the {name_big}'s timestamps look like {unit}, not seconds "
                            f"({what} {a:.3g} vs {b:.3g}) — convert them to seconds (EuRoC files "
                            f"with nanosecond stamps are converted when read as --format euroc)")
    overlap = min(e1, g1) - max(e0, g0)
    if overlap < 0:
        offset = t_offset + (g0 - e0)
        return (f"{ranges}; they do not overlap — if the clocks differ by a constant, try "
                f"--t-offset {offset:.6g} (aligns the starts)")
    step = max(step_e, step_g)
    if step > t_max_diff:
        return (f"{ranges}; they overlap but the poses are {step:.3g} s apart — try "
                f"--t-max-diff {step / 2:.3g}, or a --t-offset")
    return f"{ranges}; they overlap but no pair is within t_max_diff — check --t-offset"
