"""``--model auto``: choose the camera model by held-out reprojection error.

Training RMS always falls as parameters are added, so it cannot choose. Here the views are
split into k folds (leave-images-out cross-validation); each model is fitted without a fold
and judged on the fold's images, whose board pose alone is re-estimated with the fitted
intrinsics (the camera itself is not refitted). A more complex model must beat a simpler one
by a margin (``min_improvement``) to be chosen.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from vbm.calibrate.detection import View
from vbm.calibrate.fit_central import Fit
from vbm.errors import DataError, VbmError


@dataclass
class ModelScore:
    """Training RMS (all views) and held-out RMS (cross-validated), px; ``error`` if a fit failed."""

    model: str
    train_rms: float = float("nan")
    heldout_rms: float = float("nan")
    n_heldout_points: int = 0
    error: str = ""


@dataclass
class ModelChoice:
    model: str
    reason: str
    scores: list[ModelScore] = field(default_factory=list)
    folds: int = 0

    def table(self) -> list[dict[str, object]]:
        return [{"model": s.model, "train_rms_px": s.train_rms, "heldout_rms_px": s.heldout_rms,
                 "heldout_points": s.n_heldout_points, "error": s.error} for s in self.scores]


def fold_indices(n: int, folds: int, order: np.ndarray | None = None) -> list[np.ndarray]:
    """k folds of view indices; leave-one-out when there are fewer views than folds.

    Without ``order``: interleaved (view i in fold i mod k). With ``order`` (the views sorted by
    board distance): contiguous blocks of it, so each fold holds out a range of distances that the
    training views do not cover — the test of a model's extrapolation in depth, which is where
    absorbing refraction into lens distortion fails.
    """
    k = max(2, min(folds, n))
    if order is None:
        return [np.arange(j, n, k) for j in range(k)]
    return [np.asarray(b, dtype=int) for b in np.array_split(np.asarray(order), k)]


def choose_model(views: list[View], candidates: list[str], fit: Callable[[str, list[View]], Fit],
                 heldout: Callable[[Fit, View], np.ndarray], folds: int = 5, min_improvement: float = 0.03,
                 complexity: list[str] | None = None, progress: Callable[[str], None] | None = None,
                 distances: np.ndarray | None = None, preferred: str | None = None,
                 fold_fit: Callable[[str, list[View]], Fit] | None = None,
                 workers: int = 1) -> tuple[ModelChoice, dict[str, Fit]]:
    """Cross-validate every candidate; returns the choice and the full-data fits (by model).

    ``fit(model, views) -> Fit``; ``heldout(fit, view) -> residuals [n,2]`` after re-estimating the
    view's pose with ``fit``'s camera. ``distances`` (board distance per view, m) makes the folds
    distance blocks (see ``fold_indices``) instead of interleaved. ``preferred`` wins ties: when it
    is within ``min_improvement`` of the best held-out error it is chosen over simpler models
    (under water: flatport, the physically right model, which also holds beyond the boards' distances).
    ``fold_fit`` fits the folds (default ``fit``): the same fit without what only the final result
    needs (parameter standard deviations). ``workers`` threads cross-validate candidates at once.
    """
    if len(views) < 4:
        raise DataError(f"--model auto needs at least 4 views to hold some out, got {len(views)}; "
                        "name a model with --model", field="model")
    complexity = complexity or list(candidates)
    order = {m: i for i, m in enumerate(complexity)}
    by_dist = None if distances is None else np.argsort(np.asarray(distances, float), kind="stable")
    splits = fold_indices(len(views), folds, by_dist)
    def score(model: str) -> tuple[ModelScore, Fit | None]:
        if progress:
            progress(model)
        s = ModelScore(model)
        full = None
        try:
            full = fit(model, views)
            s.train_rms = full.rms
            sq: list[np.ndarray] = []
            for test in splits:
                mask = np.ones(len(views), bool)
                mask[test] = False
                f = (fold_fit or fit)(model, [v for v, m in zip(views, mask) if m])
                for i in test:
                    r = heldout(f, views[i])
                    sq.append(np.sum(r ** 2, axis=1))
            allsq = np.concatenate(sq)
            allsq = np.where(np.isfinite(allsq), allsq, 1e6)
            s.heldout_rms = float(np.sqrt(np.mean(allsq)))
            s.n_heldout_points = int(len(allsq))
        except (VbmError, np.linalg.LinAlgError, ValueError) as err:
            s.error = str(err).splitlines()[0] if str(err) else type(err).__name__
        except Exception as err:  # cv2.error from a degenerate fold: the model is skipped, not the run
            if type(err).__name__ != "error":
                raise
            s.error = str(err).strip().splitlines()[-1]
        return s, full

    # The candidates are independent: with ``workers`` > 1 they are cross-validated in threads
    # (OpenCV's calibration releases the GIL), the results kept in the candidates' order.
    if workers > 1 and len(candidates) > 1:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(max_workers=int(workers)) as pool:
            results = list(pool.map(score, candidates))
    else:
        results = [score(m) for m in candidates]
    scores: list[ModelScore] = [s for s, _ in results]
    fits: dict[str, Fit] = {s.model: f for s, f in results if f is not None}
    ok = [s for s in scores if not s.error and np.isfinite(s.heldout_rms)]
    if not ok:
        raise DataError("no camera model could be fitted: " + "; ".join(f"{s.model}: {s.error}" for s in scores),
                        field="model")
    best = min(ok, key=lambda s: s.heldout_rms)
    # The simplest model within min_improvement of the best held-out error wins.
    good = [s for s in ok if s.heldout_rms <= best.heldout_rms * (1 + min_improvement)]
    chosen = min(good, key=lambda s: order.get(s.model, len(order)))
    tie_break = ""
    if preferred is not None and any(s.model == preferred for s in good) and chosen.model != preferred:
        simplest = chosen
        chosen = next(s for s in good if s.model == preferred)
        tie_break = (f"; {preferred} is preferred because it is within {100 * min_improvement:g}% of the best "
                     f"held-out error (simplest such model: {simplest.model} {simplest.heldout_rms:.3f} px) "
                     "and models the refraction, so it also holds away from the boards' distances")
    others = ", ".join(f"{s.model} {s.heldout_rms:.3f}" for s in sorted(ok, key=lambda s: s.heldout_rms)
                       if s is not chosen)
    how = "distance-block" if distances is not None else "interleaved"
    lead = "lowest held-out reprojection error" if chosen is best else "held-out reprojection error"
    reason = (f"{lead} over {len(splits)} {how} leave-images-out folds: "
              f"{chosen.model} {chosen.heldout_rms:.3f} px (training {chosen.train_rms:.3f} px)")
    reason += tie_break
    if chosen is not best and not tie_break:
        reason += (f"; {best.model} was {100 * (1 - best.heldout_rms / chosen.heldout_rms):.1f}% lower, "
                   f"under the {100 * min_improvement:g}% a more complex model must gain")
    if others:
        reason += f"; others (held-out px): {others}"
    lower_train = [s for s in ok if s.train_rms < chosen.train_rms - 1e-9 and s is not chosen
                   and s.heldout_rms >= chosen.heldout_rms]
    if lower_train:
        reason += (f"; {', '.join(s.model for s in lower_train)} fit the training images better but did worse "
                   "on held-out images")
    failed = [s for s in scores if s.error]
    if failed:
        reason += "; failed: " + ", ".join(f"{s.model} ({s.error})" for s in failed)
    return ModelChoice(chosen.model, reason, scores, len(splits)), fits
