"""RT-3DP stereo tracking (seed 000 §3): search model → 1-step GA per frame → pose chain → maps.

Per frame n the GA evolves φ = ᵐT_n, the pose of the current rig frame in the frame m of the
search model. When the model is updated (every ``model_update.every_frames`` frames — 1 is the
paper's "after 33 ms" — or earlier when the model has moved too far in the image), the motion
ᵐT_n (eq. 4) is appended to the chain ᵂT_n = ᵂT_0 · ⁰T_1 ⋯ (eq. 5), a new model is taken from
frame n at a stereo-measured depth, and the population is re-expressed relative to it so that
the GA keeps its state. The paper's frames: Σ_W = Σ_H of the first frame, Σ_H = the rig centre
(see ``rig_frame``). Files report the left camera, world = first left-camera frame (DESIGN.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from vbm.camera.rig import StereoRig
from vbm.errors import ConfigError, DataError, InputError
from vbm.stereo import fitness as fit
from vbm.stereo.ga import GAParams, GeneticSearch, compose4, invert4, pose4_matrix
from vbm.stereo.maps import DenseMosaic, ModelMap
from vbm.stereo.result import StereoResult, TrackerSnapshot
from vbm.stereo.rig_frame import RigGeometry
from vbm.stereo.search_model import SearchModel, build_search_model, grid_median

ProgressFn = Callable[[int, str, int], None]


# ---------------------------------------------------------------- pose chain (eq. 4–5)

def chain_poses(relative: Sequence[np.ndarray], T_w0: np.ndarray | None = None) -> np.ndarray:
    """ᵂT_n for n = 0..K: eq. 5's product ᵂT_0 · ⁰T_1 ⋯ ⁿ⁻¹T_n of the relative motions [K,4,4]."""
    T = np.eye(4) if T_w0 is None else np.asarray(T_w0, dtype=float)
    out = [T]
    for Tr in relative:
        T = T @ Tr
        out.append(T)
    return np.stack(out)


def rig_to_left(T_wh: np.ndarray, T_LH: np.ndarray) -> np.ndarray:
    """Left-camera poses in the first left-camera frame from rig poses in Σ_W = Σ_H(0): T_LH · ᵂT_n · T_HL."""
    T_HL = np.linalg.inv(T_LH)
    return T_LH @ T_wh @ T_HL


# ---------------------------------------------------------------- config

