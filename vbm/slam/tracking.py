"""Frame-to-map tracking: constant-velocity prediction, KLT guided by projection, PnP, refinement.

Each tracked feature carries the id of its map point (or −1 while it is still a candidate
waiting for parallax). The predicted pose projects every map point into the new frame and
that projection seeds the pyramidal Lucas–Kanade search (guided matching by projection,
ORB-SLAM §V-B with KLT in place of the descriptor window search); PnP-RANSAC on the tracked
map points rejects outliers and a Levenberg–Marquardt pose-only refinement follows (§V-B/C).
Only keyframes pay for ORB extraction, which keeps tracking at video rate. Chained
frame-to-frame KLT drifts like a random walk; at each keyframe every feature is re-tracked
from the image of its first keyframe still in memory (``KLT.refine``), which bounds that drift.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np



@dataclass
class Tracks:
    """Features followed frame to frame (struct of arrays, one row per track)."""

    px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    pid: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    birth_kf: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    birth_xn: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    birth_desc: np.ndarray = field(default_factory=lambda: np.zeros((0, 32), np.uint8))
    birth_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    birth_kp: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # ORB keypoint index in the birth KF
    anchor_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # position in keyframe anchor_kf (NaN: none)
    anchor_kf: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # keyframe of anchor_px (−1: none)

    def __len__(self) -> int:
        return len(self.pid)

    _COLUMNS = ("px", "pid", "birth_kf", "birth_xn", "birth_desc", "birth_rgb", "birth_kp", "anchor_px", "anchor_kf")

    def _replace(self, columns: dict[str, np.ndarray]) -> None:
        """Swap in every column at once: one ``dict.update`` (a single C call), so a Ctrl-C or
        SIGTERM, which Python delivers between bytecodes, never leaves the columns of different
        lengths for the save that follows it."""
        self.__dict__.update(columns)

    def keep(self, mask: np.ndarray) -> None:
        """Keep only rows where the boolean ``mask`` is true (new arrays, as boolean indexing gives).

        The rows are found once and taken from each column (``take``): 17 vs 76 µs for 700
        tracks, and the tracker keeps a subset 3-4 times per frame."""
        idx = np.flatnonzero(mask)
        self._replace({name: getattr(self, name).take(idx, 0) for name in self._COLUMNS})

    def append(self, px: np.ndarray, pid: np.ndarray, birth_kf: int | np.ndarray, birth_xn: np.ndarray,
               birth_desc: np.ndarray, birth_rgb: np.ndarray, birth_kp: np.ndarray | int = -1) -> None:
        """Add rows."""
        m = len(px)
        self._replace({
            "birth_kp": np.concatenate([self.birth_kp, np.broadcast_to(np.asarray(birth_kp, np.int64), (m,))]),
            "px": np.concatenate([self.px, np.asarray(px, np.float32).reshape(-1, 2)]),
            "pid": np.concatenate([self.pid, np.asarray(pid, np.int64).reshape(-1)]),
            "birth_kf": np.concatenate([self.birth_kf, np.broadcast_to(np.asarray(birth_kf, np.int64), (m,))]),
            "birth_xn": np.concatenate([self.birth_xn, np.asarray(birth_xn, float).reshape(-1, 2)]),
            "birth_desc": np.concatenate([self.birth_desc, np.asarray(birth_desc, np.uint8).reshape(-1, 32)]),
            "birth_rgb": np.concatenate([self.birth_rgb, np.asarray(birth_rgb, np.uint8).reshape(-1, 3)]),
            "anchor_px": np.concatenate([self.anchor_px, np.full((m, 2), np.nan, np.float32)]),
            "anchor_kf": np.concatenate([self.anchor_kf, np.full(m, -1, np.int64)]),
        })

    @property
    def mapped(self) -> np.ndarray:
        return self.pid >= 0


def pose_to_rt(T_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV (rvec, tvec) of a world→camera pose."""
    rv, _ = cv2.Rodrigues(np.ascontiguousarray(T_cw[:3, :3]))
    return rv, T_cw[:3, 3].reshape(3, 1).copy()


def rt_to_pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """World→camera pose from OpenCV (rvec, tvec)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def project(T_cw: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised coordinates [N,2] and depth [N] of world points in camera T_cw."""
    P = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return P[:, :2] / z[:, None], z


