"""`vbm calibrate`'s pipeline: ``calibrate`` (documented in ``vbm/calibrate/__init__.py``) and the
``Fitter`` it and ``--model auto`` use."""
from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

import vbm
from vbm.calibrate.board import Board, board_from_dict, make_board, parse_length
from vbm.calibrate.detection import Detections, View
from vbm.calibrate.fit_central import CENTRAL_MODELS, Fit, fit_central, pose_central, screen_views
from vbm.calibrate.frames import detect_inputs, expand_inputs
from vbm.calibrate.model_choice import choose_model
from vbm.calibrate.report import quality_warnings, write_report
from vbm.calibrate.result import CalibrationResult
from vbm.calibrate.stereo import calibrate_stereo, pair_views
from vbm.errors import ConfigError

MODELS = ("auto",) + CENTRAL_MODELS + ("flatport",)


def _index(value: str | float | None, presets: dict[str, float], default: str, field_name: str) -> float:
    v = default if value is None else value
    if isinstance(v, str) and v in presets:
        return presets[v]
    try:
        n = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"expected one of {', '.join(presets)} or a refractive index, got '{v}'",
                          field=field_name) from None
    if not 1.0 <= n <= 3.0:
        raise ConfigError(f"expected a refractive index between 1 and 3, got {n:g}", field=field_name)
    return n


def _board(board: Board | dict | str | Path) -> Board:
    if isinstance(board, Board):
        return board
    if isinstance(board, dict):
        return board_from_dict(board)
    from vbm.config import load_yaml
    return board_from_dict(load_yaml(board), path=board)


def _length_mm_default(value: str | float | None, default_m: float) -> float:
    """Glass thickness: a bare number is millimetres (the CLI's unit), else a length with a unit."""
    if value is None:
        return default_m
    if isinstance(value, (int, float)):
        return float(value)
    text = str(value).strip()
    try:
        return float(text) * 1e-3
    except ValueError:
        return parse_length(text, "glass-thickness")


class Fitter:
    """Fits any model on a list of views with one set of options, and scores a held-out view;
    what ``calibrate`` and ``--model auto`` use (and tests/bench on synthetic views)."""

    def __init__(self, board: Board, image_size: tuple[int, int], cfg: dict[str, Any],
                 fix_aspect_ratio: bool = False, housing: Any = None, lens_air: dict[str, Any] | None = None,
                 n_views: int | None = None, air_views: list[View] | None = None, air_fit: Fit | None = None):
        from vbm.calibrate.fit_flatport import HousingSpec
        self.board, self.size, self.cfg = board, image_size, cfg
        self.fix_aspect_ratio = fix_aspect_ratio
        fp = cfg.get("flatport", {})
        self.housing = housing or HousingSpec(float(fp.get("glass_thickness", 0.005)), float(fp.get("n_air", 1.0)),
                                              1.49, 1.34)
        self.lens_air = lens_air
        self.air_views, self.air_fit = air_views, air_fit
        # "joint": lens from the air and water views together; "fixed": lens from the air views only
        self.air_mode = str(fp.get("air_mode", "joint"))
        if self.air_mode not in ("joint", "fixed"):
            raise ConfigError(f"expected joint or fixed, got '{self.air_mode}'", field="flatport.air_mode")
        self.n_views = n_views
        self.full: dict[str, Fit] = {}   # the all-views flat-port fit, whose housing starts the folds' fits

    def fit(self, model: str, views: list[View], reuse: bool = True, with_std: bool = True,
            iterations: int | None = None) -> Fit:
        """Fit ``model`` to ``views``; flat-port fits of cross-validation folds start from the full
        fit. ``with_std=False``: no parameter standard deviations where they cost time (folds);
        ``iterations`` overrides fit.criteria_iterations of central models."""
        crit = self.cfg.get("fit", {})
        if model in CENTRAL_MODELS:
            return fit_central(views, self.board, model, self.size, fix_aspect_ratio=self.fix_aspect_ratio,
                               iterations=int(iterations or crit.get("criteria_iterations", 100)),
                               epsilon=float(crit.get("criteria_epsilon", 1e-12)), with_std=with_std)
        from vbm.calibrate.fit_flatport import fit_flatport
        fp = self.cfg.get("flatport", {})
        d0 = tuple(float(d) for d in fp.get("initial_distances", (0.005, 0.02, 0.05)))
        if reuse and "flatport" in self.full:
            d0 = (float(self.full["flatport"].camera["housing"]["distance"]),)
        joint = self.air_mode == "joint" and self.air_views is not None and self.air_fit is not None
        f = fit_flatport(views, self.board, self.size, self.housing, lens=None if joint else self.lens_air,
                         air_views=self.air_views if joint else None, air_fit=self.air_fit if joint else None,
                         lens_model=str(fp.get("lens_model", "opencv")), fix_aspect_ratio=self.fix_aspect_ratio,
                         initial_distances=d0, max_distance=float(fp.get("max_distance", 0.5)),
                         max_nfev=int(fp.get("max_nfev", 100)), ftol=float(fp.get("ftol", 1e-10)),
                         xtol=float(fp.get("xtol", 1e-10)), loss=str(fp.get("loss", "linear")),
                         init=fit_central(views, self.board, "opencv", self.size,
                                          fix_aspect_ratio=self.fix_aspect_ratio))
        if reuse and "flatport" not in self.full and (self.n_views is None or len(views) == self.n_views):
            self.full["flatport"] = f
        return f

    def heldout(self, f: Fit, view: View) -> np.ndarray:
        """Residuals [n,2] of a view not used by ``f``, after fitting only its board pose."""
        obj = self.board.object_points()[view.ids]
        if f.model == "flatport":
            from vbm.calibrate.fit_flatport import pose_flatport
            return pose_flatport(f.camera, obj, view.corners)[2]
        return pose_central(f.camera, obj, view.corners)[2]


