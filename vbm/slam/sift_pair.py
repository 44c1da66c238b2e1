"""Two-view motion of a low-overlap pair by SIFT, then the pair's ORB matches guided by it.

At low frame rates (1 Hz stills, ``--stride``) a turn leaves consecutive frames sharing a strip
of seabed seen at a wide angle. ORB with a ratio test over all ~2000 keypoints then finds few
right matches among many wrong ones (the 1 fps survey's turns: 112-166 matches, 48-80 of them
true, and the essential-matrix fit keeps too few to triangulate a map), while SIFT (Lowe 2004;
RootSIFT, Arandjelović & Zisserman 2012) on the same pair gives 200-300 matches, ~95 % of them
true. SIFT costs ~50 ms a 640x480 image, so it serves only the pairs ORB could not place: the final
registration's ``sift_view`` (``registration.sift``, off by default; README 2026-12-18 gives what it
and SIFT in tracking's restarts measured on the 1 fps survey).

The map stays an ORB map (tracking, place recognition and merges match ORB descriptors), so
SIFT only gives the motion: the ORB keypoints are matched again along their epipolar lines
under it (the ratio test among the few keypoints near a line instead of among all of them,
which doubles the right ORB matches on those pairs), triangulated with that motion, and kept
only at depths the SIFT points span (a wrong match along its line triangulates at an
arbitrary depth).
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from vbm.geometry.lie import hat
from vbm.geometry.triangulation import camera_centre, checked_triangulation, parallax_angles
from vbm.slam.initializer import InitResult, initialize
from vbm.slam.local_mapping import one_to_one
from vbm.slam.wide_baseline import masked_ratio_matches


def rootsift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT [K,128] float32 of SIFT descriptors [K,128] (any dtype): L1-normalised, then square
    root (Hellinger kernel as an L2 distance; Arandjelović & Zisserman 2012)."""
    d = np.asarray(desc, np.float32)
    return np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-9)).astype(np.float32)


class SiftFeatures:
    """RootSIFT keypoints of one image: pixels [K,2] and descriptors [K,128] (float32, ``desc``).

    The descriptors are kept as OpenCV computed them, whole numbers 0-255, in uint8 (its float32
    SIFT descriptors are rounded: lossless), and ``desc`` makes the RootSIFT from them when asked
    (~1 ms for 2000): a quarter of the memory. Registration keeps one for nearly every frame of a
    low-rate dive (gap closure's joints, ``register_leftovers``): as float32 ~1 MB a frame, 0.6 GB
    over 640 stills. ``desc`` may also be set to float descriptors of the caller's own (tests)."""

    def __init__(self, gray: np.ndarray, n_features: int, mask: np.ndarray | None = None,
                 contrast_threshold: float = 0.04):
        sift = cv2.SIFT_create(nfeatures=int(n_features), contrastThreshold=float(contrast_threshold))
        kps, desc = sift.detectAndCompute(gray, mask)
        self._desc: np.ndarray | None = None
        if not kps or desc is None:
            self.px, self.sift = np.zeros((0, 2)), np.zeros((0, 128), np.uint8)
            return
        self.px = np.array([k.pt for k in kps], float)
        self.sift = np.clip(np.rint(desc), 0, 255).astype(np.uint8)

    @property
    def desc(self) -> np.ndarray:
        """RootSIFT [K,128] float32 (``rootsift``), or the descriptors set on it."""
        d = getattr(self, "_desc", None)
        return d if d is not None else rootsift(self.sift)

    @desc.setter
    def desc(self, value: np.ndarray) -> None:
        self._desc = np.asarray(value, np.float32)