# KLT split over two threads (``KLT._lk``): a helper that kept the tracking thread waiting for
# more than this fraction of its own half's time cost more than it saved (one call alone takes
# about twice that half less one image pair's pyramids, ~20 % of it), and then the next this
# many calls run whole before the helper is tried again
_LATE = 0.75
_BACKOFF = 30


class KLT:
    """Pyramidal Lucas–Kanade with settings from the ``klt`` config section."""

    def __init__(self, cfg: dict[str, Any]):
        w = int(cfg["window"])
        self.win = (w, w)
        wh = int(cfg.get("haze_window", w))
        self.haze_win = (wh, wh)
        self.hazy = False          # set per frame by the tracker: the frame's texture contrast is low
        self.levels = int(cfg["levels"])
        self.guided_levels = min(self.levels, int(cfg.get("guided_levels", self.levels)))
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(cfg["iterations"]), float(cfg["eps"]))
        self.max_error = float(cfg["max_error"])
        self.fb = bool(cfg["forward_backward_check"])
        self.fb_px = float(cfg["forward_backward_px"])
        self.split_points = int(cfg.get("split_points", 0))
        self.n_split = 0            # calls whose points were shared with the helper thread
        self.n_late = 0             # calls whose helper had not started when this thread's half was done
        self._pool: ThreadPoolExecutor | None = None
        self._skip = 0              # calls left without the helper (it was late: the second core is busy)

    @property
    def window(self) -> tuple[int, int]:
        """The Lucas-Kanade window for the current frame: ``haze_window`` on a hazy frame (``hazy``).

        KLT's position error is the image noise over the texture gradient, averaged over the
        window (its 2x2 gradient matrix grows with the window's area); a hazy, CLAHE-boosted frame
        keeps a fraction of a grey level of texture under amplified noise, and a 17 px window
        then slides by pixels: on the turbid survey a 31 px window halved the losses (seed 1:
        30 -> 14 in 300 frames) and poses 98 % of the frames instead of 89 %. Clear frames keep
        ``window`` (cost: ~3x the pixels per feature)."""
        return self.haze_win if self.hazy else self.win

    def track(self, prev: np.ndarray, cur: np.ndarray, pts: np.ndarray,
              guess: np.ndarray | None = None, levels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """New positions [N,2] float32 and a success mask [N]; ``levels`` pyramid levels (default: ``klt.levels``)."""
        levels = self.levels if levels is None else int(levels)
        if not len(pts):
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
        flags = 0
        p1 = None
        if guess is not None:
            p1 = np.ascontiguousarray(guess, np.float32).reshape(-1, 1, 2).copy()
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        win = self.window
        p1, st, err = self._lk(prev, cur, p0, p1, win, levels, flags)
        ok = (st.ravel() == 1) & (err.ravel() < self.max_error)
        if self.fb and ok.any():
            pb, stb, _ = self._lk(cur, prev, p1, p0.copy(), win, levels, cv2.OPTFLOW_USE_INITIAL_FLOW)
            ok &= (stb.ravel() == 1) & (np.linalg.norm((pb - p0).reshape(-1, 2), axis=1) < self.fb_px)
        return p1.reshape(-1, 2), ok

    def _lk(self, prev: np.ndarray, cur: np.ndarray, p0: np.ndarray, p1: np.ndarray | None,
            win: tuple[int, int], levels: int, flags: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``cv2.calcOpticalFlowPyrLK``, its second half of the points in a helper thread when
        there are ``split_points`` or more.

        Lucas–Kanade solves each point alone on pyramids that depend on the images only, so the
        halves give the same positions and status to the bit (the error of a lost point is not
        set by OpenCV, it is unused). The tracking thread is the frame loop's critical path and
        KLT most of its work (AQUALOC: ~45 %); OpenCV releases the GIL, so the two halves run on
        both cores where the second one has time (each call builds both images' pyramids again:
        ~1 ms more CPU per frame at 968×608). OpenCV's own pool (``opencv_threads``) would share
        them but also splits every other OpenCV call of the process's threads.

        On a machine whose other core is busy the helper starts late: when it has not started by
        the time this thread's half is done, this thread takes the other half back; when it ran
        but kept this thread waiting for more than ``_LATE`` of its own half's time, the next
        ``_BACKOFF`` calls run whole. Either way the tracks are the same; only who computes them
        depends on the machine's load.
        """
        def lk(q0: np.ndarray, q1: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return cv2.calcOpticalFlowPyrLK(prev, cur, q0, q1, winSize=win, maxLevel=levels,
                                            criteria=self.criteria, flags=flags)

        n = len(p0)
        if self.split_points <= 0 or n < max(2, self.split_points) or self._skip > 0:
            self._skip = max(0, self._skip - 1)
            return lk(p0, p1)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="vbm-klt")
        h = n // 2
        g_head, g_tail = (None, None) if p1 is None else (p1[:h], p1[h:])
        tail = self._pool.submit(lk, p0[h:], g_tail)
        c0 = time.thread_time()
        a = lk(p0[:h], g_head)
        own = time.thread_time() - c0
        if tail.cancel():     # not started: no core was free for it
            b = lk(p0[h:], g_tail)
            self.n_late += 1
            self._skip = _BACKOFF
        else:
            t0 = time.perf_counter()
            b = tail.result()
            if time.perf_counter() - t0 > _LATE * own:
                self._skip = _BACKOFF
            self.n_split += 1
        return np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1]]), np.concatenate([a[2], b[2]])

    def close(self) -> None:
        """Stop the helper thread (``_lk``); a later call starts it again."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def refine(self, anchor_img: np.ndarray, cur: np.ndarray, anchor_px: np.ndarray, px: np.ndarray,
               max_shift_px: float) -> np.ndarray:
        """Positions ``px`` re-tracked from an earlier keyframe's image (``anchor_img``, ``anchor_px``).

        Frame-to-frame KLT drifts like a random walk (its error grows with √frames); one
        keyframe-to-frame step starting at the chained result removes that drift, so a track's
        error grows per keyframe instead of per frame. Rows that fail or move more than
        ``max_shift_px`` keep their chained position.
        """
        if not len(px):
            return px
        p0 = np.ascontiguousarray(anchor_px, np.float32).reshape(-1, 1, 2)
        p1 = np.ascontiguousarray(px, np.float32).reshape(-1, 1, 2).copy()
        p1, st, err = cv2.calcOpticalFlowPyrLK(anchor_img, cur, p0, p1, winSize=self.window, maxLevel=1,
                                               criteria=self.criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p1 = p1.reshape(-1, 2)
        ok = (st.ravel() == 1) & (err.ravel() < self.max_error) & \
            (np.linalg.norm(p1 - px, axis=1) < max_shift_px)
        return np.where(ok[:, None], p1, px).astype(np.float32)


@dataclass
class PoseEstimate:
    """Result of locating one frame against the map."""

    ok: bool
    T_cw: np.ndarray
    inliers: np.ndarray          # boolean over the correspondences given
    n_inliers: int


def estimate_pose(X: np.ndarray, xn: np.ndarray, T_guess: np.ndarray | None, f: float,
                  cfg: dict[str, Any]) -> PoseEstimate:
    """PnP-RANSAC then LM pose-only refinement on the inliers (normalised coordinates, K = I)."""
    n = len(X)
    min_inl = int(cfg["min_inliers"])
    if n < max(6, min_inl):
        return PoseEstimate(False, np.eye(4) if T_guess is None else T_guess, np.zeros(n, bool), 0)
    Xc = np.ascontiguousarray(X, np.float64)
    xc = np.ascontiguousarray(xn, np.float64)
    I3 = np.eye(3)
    thr = float(cfg["ransac_px"]) / f
    if T_guess is not None:
        rv, tv = pose_to_rt(T_guess)
        ok, rv, tv, inl = cv2.solvePnPRansac(Xc, xc, I3, None, rv, tv, True, int(cfg["ransac_iterations"]),
                                             thr, 0.999, None, cv2.SOLVEPNP_ITERATIVE)
    else:
        ok, rv, tv, inl = cv2.solvePnPRansac(Xc, xc, I3, None, iterationsCount=int(cfg["ransac_iterations"]),
                                             reprojectionError=thr, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < min_inl:
        return PoseEstimate(False, np.eye(4) if T_guess is None else T_guess, np.zeros(n, bool),
                            0 if inl is None else len(inl))
    mask = np.zeros(n, bool)
    mask[inl.ravel()] = True
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(cfg["refine_iterations"]), 1e-10)
    rv, tv = cv2.solvePnPRefineLM(Xc[mask], xc[mask], I3, None, rv, tv, crit)
    T = rt_to_pose(rv, tv)
    # re-classify all correspondences with the refined pose (ORB-SLAM's pose-optimisation pass)
    xp, z = project(T, Xc)
    err = np.linalg.norm(xp - xc, axis=1) * f
    inl_mask = mask
    mask = (z > 0) & (err < outlier_gate(err[z > 0], cfg))
    if mask.sum() < min_inl:
        return PoseEstimate(False, T, mask, int(mask.sum()))
    if not np.array_equal(mask, inl_mask):   # the same set (~90 % of frames): already its optimum
        rv, tv = cv2.solvePnPRefineLM(Xc[mask], xc[mask], I3, None, rv, tv, crit)
        T = rt_to_pose(rv, tv)
    return PoseEstimate(True, T, mask, int(mask.sum()))


def pose_with_rotation_prior(X: np.ndarray, xn: np.ndarray, T_est: np.ndarray, T_prior: np.ndarray, f: float,
                             sigma_deg: float, cfg: dict[str, Any]) -> PoseEstimate:
    """The pose of ``X`` -> ``xn`` (normalised coordinates, K = I) that minimises the squared
    reprojection error (px, a 1 px noise) plus ``(angle(R R_prior^T) / sigma_deg)^2``: a MAP pose
    whose rotation leans on the motion model's ``T_prior`` only where the points cannot fix it.

    Why: at low frame rates over a near-flat seabed a frame may overlap the map only in a strip
    at one image edge (1 fps survey: 53 KLT inliers within 224 x 78 px); a plane strip fixes the
    rotation about its long axis barely at all (it trades against the translation), so PnP can
    turn 18 deg where the truth turns 3 deg, a few wrong tracks absorbed as inliers. A well-spread
    set of points outweighs the prior by orders of magnitude (each degree moves every point by
    ~f/57 px), so only the unobservable direction follows the prior. The reprojection terms are
    Huber-weighted (scale ``outlier_px``, IRLS) so wrong tracks cannot outvote it; solved from
    ``T_est`` and from ``T_prior``, the lower cost kept; the correspondences are then classified by
    ``outlier_gate``. No exact-refraction step: it would drop the prior.
    """
    from scipy.optimize import least_squares
    n = len(X)
    min_inl = int(cfg["min_inliers"])
    R0 = T_prior[:3, :3]
    w = 1.0 / np.deg2rad(max(float(sigma_deg), 1e-3))
    Xc = np.asarray(X, np.float64)
    xc = np.asarray(xn, np.float64)

    k = float(cfg["outlier_px"])              # Huber scale (px): wrong tracks weigh like k px, not their 20 px

    def solve(T_start: np.ndarray) -> tuple[np.ndarray, float]:
        """Huber-weighted (IRLS) reprojection + the unweighted prior, from ``T_start``: (pose, cost)."""
        wts = np.ones(n)
        p = np.r_[[v.ravel() for v in pose_to_rt(T_start)]].ravel()

        def res(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            R = cv2.Rodrigues(q[:3])[0]
            Y = Xc @ R.T + q[3:]
            z = np.where(np.abs(Y[:, 2]) > 1e-9, Y[:, 2], 1e-9)
            e = ((Y[:, :2] / z[:, None]) - xc) * f
            return e, cv2.Rodrigues(R @ R0.T)[0].ravel() * w

        for _ in range(4):
            sw = np.sqrt(wts)[:, None]
            def weighted(q: np.ndarray) -> np.ndarray:
                e, dr = res(q)
                return np.r_[(e * sw).ravel(), dr]
            p = least_squares(weighted, p, method="lm", max_nfev=100).x
            e, dr = res(p)
            en = np.linalg.norm(e, axis=1)
            wts = np.where(en <= k, 1.0, k / np.maximum(en, 1e-12))
        hub = np.where(en <= k, 0.5 * en ** 2, k * (en - 0.5 * k))
        return rt_to_pose(p[:3], p[3:]), float(hub.sum() + 0.5 * dr @ dr)

    if n < max(6, min_inl):
        return PoseEstimate(False, T_est, np.zeros(n, bool), 0)
    T = min((solve(T_start) for T_start in (T_est, T_prior)), key=lambda s: s[1])[0]
    xp, z = project(T, Xc)
    err = np.linalg.norm(xp - xc, axis=1) * f
    mask = (z > 0) & (err < outlier_gate(err[z > 0], cfg))
    if mask.sum() < min_inl:
        return PoseEstimate(False, T, mask, int(mask.sum()))
    return PoseEstimate(True, T, mask, int(mask.sum()))


def outlier_gate(err: np.ndarray, cfg: dict[str, Any]) -> float:
    """Residual (px) above which a correspondence is an outlier after the pose refinement.

    ``outlier_px`` where features are localised to a pixel (clear water); wider when the frame's
    own residuals say its features are noisier: KLT on a low-contrast, CLAHE-boosted frame (haze,
    turbid water) measures to 1-2 px, and a fixed 2.5 px gate then drops most of the map's
    tracks within a few frames (turbid survey: 494 inliers at initialisation, 82 four frames
    later, lost every 10-40 frames). The noise is estimated from the residuals below
    ``max_outlier_px`` (gross outliers, particles drifting with the water, lie beyond it): for a
    2-D Gaussian the residual's median is 1.177 sigma and 95 % lie within 2.45 sigma (ORB-SLAM's
    chi-square gate of 5.99 sigma^2, 2 degrees of freedom). The gate is that, between
    ``outlier_px`` and ``max_outlier_px``. The tracker passes ``max_outlier_px`` = ``outlier_px``
    on frames that are not hazy (SlamSystem.process), which keeps the gate fixed there."""
    lo = float(cfg["outlier_px"])
    hi = float(cfg.get("max_outlier_px", lo))
    near = err[err < hi]
    if hi <= lo or len(near) < 6:
        return lo
    return float(np.clip(2.45 * float(np.median(near)) / 1.177, lo, hi))


def refit_pose(T_cw: np.ndarray, X: np.ndarray, xn: np.ndarray, f: float, cfg: dict[str, Any],
               refraction: Any = None) -> np.ndarray:
    """A keyframe's pose located again against map points that moved under it (``estimate_pose``
    from ``T_cw``, then exact refinement with ``refraction``); ``T_cw`` when that fails.

    With the local BA in a worker (``mapping.async_ba``), keyframe k's BA lands at keyframe k+1,
    which was tracked against the points before it; carrying k+1 over relative to k keeps k's old
    scale and offset in the new map, the points triangulated next inherit that error, and during
    a descent it fed on itself: on the housings survey the tracked camera stopped (0.1x the true
    step over the last 20 frames, 69 mm ATE; 17 mm with the BA in the thread, 21 mm refitted).
    """
    if len(X) < 6:
        return T_cw
    est = refine_exact(estimate_pose(X, xn, T_cw, f, cfg), X, xn, cfg, refraction)
    return est.T_cw if est.ok else T_cw


def refine_exact(est: PoseEstimate, X: np.ndarray, xn: np.ndarray, cfg: dict[str, Any],
                 refraction: Any = None) -> PoseEstimate:
    """``est`` refined on exact flat-port residuals when ``refraction`` is given (a metric map
    behind a flat port) and the estimate succeeded; ``est`` unchanged otherwise."""
    if est.ok and refraction is not None:
        est.T_cw = refraction.refine_pose(est.T_cw, X, xn, est.inliers, int(cfg["refine_iterations"]),
                                          int(cfg["refraction_passes"]))
    return est


def predict_pose(T_prev: np.ndarray, velocity: np.ndarray | None, time_ratio: float = 1.0) -> np.ndarray:
    """Constant-velocity motion model: T_k = V T_{k-1} with V = T_{k-1} T_{k-2}⁻¹ (ORB-SLAM §V-B).

    ``time_ratio`` = Δt_k / Δt_{k-1}: when frames are unevenly spaced (stills, dropped frames)
    the motion is extrapolated over the actual interval, V^r = exp(r log V).
    """
    if velocity is None:
        return T_prev
    if abs(time_ratio - 1.0) > 1e-6:
        from vbm.geometry.lie import se3_exp, se3_log
        velocity = se3_exp(time_ratio * se3_log(velocity))
    return velocity @ T_prev


def need_keyframe(n_tracked: int, n_ref: int, frames_since: int, cfg: dict[str, Any]) -> bool:
    """Keyframe decision (ORB-SLAM §V-E, simplified for KLT tracks).

    Insert when the tracked map points fall below a fraction of those at the last keyframe or
    below an absolute floor (after a minimum gap), or when the maximum gap is reached.
    """
    if frames_since >= int(cfg["max_gap"]):
        return True
    if frames_since < int(cfg["min_gap"]):
        return False
    return n_tracked < float(cfg["tracked_ratio"]) * n_ref or n_tracked < int(cfg["min_tracked"])