@dataclass
class Settings:
    """The parts of ``configs/rt3dp.yaml`` the tracker reads, checked once."""

    model: dict
    blur: float
    hue_scale: float
    bright_scale: float
    zero_mean: bool
    margin: float
    flatport: str
    roi_margin: float
    depth_min: float
    depth_max: float
    depth_steps: int
    depth_refine_half: float
    depth_refine_steps: int
    depth_fixed: float | None
    per_point: bool
    pp_half: float
    pp_steps: int
    pp_radius: int
    pp_step: float
    pp_distinct: float
    pp_min_contrast: float
    ga: GAParams
    seed: int
    every_frames: int
    max_shift_px: float
    max_rotation: float
    min_fitness_ratio: float
    fitness_smoothing: float
    hard_factor: float
    polish_generations: int
    min_fitness: float
    velocity: bool
    velocity_smoothing: float
    map_resolution: float
    map_margin_px: int
    dense_map: bool
    map_max_side: int
    decode_queue: int
    fps: float
    threads: int

    @classmethod
    def from_config(cls, cfg: dict) -> "Settings":
        try:
            sm, fc, dc = cfg["search_model"], cfg["fitness"], cfg["depth"]
            mu, tr, mp = cfg["model_update"], cfg["tracking"], cfg["maps"]
            s = cls(sm, float(fc["blur_sigma_px"]), float(fc["hue_scale"]), float(fc["brightness_scale"]),
                    bool(fc["brightness_zero_mean"]), float(fc["margin_px"]), str(fc["flatport"]),
                    float(fc["roi_margin_px"]),
                    float(dc["search_min_m"]), float(dc["search_max_m"]), int(dc["search_steps"]),
                    float(dc["refine_half_range_m"]), int(dc["refine_steps"]),
                    None if dc.get("fixed_m") is None else float(dc["fixed_m"]),
                    bool(dc["per_point"]), float(dc["per_point_half_range_m"]), int(dc["per_point_steps"]),
                    int(dc["patch_radius_px"]), float(dc["patch_step_px"]), float(dc["min_distinctiveness"]),
                    float(dc["min_cost_contrast"]),
                    GAParams.from_config(cfg["ga"]), int(cfg["ga"]["seed"]),
                    int(mu["every_frames"]), float(mu["max_shift_px"]), np.radians(float(mu["max_rotation_deg"])),
                    float(mu["min_fitness_ratio"]), float(mu["fitness_smoothing"]), float(mu["hard_limit_factor"]), int(mu["polish_generations"]),
                    float(tr["min_fitness"]), bool(tr["constant_velocity"]), float(tr["velocity_smoothing"]),
                    float(mp["map2d_resolution_m"]), int(mp["map2d_margin_px"]), bool(mp["dense_mosaic"]), int(mp["max_side_px"]),
                    int(cfg.get("decode_queue", 4)), float(cfg.get("fps", 30.0)),
                    int(cfg.get("threads", 1)))
        except KeyError as err:
            raise ConfigError("missing", field=str(err.args[0])) from None
        except (TypeError, ValueError) as err:
            raise ConfigError(f"expected a number: {err}", field="rt3dp") from None
        for name, v in (("fitness.hue_scale", s.hue_scale), ("fitness.brightness_scale", s.bright_scale),
                        ("maps.map2d_resolution_m", s.map_resolution), ("depth.search_min_m", s.depth_min)):
            if not v > 0:
                raise ConfigError(f"expected a positive number, got {v}", field=name)
        if s.depth_max <= s.depth_min or s.depth_steps < 3 or s.depth_refine_steps < 3:
            raise ConfigError("expected search_min_m < search_max_m and at least 3 steps", field="depth")
        if s.flatport not in ("corrected", "exact"):
            raise ConfigError(f"expected corrected or exact, got {s.flatport!r}", field="fitness.flatport")
        if s.every_frames < 0:
            raise ConfigError("expected 0 (only by motion) or a positive number of frames",
                              field="model_update.every_frames")
        return s


# ---------------------------------------------------------------- results

# ---------------------------------------------------------------- frames

def _as_frames(source: Any, start: float | None, end: float | None, stride: int, fps: float) -> Iterator[tuple[int, float, np.ndarray]]:
    """(index, timestamp, BGR image) from a path (video / folder / glob, via FrameReader) or an iterable of images."""
    if isinstance(source, (str, Path)) or (isinstance(source, (list, tuple)) and source
                                            and isinstance(source[0], (str, Path))):
        from vbm.io.video import FrameReader
        for f in FrameReader(source, start=start, end=end, stride=stride):
            yield f.index, f.timestamp, f.image
        return
    k = 0
    for i, img in enumerate(source):
        if isinstance(img, tuple):          # (index, timestamp, image) or Frame
            idx, ts, im = img[0], img[1], img[2]
        else:
            idx, ts, im = i, i / fps, img
        if (start is not None and ts < start) or (end is not None and ts >= end):
            continue
        if k % stride == 0:
            yield int(idx), float(ts), np.asarray(im)
        k += 1


def _rereadable(source: Any) -> bool:
    """A path, a list of paths or a list of images can be read a second time; an iterator cannot."""
    if isinstance(source, (str, Path)):
        return True
    return isinstance(source, (list, tuple)) and len(source) > 0


def _paired(left: Iterable, right: Iterable, depth: int = 4) -> Iterator[tuple[tuple, tuple]]:
    """Pairs of (left, right) frames, decoded in a background thread so decoding overlaps the GA."""
    from vbm.io.decode_ahead import DecodeAhead

    return iter(DecodeAhead(zip(left, right), depth=depth))


# ---------------------------------------------------------------- the tracker