def match_sift(a: SiftFeatures, b: SiftFeatures, ratio: float, block: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Lowe-ratio matches a→b, one-to-one (a train point claimed twice goes to the closer): (ia, ib).

    Each descriptor's nearest and second-nearest neighbour by L2, found exactly from one matrix
    product per ``block`` rows (|a − b|² = |a|² + |b|² − 2 a·b): the same matches as OpenCV's
    brute-force k-NN (``BFMatcher.knnMatch``, k = 2) up to float rounding, at about a sixth of its
    CPU (2000 × 2000 RootSIFT, one core: 14 against 82 ms), which is most of the stills mode's cost
    (~2700 pairs for 220 stills). ``block`` bounds the distance matrix's memory (block × len(b))."""
    if len(a.px) < 2 or len(b.px) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    da, db = np.asarray(a.desc, np.float32), np.asarray(b.desc, np.float32)
    na, nb = np.einsum("ij,ij->i", da, da), np.einsum("ij,ij->i", db, db)
    j1 = np.empty(len(da), np.int64)
    d1, d2 = np.empty(len(da), np.float32), np.empty(len(da), np.float32)
    for s in range(0, len(da), block):
        # OpenCV's GEMM on the run's one OpenCV thread: numpy's matrix product here ran on
        # OpenBLAS's threads, which spin on a loaded machine (2000 x 2000 pairs of the pool proxy:
        # ~36 ms of CPU a pair with its 2 threads, ~17 with one); the same matches (330 of 330 pairs)
        D = cv2.gemm(da[s:s + block], db, -2.0, None, 0.0, flags=cv2.GEMM_2_T)
        D += na[s:s + block, None]
        D += nb[None, :]
        rows = np.arange(len(D))
        j = D.argmin(axis=1)
        j1[s:s + len(D)], d1[s:s + len(D)] = j, D[rows, j]
        D[rows, j] = np.inf
        d2[s:s + len(D)] = D.min(axis=1)
    d1, d2 = np.sqrt(np.maximum(d1, 0.0)), np.sqrt(np.maximum(d2, 0.0))
    q = np.flatnonzero(d1 < ratio * d2)
    return one_to_one(q, j1[q], d1[q])


def epipolar_orb_matches(xn1: np.ndarray, d1: np.ndarray, xn2: np.ndarray, d2: np.ndarray, T21: np.ndarray,
                         f: float, band_px: float, ratio: float, max_hamming: int) -> tuple[np.ndarray, np.ndarray]:
    """ORB matches (i1, i2) of view 1's keypoints among view 2's within ``band_px`` of their epipolar
    lines under the motion T21 (x₂ᵀ E x₁ = 0, E = [t]ₓ R), best / second-best Hamming ratio among
    those, one-to-one."""
    if len(xn1) < 2 or len(xn2) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    E = hat(T21[:3, 3]) @ T21[:3, :3]
    lines = np.c_[xn1, np.ones(len(xn1))] @ E.T
    norm = np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-12)[:, None]
    d = np.abs(lines @ np.c_[xn2, np.ones(len(xn2))].T) / norm
    return masked_ratio_matches(d1, d2, d * f < band_px, ratio, max_hamming)


def initialize_by_sift(s1: SiftFeatures, s2: SiftFeatures, xn_s1: np.ndarray, xn_s2: np.ndarray,
                       xn1: np.ndarray, d1: np.ndarray, xn2: np.ndarray, d2: np.ndarray, f: float,
                       icfg: dict[str, Any], scfg: dict[str, Any]
                       ) -> tuple[InitResult, np.ndarray, np.ndarray]:
    """Two-view initialisation whose motion comes from SIFT and whose points are ORB matches.

    ``s1``/``s2`` with their normalised keypoints ``xn_s1``/``xn_s2``; ``xn1, d1`` / ``xn2, d2``
    the two views' ORB keypoints (normalised) and descriptors. ``icfg`` is the ``initializer``
    section (its thresholds apply to the SIFT fit and to the ORB points), ``scfg`` the
    ``registration.sift`` one. Returns (result over the ORB matches, i1, i2): ``result.good``
    and ``result.X`` index the matches (i1[k], i2[k]).
    """
    none = np.zeros(0, np.int64)
    ia, ib = match_sift(s1, s2, float(scfg["ratio"]))
    if len(ia) < int(icfg["min_matches"]):
        return InitResult(False, f"sift matches: only {len(ia)}"), none, none
    r = initialize(xn_s1[ia], xn_s2[ib], f, icfg)
    if not r.ok:
        return InitResult(False, "sift " + r.reason), none, none
    T = r.T_cw                           # median SIFT depth 1 in view 1
    i1, i2 = epipolar_orb_matches(xn1, d1, xn2, d2, T, f, float(scfg["epipolar_px"]),
                                  float(scfg["orb_ratio"]), int(scfg["max_hamming"]))
    if len(i1) < int(icfg["min_triangulated"]):
        return InitResult(False, f"sift epipolar ORB matches: only {len(i1)}"), none, none
    X, good, _ = checked_triangulation(np.eye(4), T, xn1[i1], xn2[i2], float(icfg["max_reproj_px"]) / f,
                                       np.deg2rad(float(icfg["min_point_parallax_deg"])))
    zs = r.X[r.good, 2]
    lo, hi = np.percentile(zs, [5, 95])
    spread = float(scfg["depth_spread"])
    with np.errstate(invalid="ignore"):
        good &= (X[:, 2] > lo / spread) & (X[:, 2] < hi * spread)
    n = int(good.sum())
    if n < int(icfg["min_triangulated"]):
        return InitResult(False, f"sift ORB points: only {n} triangulate"), none, none
    par = parallax_angles(X[good], np.zeros(3), camera_centre(T))
    Xo = np.full_like(X, np.nan)
    Xo[good] = X[good]
    return InitResult(True, "ok", "sift " + r.model, r.ratio_h, T, Xo, good,
                      float(np.rad2deg(np.median(par))), n), i1, i2


