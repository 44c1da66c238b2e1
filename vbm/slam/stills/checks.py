"""The stills mode's checks on the mapper's models: a wrong map is worse than a frame without a pose.

The stills where a model's scale collapsed (closer to the floor and nearer each other by the same
large factor) are cut out of it, or the model is refused where that is most of it
(``repair_collapse``); and of two models that contradict each other on stills both registered, the
one explaining fewer of their verified matches is refused (``refuse_conflicting_models``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vbm.slam.stills.features import StillsFeatures
from vbm.slam.stills.mapping import median_depth, registered_poses
from vbm.slam.stills.matching import still_name


def overlap_misfit(Ta: np.ndarray, Tb: np.ndarray) -> float:
    """How far two models disagree on the stills both registered (camera-to-world ``Ta``, ``Tb``
    [n,4,4], in time order): the RMS residual of the best Sim(3) b -> a, in units of model a's
    median step between consecutive shared stills.

    Each camera contributes its centre and two points one step ahead along its optical and x axes,
    so that the alignment is defined (orientations too) on a straight run of stills, where centres
    alone leave a rotation about the line free.
    """
    from vbm.geometry.umeyama import umeyama_alignment

    def pts(T: np.ndarray) -> tuple[np.ndarray, float]:
        C = T[:, :3, 3]
        d = float(np.median(np.linalg.norm(np.diff(C, axis=0), axis=1)))
        d = d if d > 1e-12 else max(float(np.sqrt(np.mean(np.sum((C - C.mean(0)) ** 2, 1)))), 1e-12)
        return np.concatenate([C, C + d * T[:, :3, 2], C + d * T[:, :3, 0]]), d
    Xa, da = pts(Ta)
    Xb, _ = pts(Tb)
    R, t, sc = umeyama_alignment(Xb, Xa, with_scale=True)
    return float(np.sqrt(np.mean(np.sum(((sc * (R @ Xb.T)).T + t - Xa) ** 2, 1)))) / da


def pose_consistency(T: dict[int, np.ndarray], stills: list[StillsFeatures],
                     pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], fe: Any, f: float,
                     max_px: float, among: set[int]) -> float:
    """Fraction of the verified pairs' inlier matches among the stills ``among`` that a model's
    relative poses explain: Sampson distance (Hartley & Zisserman eq. 11.9) under E = [t]x R below
    ``max_px`` (f px per normalised unit). A model whose poses are wrong (a wrong homography
    decomposition grown by PnP, a collapse of the scale) no longer explains matches it was built on."""
    ok = tot = 0
    for (i, j), (ia, ib) in pair_inliers.items():
        if i not in among or j not in among or i not in T or j not in T:
            continue
        rel = np.linalg.inv(T[j]) @ T[i]                # cam_j from cam_i
        tn = rel[:3, 3] / max(np.linalg.norm(rel[:3, 3]), 1e-12)
        E = np.array([[0, -tn[2], tn[1]], [tn[2], 0, -tn[0]], [-tn[1], tn[0], 0]]) @ rel[:3, :3]
        x1 = np.c_[fe.normalize(stills[i].px[ia]), np.ones(len(ia))]
        x2 = np.c_[fe.normalize(stills[j].px[ib]), np.ones(len(ib))]
        l2, l1 = x1 @ E.T, x2 @ E
        d = np.abs(np.sum(x2 * l2, 1)) / np.sqrt(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2 + 1e-30)
        ok += int(np.sum(d * f < max_px))
        tot += len(d)
    return ok / tot if tot else float("nan")


def refuse_conflicting_models(poses: list[dict[int, np.ndarray]], stills: list[StillsFeatures],
                              pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], fe: Any, f: float,
                              cfg: dict[str, Any]) -> tuple[list[int], list[dict[str, Any]], list[dict[str, Any]]]:
    """Drop every model that contradicts another on the stills both registered.

    COLMAP's mapper starts a new model where the last one stopped and lets it re-register up to
    ``max_model_overlap`` (20) stills of earlier models. Two models of the same stills must agree up
    to a Sim(3); where they do not (``overlap_misfit`` above ``max_overlap_misfit`` steps), one is
    wrong, and the one whose poses explain fewer of the shared stills' verified matches
    (``pose_consistency``) is refused whole: its stills stay unposed (a wrong map is worse than a
    frame without a pose). ``poses``: per model {still: camera-to-world [4,4]}, largest first.
    Returns (the models kept, by index, in order; every overlap checked; the models refused).
    """
    alive = list(range(len(poses)))
    overlaps, refused = [], []
    max_mis = float(cfg["max_overlap_misfit"])
    err = float(cfg["verify_max_error_px"])
    while True:
        worst = None
        for x, a in enumerate(alive):
            for b in alive[x + 1:]:
                shared = sorted(set(poses[a]) & set(poses[b]))
                if len(shared) < 3:
                    continue
                try:
                    mis = overlap_misfit(np.array([poses[a][k] for k in shared]), np.array([poses[b][k] for k in shared]))
                except Exception:                 # a degenerate set (every shared camera at one place in a model)
                    mis = float("inf")
                rec = {"models": [len(poses[a]), len(poses[b])], "shared": len(shared), "misfit_steps": round(mis, 3)}
                if rec not in overlaps:
                    overlaps.append(rec)
                if mis > max_mis and (worst is None or mis > worst[0]):
                    worst = (mis, a, b, set(shared))
        if worst is None:
            break
        mis, a, b, shared = worst
        ca, cb = (pose_consistency(poses[m], stills, pair_inliers, fe, f, err, shared) for m in (a, b))
        lose = b if not (cb > ca) else a          # a tie keeps the larger model (COLMAP's first)
        alive.remove(lose)
        refused.append({"stills": len(poses[lose]), "misfit_steps": round(mis, 3), "overlap": len(shared),
                        "consistency": round(cb if lose == b else ca, 3),
                        "consistency_kept": round(ca if lose == b else cb, 3)})
    return alive, overlaps, refused


def collapsed_stills(rec: Any, cfg: dict[str, Any]) -> tuple[list[int], list[int], dict[int, tuple[float, float]]]:
    """Registered images of ``rec`` where the model's scale has collapsed: (their image ids; the
    ids of images at a scale as much above the model's median, which means most of the model
    collapsed; per image (depth ratio, step ratio)).

    Monocular SfM fixes its scale only through the scene it has triangulated; grown by PnP on few
    inliers (15-29 on the pool proxy at 0.5 Hz) from a weak pair, a model can drift into a smaller
    copy of itself: the stills it adds keep their baselines in proportion to the floor they see,
    but both shrink together (seed 1, ``--stride 2``: 12 of a 27-still model at 0.03-0.21 of its
    median camera-to-point depth and 0.02-0.18 of its median step; its ATE 88 cm, the 15 other
    stills alone 1.0 cm). The model is self-consistent there (its reprojection errors and the
    Sampson errors of the verified matches stay small), so the evidence is the scale itself: a
    still whose median depth (over the points it observes) is below ``collapse_ratio`` of the
    model's median AND whose step to its nearer neighbour in time (of the stills the model
    registered) is below ``collapse_ratio`` of the model's median step. Either alone is a diver
    descending to the floor or stopping; both at once (closer and slower by the same factor) is
    the signature of a shrinking scale. On the proxy the correct models' stills never fall below
    0.43 (depth) where the collapsed ones are all below 0.22. Where most of a model collapsed, its
    medians are the collapsed scale and the stills it registered first stand out above it by as
    much (depth and step above 1 / ``collapse_ratio`` of the medians)."""
    c = float(cfg["collapse_ratio"])
    ims = sorted((rec.image(i) for i in rec.reg_image_ids()), key=lambda im: im.name)
    if len(ims) < 3 or c <= 0:
        return [], [], {}
    d = np.array([median_depth(rec, im) for im in ims])
    C = np.array([im.projection_center() for im in ims])
    steps = np.linalg.norm(np.diff(C, axis=0), axis=1)
    near = np.minimum(np.r_[np.inf, steps], np.r_[steps, np.inf])
    d_med, s_med = float(np.nanmedian(d)), float(np.median(steps))
    if not (d_med > 0 and s_med > 0):
        return [], [], {}
    rd, rs = d / d_med, near / s_med
    low = [int(im.image_id) for im, a, b in zip(ims, rd, rs) if a < c and b < c]
    high = [int(im.image_id) for im, a, b in zip(ims, rd, rs) if a * c > 1 and b * c > 1]
    return low, high, {int(im.image_id): (float(a), float(b)) for im, a, b in zip(ims, rd, rs)}


def repair_collapse(rec: Any, cfg: dict[str, Any]) -> tuple[Any, dict[str, Any] | None]:
    """``rec`` with its collapsed stills (``collapsed_stills``) taken out, or None when they are
    most of it (then the model as a whole is refused; its stills stay unposed): (the model or None,
    a record for run.json, None where nothing collapsed). The stills left are bundle-adjusted again
    (pycolmap's global BA, intrinsics fixed) once the collapsed ones' observations are gone."""
    from vbm._pycolmap import pycolmap
    bad, high, ratios = collapsed_stills(rec, cfg)
    if not bad and not high:
        return rec, None
    n = rec.num_reg_images()
    info = {"stills": n, "collapsed": len(bad) if not high else n - len(high)}
    if bad:
        info.update({"min_depth_ratio": round(min(ratios[i][0] for i in bad), 3),
                     "min_step_ratio": round(min(ratios[i][1] for i in bad), 3)})
    if high or n - len(bad) < max(int(cfg["min_model_size"]), n - n // 2):
        info["action"] = "refused"
        return None, info
    m = pycolmap.Reconstruction(rec)
    for iid in bad:
        m.deregister_frame(m.image(iid).frame_id)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    ba.print_summary = False
    pycolmap.bundle_adjustment(m, ba)
    info["action"] = "cut"
    return m, info


def check_models(models: list[Any], stills: list[StillsFeatures],
                 pair_inliers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]], cam: Any, fe: Any,
                 cfg: dict[str, Any]) -> tuple[list[Any], dict[str, Any]]:
    """The mapper's reconstructions (largest first) that pass the checks: each one's collapsed
    stills cut out or the model refused (``repair_collapse``), then models contradicting another on
    shared stills refused (``refuse_conflicting_models``). Returns (the models kept, largest first;
    run.json's record of the checks)."""
    by_name = {still_name(s.index): k for k, s in enumerate(stills)}
    collapses = []
    fixed = []
    for r in models:
        m, rec = repair_collapse(r, cfg)
        if rec is not None:
            collapses.append(rec)
        if m is not None:
            fixed.append(m)
    models = sorted(fixed, key=lambda r: -r.num_reg_images())
    kept, overlaps, refused = refuse_conflicting_models([registered_poses(r, by_name) for r in models], stills, pair_inliers,
                                                        fe, cam.fx, cfg)
    return [models[m] for m in kept], {"scale_collapses": collapses, "model_overlaps": overlaps,
                                       "models_refused": refused}