def _screen(det: Detections, brd: Board, cfg: dict[str, Any], notes: list[str]) -> Detections:
    """Remove misdetected views (``fit_central.screen_views``); they join the 'rejected' list."""
    sc = cfg.get("screening", {})
    if not sc.get("enabled", True):
        return det
    factor, min_px = float(sc.get("factor", 3.0)), float(sc.get("min_px", 0.5))
    lf = sc.get("lattice_factor", 2.0)
    spared: list[tuple[str, float, float]] = []
    kept, rejected = screen_views(det.views, brd, det.image_size, factor, min_px, first_rms=det.first_rms,
                                  lattice_factor=None if lf is None else float(lf), kept_notes=spared)
    if spared:
        notes.append(f"robust fit: kept view(s) with RMS > {factor:g} × the median whose own corner grid is "
                     f"regular (lattice fit within {float(lf):g} × the median; motion or rolling shutter?): "
                     + ", ".join(f"{n} ({r:.2f} px, lattice {lr:.2f} px)" for n, r, lr in spared))
    if rejected:
        notes.append(f"robust fit: views dropped as outliers (RMS > {factor:g} × the median and > {min_px:g} px "
                     "in a first opencv fit), model re-fitted without them: "
                     + ", ".join(f"{n} ({r:.2f} px)" for n, r in rejected))
        det.views = kept
        det.rejected = [n for n, _ in rejected]
        det.rejected_rms = {n: r for n, r in rejected}
    return det


def _select_pairs(left: Detections, right: Detections, brd: Board, cfg: dict[str, Any], notes: list[str]) -> None:
    """From video inputs (views with a frame index), keep a spread subset of the frames whose board
    both cameras see (the left views judge spread); image inputs are kept whole."""
    if not any(v.frame is not None for v in left.views):
        return
    from vbm.calibrate.frames import select_spread
    vid = cfg.get("video", {})
    rkeys = {v.key for v in right.views}
    both = [v for v in left.views if v.key in rkeys]
    chosen, sel_notes = select_spread(both, brd, int(vid.get("max_frames", 30)), dict(vid.get("weights", {})),
                                      float(vid.get("min_sharpness_ratio", 0.5)))
    keys = {v.key for v in chosen}
    left.views = [v for v in left.views if v.key in keys]
    right.views = [v for v in right.views if v.key in keys]
    notes.extend(f"stereo video: {n}" for n in sel_notes)


def _pose_for(f: Fit, i: int, flipped: bool, brd: Board) -> tuple[np.ndarray, np.ndarray]:
    """View i's board pose of fit f; for a view whose chessboard numbering was reversed, the pose
    of the same board numbered the other way: p(n-1-k) = (W, H, 0) − p(k), i.e. R·Rz(π), t + R (W, H, 0)."""
    import cv2
    rv, tv = np.asarray(f.rvecs[i], float), np.asarray(f.tvecs[i], float)
    if not flipped:
        return rv, tv
    R = cv2.Rodrigues(rv)[0]
    W, H = (brd.cols - 1) * brd.square, (brd.rows - 1) * brd.square
    R2 = R @ np.diag([-1.0, -1.0, 1.0])
    return cv2.Rodrigues(R2)[0].ravel(), tv + R @ np.array([W, H, 0.0])