def three_view_scale(sa: SiftFeatures, sb: SiftFeatures, sc: SiftFeatures, xa: np.ndarray, xb: np.ndarray,
                     xc: np.ndarray, T_ab: np.ndarray, T_cb: np.ndarray, f: float, cfg: dict[str, Any]
                     ) -> tuple[float, float, int] | None:
    """Log scale (old map / new map) of two maps that share view b, from SIFT tracks over a, b, c.

    The old map posed a and b (``T_ab``: b's camera to a's, its units), the new map b and c
    (``T_cb``: b's camera to c's, its units). A feature matched a↔b and b↔c (one SIFT keypoint
    in b) is triangulated in each map; its two depths in b differ by the scale. At 1 fps on a
    turn the three views share a strip of 0-15 % of the image (tens of SIFT tracks, some wrong):
    the scale is a one-parameter RANSAC over the tracks, an inlier being a track whose old point
    projects into c by the new pose so scaled, and whose new point into a, within ``inlier_px``.
    ``xa, xb, xc``: the SIFT keypoints normalised; ``cfg``: ``registration.sift``. None with fewer
    than ``three_view_min_tracks`` inliers.
    """
    ratio = float(cfg["ratio"])
    ia, ib = match_sift(sa, sb, ratio)
    jb, jc = match_sift(sb, sc, ratio)
    common, ka, kb = np.intersect1d(ib, jb, return_indices=True)
    n_min = int(cfg["three_view_min_tracks"])
    if len(common) < n_min:
        return None
    A, B, C = xa[ia[ka]], xb[common], xc[jc[kb]]
    thr = float(cfg["inlier_px"]) / f
    par = np.deg2rad(float(cfg["three_view_min_parallax_deg"]))
    X_old, ok_o, _ = checked_triangulation(T_ab, np.eye(4), A, B, thr, par)      # b's camera frame, old units
    X_new, ok_n, _ = checked_triangulation(np.eye(4), T_cb, B, C, thr, par)      # b's camera frame, new units
    ok = ok_o & ok_n & (X_old[:, 2] > 0) & (X_new[:, 2] > 0)
    if int(ok.sum()) < n_min:
        return None
    X_old, X_new, A, C = X_old[ok], X_new[ok], A[ok], C[ok]
    lr = np.log(X_old[:, 2] / X_new[:, 2])

    def inliers(s: float) -> np.ndarray:
        pc = X_old @ T_cb[:3, :3].T + s * T_cb[:3, 3]          # c's pose in old units: [R, s t]
        pa = (s * X_new) @ T_ab[:3, :3].T + T_ab[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            ec = np.linalg.norm(pc[:, :2] / pc[:, 2:3] - C, axis=1)
            ea = np.linalg.norm(pa[:, :2] / pa[:, 2:3] - A, axis=1)
        return (pc[:, 2] > 0) & (pa[:, 2] > 0) & (ec < thr) & (ea < thr)

    best = max((inliers(float(np.exp(v))) for v in lr), key=lambda m: int(m.sum()))
    if int(best.sum()) < n_min:
        return None
    med = float(np.median(lr[best]))
    inl = inliers(float(np.exp(med)))
    if int(inl.sum()) < n_min:
        return None
    med = float(np.median(lr[inl]))
    se = 1.4826 * float(np.median(np.abs(lr[inl] - med))) / np.sqrt(int(inl.sum()))
    return med, se, int(inl.sum())