class RT3DPTracker:
    """The per-frame state machine of RT-3DP; ``step`` takes one stereo pair."""

    def __init__(self, rig: StereoRig, settings: Settings):
        # behind flat ports the GA's fitness runs on each camera's central model over the depth
        # search range plus per-point exact corrections (fitness.flatport: corrected), or exactly
        corrected = settings.flatport == "corrected"
        self.geo = RigGeometry.from_rig(rig, (settings.depth_min, settings.depth_max) if corrected else None)
        self._central_kernels = [None if a is None else a.camera.kernel_params()
                                 for a in (self.geo.central_l, self.geo.central_r)]
        self._corr: tuple | None = None        # this frame's CorrectedCameras (left, right), or None
        self.s = settings
        self.ga = GeneticSearch(settings.ga, np.random.default_rng(settings.seed))
        self.model: SearchModel | None = None
        self.T_wm = np.eye(4)                  # ᵂT_m: Σ_H of the model frame in Σ_W
        self.relative: list[np.ndarray] = []   # eq. 4's ᵐ⁻¹T_m of every model update
        self.velocity = np.zeros(4)            # per-frame motion, 4-DOF, smoothed
        self.prev_phi = np.zeros(4)
        self.map = ModelMap()
        self.dense = DenseMosaic(settings.map_resolution, settings.map_max_side) if settings.dense_map else None
        self.model_frames: list[int] = []
        self.depths: list[float] = []
        self.t = {"prepare": 0.0, "ga": 0.0, "model": 0.0}
        self.frame_s: list[float] = []        # wall time of each frame, decode wait included
        self._images: fit.StereoImages | None = None
        self._fit_ema: float | None = None     # recent best fitness against the current model

    # fitness of a batch of genes on the current frame, through the numba kernel
    def _evaluate(self, genes: np.ndarray) -> np.ndarray:
        m, im, g, s = self.model, self._images, self.geo, self.s
        F, _ = fit.population_fitness(genes, self._pts, m.hue, m.bright, m.hue_weight, g.R_LH, g.t_LH,
                                      g.R_RL, g.t_RL, g.code_l, g.p_l, g.code_r, g.p_r, im.left_hue,
                                      im.left_bright, im.right_hue, im.right_bright, s.hue_scale,
                                      s.bright_scale, s.zero_mean, s.margin, im.left_origin, im.right_origin,
                                      g.h_l, g.h_r, self._corr)
        return F

    def _linearise(self, gene: np.ndarray) -> None:
        """The flat-port cameras' per-point exact corrections of the current model, taken at pose
        ``gene`` (the predicted one, or the GA's result before the update's polish)."""
        g = self.geo
        if g.central_l is None and g.central_r is None:
            self._corr = None
            return
        ML, cL, MR, cR = fit.gene_transforms(np.asarray(gene, float).reshape(1, 4), g.R_LH, g.t_LH, g.R_RL, g.t_RL)
        out = []
        for cam, ap, kp, M, c in ((g.rig.left, g.central_l, self._central_kernels[0], ML[0], cL[0]),
                                  (g.rig.right, g.central_r, self._central_kernels[1], MR[0], cR[0])):
            if ap is None:
                out.append(None)
                continue
            out.append(fit.CorrectedCamera(int(kp[0]), np.ascontiguousarray(kp[1], dtype=float), ap.axial_offset_m,
                                           fit.exact_offsets(cam, ap, self._pts @ M.T + c)))
        self._corr = (out[0], out[1])

    def measure_depth(self, model: SearchModel, guess: float | None) -> float:
        """ẑ of a new model by stereo: the depth at which its left rays best match the right image."""
        s, g, im = self.s, self.geo, self._images

        def score(d: np.ndarray) -> np.ndarray:
            return fit.depth_fitness(np.ascontiguousarray(d), model.A, model.B, model.hue, model.bright,
                                     model.hue_weight, g.M_RH, g.c_RH, g.code_r, g.p_r, g.h_r, im.right_hue,
                                     im.right_bright, im.right_origin, s.hue_scale, s.bright_scale, s.zero_mean, s.margin)

        if s.depth_fixed is not None:
            return s.depth_fixed
        if guess is None:  # first model: a coarse sweep in inverse depth (uniform in disparity)
            inv = np.linspace(1.0 / s.depth_max, 1.0 / s.depth_min, s.depth_steps)
            d = 1.0 / inv
            guess = float(d[int(np.argmax(score(d)))])
        for half in (s.depth_refine_half, s.depth_refine_half / (s.depth_refine_steps // 2)):
            d = guess + np.linspace(-half, half, s.depth_refine_steps)
            d = d[d > 1e-3]
            F = score(d)
            k = int(np.argmax(F))
            guess = float(d[k])
        if 0 < k < len(d) - 1:  # parabolic peak through the best three
            f0, f1, f2 = F[k - 1], F[k], F[k + 1]
            den = f0 - 2 * f1 + f2
            if den < 0:
                guess += 0.5 * (f0 - f2) / den * (d[1] - d[0])
        return guess

    def _new_model(self, frame: int, depth_guess: float | None) -> None:
        t0 = time.perf_counter()
        m0 = build_search_model(self._images, self.geo, depth_guess or 1.0, frame, self.s.model)
        depth = self.measure_depth(m0, depth_guess)
        self.model = m0.at_depth(depth, self._point_depths(m0, depth))
        self._pts = self.model.points
        xyz_w = self._pts @ self.T_wm[:3, :3].T + self.T_wm[:3, 3]
        fpx = self.geo.focal_px  # the focal length as the images see it (under water behind a flat port)
        step = max(float(self.s.model["e1_px"]), float(self.s.model["e2_px"]))
        self.map.add(xyz_w, self.model.bgr, step * depth / fpx, self.model.pixels)
        if self.dense is not None:
            self.dense.add(self._images.left_bgr, self.model.pixels, xyz_w[:, :2])
        self.model_frames.append(frame)
        self.depths.append(depth)
        self.t["model"] += time.perf_counter() - t0

    def _point_depths(self, model: SearchModel, depth: float) -> np.ndarray | None:
        """Per-point seabed depths by a stereo plane sweep around ẑ (beyond the paper, whose model is
        flat): points on rocks or objects then project right in both cameras. Points whose patch is
        flat or whose match is not distinctive keep ẑ; a 3×3 grid median removes outliers."""
        s, g, im = self.s, self.geo, self._images
        if not s.per_point:
            return None
        cand = depth + np.linspace(-s.pp_half, s.pp_half, s.pp_steps)
        d, c1, c2 = fit.point_depths(np.ascontiguousarray(cand), model.A, model.B,
                                     np.ascontiguousarray(model.pixels), im.left_bright, im.left_origin,
                                     g.M_RH, g.c_RH, np.ascontiguousarray(g.T_HL[:3, :3]),
                                     np.ascontiguousarray(g.T_HL[:3, 3]), g.code_l, g.p_l, g.h_l, g.code_r, g.p_r, g.h_r,
                                     im.right_bright, im.right_origin, s.pp_radius, s.pp_step, s.margin)
        good = np.isfinite(d) & (c2 > s.pp_distinct * c1) & (c2 > s.pp_min_contrast)
        d = np.where(good, d, np.nan)
        d = grid_median(model.offsets, d)
        return np.where(np.isfinite(d), d, depth)

    def _camera_distance(self, depth: float) -> float:
        """Distance along the left optical axis to the seabed plane z_H = ``depth``."""
        z_axis_in_H = self.geo.T_HL[:3, 2]
        c = self.geo.T_HL[:3, 3]
        return float((depth - c[2]) / max(z_axis_in_H[2], 1e-6))

    def step(self, frame: int, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray | None, float, bool]:
        """Track one stereo pair: (ᵂT_n of Σ_H or None when lost, best fitness, model updated here)."""
        t0 = time.perf_counter()
        roi_l, roi_r = self._rois(left.shape, right.shape)
        self._images = fit.prepare_stereo(left, right, self.s.blur, roi_l, roi_r)
        self.t["prepare"] += time.perf_counter() - t0
        if self.model is None:
            self._new_model(frame, None)
            self.ga.reset(np.zeros(4))
            self._linearise(np.zeros(4))
            self.ga.evolve(self._evaluate, generations=0)
            return self.T_wm.copy(), self.ga.best_fitness, True
        t0 = time.perf_counter()
        predicted = compose4(self.ga.best, self.velocity) if self.s.velocity else self.ga.best
        self._linearise(predicted)
        if self.s.velocity:
            # constant-velocity prediction of the population (body frame); the best few also stay
            # where they were (replacing the worst), so a sudden stop or reversal is not lost
            keep = self.ga.genes[np.argsort(-self.ga.fitness, kind="stable")[:self.s.ga.elites]].copy()
            self.ga.transform(lambda g: compose4(g, self.velocity))
            if len(keep):
                self.ga.genes[-len(keep):] = keep
        else:
            self.ga.transform(lambda g: g)
        phi = self.ga.evolve(self._evaluate)
        F = self.ga.best_fitness
        self.t["ga"] += time.perf_counter() - t0
        if F < self.s.min_fitness:
            return None, F, False
        self.map.observe(F)
        b = self.s.fitness_smoothing
        self._fit_ema = F if self._fit_ema is None else b * self._fit_ema + (1 - b) * F
        v = compose4(invert4(self.prev_phi), phi)
        a = self.s.velocity_smoothing
        self.velocity = a * self.velocity + (1 - a) * v
        self.prev_phi = phi
        T_mn = pose4_matrix(phi)                  # eq. 4
        T_wn = self.T_wm @ T_mn                   # eq. 5 (the chain so far times the current motion)
        if self._needs_update(frame, phi, F):
            if self.s.polish_generations:  # the motion is frozen into the chain now: make it the best we can
                t0 = time.perf_counter()
                if self._corr is not None:   # corrections at the pose found, every individual re-scored
                    self._linearise(phi)
                    self.ga.fitness[:] = -np.inf
                phi = self.ga.evolve(self._evaluate, generations=self.s.polish_generations)
                F = self.ga.best_fitness
                self.t["ga"] += time.perf_counter() - t0
                T_mn = pose4_matrix(phi)
                T_wn = self.T_wm @ T_mn
            self._fit_ema = None
            self.relative.append(T_mn)
            self.T_wm = T_wn
            depth_guess = self.model.depth - float(phi[2])  # the seabed is z_H = ẑ; moving by z brings it closer
            self._new_model(frame, depth_guess)
            inv = invert4(phi)
            self.ga.transform(lambda g: compose4(inv, g))
            self.prev_phi = np.zeros(4)
            return T_wn, F, True
        return T_wn, F, False

    def _rois(self, shape_l: tuple, shape_r: tuple) -> tuple[tuple | None, tuple | None]:
        """Image regions (x0, y0, x1, y1) the model can reach this frame, or None for the whole image.

        The model's grid corners under every pose the GA may try (the search box around the
        predicted best), and a new model's grid at the image centre, at the depths a model update
        may measure, all grown by ``roi_margin_px``. The first frame (depth sweep) uses whole images.
        """
        s = self.s
        if self.model is None or s.roi_margin <= 0:
            return None, None
        m = self.model
        corners = np.array([int(np.argmin(m.offsets[:, 0] + m.offsets[:, 1])),
                            int(np.argmax(m.offsets[:, 0] + m.offsets[:, 1])),
                            int(np.argmin(m.offsets[:, 0] - m.offsets[:, 1])),
                            int(np.argmax(m.offsets[:, 0] - m.offsets[:, 1]))])
        centre = compose4(self.ga.best, self.velocity) if s.velocity else self.ga.best
        hw = s.ga.search_half_width
        poses = centre + np.array([[a, b, c, d] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)
                                   for d in (-1, 1)]) * hw
        pts = (m.A[corners] + m.B[corners] * m.depth)
        ML, cL, MR, cR = fit.gene_transforms(poses, self.geo.R_LH, self.geo.t_LH, self.geo.R_RL, self.geo.t_RL)
        XL = np.einsum("pij,nj->pni", ML, pts) + cL[:, None, :]
        XR = np.einsum("pij,nj->pni", MR, pts) + cR[:, None, :]
        # a new model (grid at the image centre) at the depths a model update may measure
        d = m.depth - centre[2] + np.array([-1.0, 1.0]) * (s.depth_refine_half + hw[2])
        d = d[d > 1e-3]
        new = (m.A[corners][None] + m.B[corners][None] * d[:, None, None]).reshape(-1, 3)
        XR = np.concatenate([XR.reshape(-1, 3), new @ self.geo.M_RH.T + self.geo.c_RH])
        XL = np.concatenate([XL.reshape(-1, 3), new @ self.geo.R_LH.T + self.geo.t_LH])
        out = []
        for cam, X, shape in ((self.geo.rig.left, XL, shape_l), (self.geo.rig.right, XR, shape_r)):
            px, ok = cam.project(X)
            if not ok.all():
                out.append(None)
                continue
            h, w = shape[:2]
            x0, y0 = np.floor(px.min(axis=0) - s.roi_margin).astype(int)
            x1, y1 = np.ceil(px.max(axis=0) + s.roi_margin).astype(int) + 1
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
            out.append(None if x1 - x0 < 8 or y1 - y0 < 8 else (int(x0), int(y0), int(x1), int(y1)))
        return out[0], out[1]

    def _needs_update(self, frame: int, phi: np.ndarray, F: float) -> bool:
        """Regenerate the model now? Every N frames, or once it has slid or turned too far — but a
        motion-triggered update waits while this frame's fitness is below the recent level (the GA
        has not converged, e.g. right after a reversal), unless the model is about to leave the view."""
        s = self.s
        if s.every_frames and frame - self.model_frames[-1] >= s.every_frames:
            return True
        fpx = self.geo.focal_px
        shift = np.hypot(phi[0], phi[1]) * fpx / max(self.model.depth, 1e-6)
        # a turn by ε3 moves the grid's corners by ε3 × the grid radius
        radius = np.hypot(max(abs(float(s.model["x_min_px"])), abs(float(s.model["x_max_px"]))),
                          max(abs(float(s.model["y_min_px"])), abs(float(s.model["y_max_px"]))))
        shift += abs(phi[3]) * radius
        if not (shift > s.max_shift_px or abs(phi[3]) > s.max_rotation):
            return False
        converged = self._fit_ema is None or F >= s.min_fitness_ratio * self._fit_ema
        hard = shift > s.hard_factor * s.max_shift_px or abs(phi[3]) > s.hard_factor * s.max_rotation
        return bool(converged or hard)


def track_stereo(left_source: Any, right_source: Any, rig: StereoRig, config: dict, out_dir: str | Path,
                 start: float | None = None, end: float | None = None, stride: int = 1,
                 progress: ProgressFn | None = None, write: bool = True) -> StereoResult:
    """Run RT-3DP on a stereo video pair and write the run folder (trajectory.csv/.tum, map2d.png, map.ply, run.json).

    ``left_source``/``right_source`` are videos, image folders, globs, or iterables of BGR images.
    A run interrupted part-way (an error, Ctrl-C) still writes what it computed, then re-raises.
    """
    if not isinstance(rig, StereoRig):
        raise InputError("expected a StereoRig (vbm.io.camera_file.load_rig)", path="rig")
    s = Settings.from_config(config)
    out_dir = Path(out_dir)
    import numba
    threads_before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(s.threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        return _track(left_source, right_source, rig, config, s, out_dir, start, end, stride, progress, write)
    finally:
        numba.set_num_threads(threads_before)


def _track(left_source: Any, right_source: Any, rig: StereoRig, config: dict, s: Settings, out_dir: Path,
           start: float | None, end: float | None, stride: int, progress: ProgressFn | None,
           write: bool) -> StereoResult:
    tracker = RT3DPTracker(rig, s)
    frames, stamps, poses, fits, states = [], [], [], [], []
    inview: list[int] = []
    t_start = time.perf_counter()
    tracker.t["cpu_start"] = time.process_time()
    stopped: str | None = None
    try:
        lf = _as_frames(left_source, start, end, stride, s.fps)
        rf = _as_frames(right_source, start, end, stride, s.fps)
        for (li, lt, limg), (ri, rt, rimg) in _paired(lf, rf, max(1, s.decode_queue)):
            if limg.shape[:2] != (rig.left.height, rig.left.width) or rimg.shape[:2] != (rig.right.height, rig.right.width):
                raise InputError(f"frame {li} is {limg.shape[1]}×{limg.shape[0]} / {rimg.shape[1]}×{rimg.shape[0]}, "
                                 f"the rig says {rig.left.width}×{rig.left.height} / {rig.right.width}×{rig.right.height}",
                                 path="rig", field="width")
            T, F, updated = tracker.step(li, limg, rimg)
            now = time.perf_counter()
            tracker.frame_s.append(now - (tracker.t.get("last_end") or t_start))
            tracker.t["last_end"] = now
            frames.append(li)
            stamps.append(lt)
            fits.append(F)
            if T is None:
                poses.append(np.full((4, 4), np.nan))
                states.append("lost")
            else:
                poses.append(T)
                states.append("tracked")
            if progress is not None:
                progress(li, states[-1], len(tracker.map))
    except BaseException as err:
        stopped = f"{type(err).__name__}: {err}"
        if write and frames:
            _finish(tracker, out_dir, config, frames, stamps, poses, fits, states, t_start, stopped, rig)
        raise
    if not frames:
        raise DataError("no stereo frames were read", path=str(left_source) if isinstance(left_source, (str, Path)) else None)
    left_frames = None
    if bool(config["maps"]["colmap_images"]) and _rereadable(left_source):
        def left_frames() -> Iterator[tuple[int, np.ndarray]]:
            return ((i, img) for i, _, img in _as_frames(left_source, start, end, stride, s.fps))
    return _finish(tracker, out_dir, config, frames, stamps, poses, fits, states, t_start, None, rig, write,
                   left_frames)


def _finish(tracker: RT3DPTracker, out_dir: Path, config: dict, frames: list, stamps: list, poses: list,
            fits: list, states: list, t_start: float, stopped: str | None, rig: StereoRig,
            write: bool = True, left_frames: Any = None) -> StereoResult:
    """Make the StereoResult and write the run folder. ``left_frames``: a factory of (index, left image)
    from the input's start (a second pass for colmap/images/), or None when the input cannot be re-read."""
    T_wh = np.stack(poses)
    T_wc = rig_to_left(T_wh, tracker.geo.T_LH)
    phi = np.full((len(T_wh), 4), np.nan)
    ok = np.isfinite(T_wh[:, 0, 0])
    phi[ok, :3] = T_wh[ok, :3, 3]
    phi[ok, 3] = np.arctan2(T_wh[ok, 1, 0], T_wh[ok, 0, 0])
    timings = {k: v for k, v in tracker.t.items() if k in ("prepare", "ga", "model")}
    timings["total"] = time.perf_counter() - t_start
    timings["cpu"] = time.process_time() - tracker.t["cpu_start"]
    fs = np.array(tracker.frame_s)
    timings["first_frame"] = float(fs[0]) if len(fs) else 0.0
    timings["steady_total"] = float(fs[1:].sum()) if len(fs) > 1 else 0.0
    result = StereoResult(out_dir, np.array(frames), np.array(stamps), T_wh, T_wc, phi, np.array(fits),
                          list(states), list(tracker.model_frames), list(tracker.depths), timings, stopped)
    if write:
        from vbm.stereo.outputs import write_run
        t0 = time.perf_counter()
        snapshot = TrackerSnapshot(tracker.map, tracker.dense, tracker.geo.T_LH, int(tracker.ga.evaluations),
                                   tracker._camera_distance(result.depths[0]) if result.depths else None)
        result.files = write_run(result, snapshot, config, rig, left_frames)
        result.timings["write"] = time.perf_counter() - t0
    return result