def calibrate(inputs: Iterable[str | Path], board: Board | dict | str | Path, model: str = "auto", *,
              fix_aspect_ratio: bool = False, in_air: Iterable[str | Path] | None = None,
              water: str | float | None = None, glass: str | float | None = None,
              glass_thickness: str | float | None = None, right: Iterable[str | Path] | None = None,
              in_air_right: Iterable[str | Path] | None = None, output: str | Path | None = None,
              report_dir: str | Path | None = None, config: dict[str, Any] | None = None,
              progress: Callable[[str], None] | None = None) -> CalibrationResult:
    """Calibrate a camera (or a stereo rig with ``right``); see the module docstring."""
    from vbm.camera import GLASS_INDEX, WATER_INDEX, StereoRig, camera_from_dict
    from vbm.config import load_config, merge

    cfg = merge(load_config("calibrate"), config or {})
    say = progress or (lambda _m: None)
    if model not in MODELS:
        raise ConfigError(f"expected one of {', '.join(MODELS)}, got '{model}'", field="model")
    brd = _board(board)
    inputs = [str(i) for i in inputs]
    right = [str(i) for i in right] if right else None
    in_air = [str(i) for i in in_air] if in_air else None
    fp = cfg.get("flatport", {})
    underwater = model == "flatport" or any(v is not None for v in (water, glass, glass_thickness, in_air))
    from vbm.calibrate.fit_flatport import HousingSpec
    housing = HousingSpec(thickness=_length_mm_default(glass_thickness, float(fp.get("glass_thickness", 0.005))),
                          n_air=float(fp.get("n_air", 1.0)),
                          n_glass=_index(glass, GLASS_INDEX, str(fp.get("glass", "acrylic")), "glass"),
                          n_water=_index(water, WATER_INDEX, str(fp.get("water", "sea")), "water"),
                          free=tuple(fp.get("free", ())))
    if housing.thickness < 0 or housing.thickness > 0.1:
        raise ConfigError(f"expected a glass thickness between 0 and 100 mm, got {housing.thickness * 1e3:g} mm",
                          field="glass-thickness")

    say("searching the images for the board")
    det = detect_inputs(inputs, brd, cfg, select=right is None)
    size = det.image_size
    notes = list(det.notes)
    det = _screen(det, brd, cfg, notes)
    right_det = None
    if right:
        # Detect the right camera now, so that video pairs can be chosen for spread together.
        say("searching the right camera's images for the board")
        right_det = _screen(detect_inputs(right, brd, cfg, select=False), brd, cfg, notes)
        _select_pairs(det, right_det, brd, cfg, notes)

    if right and in_air and not in_air_right:
        raise ConfigError("with --right and --in-air, give the right camera's in-air images too "
                          "(--in-air-right)", field="in-air-right")

    def air_lens(paths: list[str] | None, side: str) -> tuple[Detections | None, Fit | None]:
        """Detections and central lens fit of one camera's in-air images (None without them)."""
        if not paths:
            return None, None
        say(f"calibrating the {side}lens from the in-air images")
        a_det = _screen(detect_inputs(paths, brd, cfg), brd, cfg, notes)
        if a_det.image_size != size:
            raise ConfigError(f"in-air images are {a_det.image_size[0]}x{a_det.image_size[1]}, the water "
                              f"images {size[0]}x{size[1]}: they must come from the same camera setting",
                              field="in-air")
        lens_model = str(fp.get("lens_model", "opencv"))
        a_fit = fit_central(a_det.views, brd, lens_model, size, fix_aspect_ratio=fix_aspect_ratio)
        notes.append(f"{side}lens start from {len(a_fit.view_names)} in-air views: {lens_model}, "
                     f"RMS {a_fit.rms:.3f} px")
        return a_det, a_fit

    air_det, air_fit = air_lens(in_air, "")
    fitter = Fitter(brd, size, cfg, fix_aspect_ratio, housing, air_fit.camera if air_fit else None,
                    n_views=len(det.views), air_views=air_det.views if air_det else None, air_fit=air_fit)
    fit_model, heldout = fitter.fit, fitter.heldout

    choice = None
    mc = cfg.get("model_choice", {})
    if model == "auto":
        candidates = [str(c) for c in mc.get("candidates", ["pinhole", "opencv", "rational", "fisheye"])]
        if underwater and "flatport" not in candidates:
            candidates.append("flatport")
        say(f"choosing the model by held-out error: {', '.join(candidates)}")
        distances = None
        if str(mc.get("folds_by", "distance")) == "distance":
            # board distance per view from a quick central fit (any model orders the views alike)
            f0 = fit_central(det.views, brd, "opencv", size, fix_aspect_ratio=fix_aspect_ratio)
            byname = {n: float(np.linalg.norm(t)) for n, t in zip(f0.view_names, f0.tvecs)}
            distances = np.array([byname.get(v.name, np.nan) for v in det.views])
            distances = np.where(np.isfinite(distances), distances, np.nanmedian(distances))
        choice, fits = choose_model(det.views, candidates, fit_model, heldout, folds=int(mc.get("folds", 5)),
                                    min_improvement=float(mc.get("min_improvement", 0.03)),
                                    complexity=[str(c) for c in mc.get("complexity", [])] or None,
                                    progress=lambda m: say(f"cross-validating {m}"), distances=distances,
                                    fold_fit=lambda m, v: fitter.fit(m, v, with_std=False,
                                                                     iterations=mc.get("fold_iterations")),
                                    workers=int(mc.get("workers", 2)),
                                    preferred="flatport" if underwater and mc.get("prefer_flatport_under_water",
                                                                                  True) else None)
        chosen = choice.model
        fit = fits[chosen]
        reason = choice.reason
    else:
        say(f"fitting the {model} model")
        fit = fit_model(model, det.views)
        chosen = model
        reason = f"as asked (--model {model})"
    notes.extend(fit.notes)
    camera = camera_from_dict(fit.camera)
    warnings = quality_warnings(fit, det.views, size, cfg.get("report", {}))

    calibration: dict[str, Any] = {
        "rms_px": float(fit.rms),
        "images_used": len(fit.view_names),
        "images": [str(n) for n in fit.view_names],
        "board": brd.to_dict(),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "vbm_version": vbm.__version__,
        "model_reason": reason,
        "board_not_found": [str(n) for n in det.not_found],
        "views_rejected": [str(n) for n in det.rejected],
        "views_failed_verification": [str(n) for n, _ in det.failed_verification],
        "detectors": {str(k): int(v) for k, v in det.detectors.items()},
        "std": {k: float(v) for k, v in fit.std.items()},
        "fix_aspect_ratio": bool(fix_aspect_ratio),
    }
    if air_fit is not None:
        calibration["in_air"] = {"rms_px": float(air_fit.rms), "images_used": len(air_fit.view_names)}

    stereo = rig = right_fit = None
    if right:
        say("calibrating the right camera")
        lkeys = {v.name: v.key for v in det.views}
        rkeys = {v.name: v.key for v in right_det.views}
        pairs = pair_views(det.views, right_det.views, lkeys, rkeys, brd)
        r_air_det, r_air_fit = air_lens([str(i) for i in in_air_right] if in_air_right else None, "right ")
        right_fitter = Fitter(brd, size, cfg, fix_aspect_ratio, housing,
                              r_air_fit.camera if r_air_fit else None, n_views=len(right_det.views),
                              air_views=r_air_det.views if r_air_det else None, air_fit=r_air_fit)
        right_fit = right_fitter.fit(chosen, right_det.views, reuse=False)
        li = {n: i for i, n in enumerate(fit.view_names)}
        ri = {n: i for i, n in enumerate(right_fit.view_names)}
        pairs = [(a, b) for a, b in pairs if a.name in li and b.name in ri]
        # Views whose numbering pair_views reversed: the right camera's pose of the board turns by 180°.
        flipped = {b.name for a, b in pairs
                   if not np.array_equal(b.corners, right_det.views[[v.name for v in right_det.views].index(b.name)].corners)}
        say(f"fitting the rig on {len(pairs)} pairs")
        stereo = calibrate_stereo(pairs, brd, fit.camera, right_fit.camera,
                                  [(fit.rvecs[li[a.name]], fit.tvecs[li[a.name]]) for a, _ in pairs],
                                  [_pose_for(right_fit, ri[b.name], b.name in flipped, brd) for _, b in pairs],
                                  size, fix_aspect_ratio=fix_aspect_ratio)
        notes.extend(stereo.notes)
        rig = StereoRig(camera_from_dict(stereo.left), camera_from_dict(stereo.right), stereo.R, stereo.t)
        camera = rig.left
        if stereo.rms > float(cfg.get("report", {}).get("max_rms_px", 0.5)):
            warnings.append(f"stereo RMS {stereo.rms:.3f} px is above "
                            f"{float(cfg.get('report', {}).get('max_rms_px', 0.5)):g} px")
        calibration.update({"stereo_rms_px": float(stereo.rms), "pairs_used": len(stereo.pair_names),
                            "baseline_m": stereo.baseline, "right_rms_px": float(right_fit.rms),
                            "right_images": [str(n) for n in right_fit.view_names],
                            "stereo_rms_fixed_intrinsics_px": float(stereo.rms_fixed_intrinsics)})

    result = CalibrationResult(camera, fit, chosen, reason, brd, det, size, calibration, choice, warnings, notes,
                               air_fit, stereo, rig, right_fit, right_det)
    if output is not None:
        from vbm.io.camera_file import save_camera, save_rig
        out = Path(output)
        if rig is not None:
            save_rig(out, rig, calibration)
        else:
            save_camera(out, camera, calibration)
        result.output = out
    if report_dir is not None:
        result.report_dir = write_report(result, report_dir, cfg.get("report", {}))
    return result


__all__ = ["calibrate", "CalibrationResult", "Fitter", "Board", "make_board", "board_from_dict", "MODELS",
           "expand_inputs"]
