"""The Projection-based Matching fitness of RT-3DP (seed 000, eq. 1–3), for a whole GA population.

A candidate φ = (x, y, z, ε3) is the pose of the current rig frame Σ_H(n) in the rig frame of
the search model Σ_H(m): X_n = Rz(ε3)ᵀ (X_m − t). Each model point is carried into the current
left and right cameras (``X_L = T_LH X_n``, ``X_R = R X_L + t``), projected through the rig's lens
models, and its hue and brightness are compared with the images there.

Normalisation (our choice; eq. 1 uses raw sums): D_H and D_B are *means* over every
(model point, camera) pair, a point that projects outside an image counting as the largest
difference. With raw sums, 1/(1 + ΣD) is ~1e-4 for any pose and, worse, rewards candidates
that push points out of view (fewer terms, smaller sum). Dividing the mean by a scale
(``hue_scale``, ``brightness_scale``: the residual expected at the true pose) keeps eq. 1's
1/(1 + D) shape while F spans (0, 1] and is ~0.5 per term at one "noise unit" of mismatch.
Hue is compared as a circular difference; points whose model saturation is below
``min_saturation`` carry no hue term (hue is undefined on grey). Brightness may be compared
after removing the per-camera mean difference (``brightness_zero_mean``), which makes the
fitness blind to the gain differences between the two cameras and to global light changes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit, prange

from vbm.camera._refraction_kernels import project_any, unproject_any

HUE_LEVELS = 256.0  # cv2.COLOR_BGR2HSV_FULL: hue 0..255 for 0..360°
HUE_MAX_DIFF = 128.0  # the largest circular hue difference, in those units
BRIGHT_MAX_DIFF = 255.0


@dataclass
class StereoImages:
    """One stereo frame prepared for sampling: hue, saturation and brightness planes (uint8) of both cameras.

    The planes may cover only a region of interest; ``left_origin``/``right_origin`` are the
    (x, y) image pixel of the planes' (0, 0), subtracted from every projection.
    """

    left_hue: np.ndarray
    left_bright: np.ndarray
    left_sat: np.ndarray
    right_hue: np.ndarray
    right_bright: np.ndarray
    left_bgr: np.ndarray
    left_origin: np.ndarray = field(default_factory=lambda: np.zeros(2))
    right_origin: np.ndarray = field(default_factory=lambda: np.zeros(2))


def prepare_planes(bgr: np.ndarray, blur_sigma_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hue (0..256 circular), saturation and brightness (0..255) planes (uint8 views) of a BGR image.

    The BGR image is blurred *before* the HSV conversion because averaging hue itself is wrong
    at the 0/360° seam; the blur widens the fitness basin so that the GA sees a slope from afar.
    The planes stay uint8 (the samplers interpolate in float): no per-frame conversions.
    """
    img = bgr if bgr.ndim == 3 else cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV_FULL)
    planes = cv2.split(hsv)
    return planes[0], planes[1], planes[2]


def prepare_stereo(left_bgr: np.ndarray, right_bgr: np.ndarray, blur_sigma_px: float,
                   roi_left: tuple[int, int, int, int] | None = None,
                   roi_right: tuple[int, int, int, int] | None = None) -> StereoImages:
    """Both cameras' planes for one frame (see :func:`prepare_planes`), optionally of ROIs (x0, y0, x1, y1).

    Only the regions the model can project into are blurred and converted: at 640×480 this
    halves the per-frame image work, which matters at 30 frames/s on two shared cores.
    """
    def crop(img: np.ndarray, roi) -> tuple[np.ndarray, np.ndarray]:
        if roi is None:
            return img, np.zeros(2)
        x0, y0, x1, y1 = roi
        return img[y0:y1, x0:x1], np.array([float(x0), float(y0)])

    lc, lo = crop(left_bgr, roi_left)
    rc, ro = crop(right_bgr, roi_right)
    lh, ls, lb = prepare_planes(lc, blur_sigma_px)
    rh, _, rb = prepare_planes(rc, blur_sigma_px)
    return StereoImages(lh, lb, ls, rh, rb, left_bgr, lo, ro)


@njit(cache=True, inline="always")
def _wrap_hue(d):
    """Signed circular hue difference in (−128, 128]."""
    if d > HUE_MAX_DIFF:
        d -= HUE_LEVELS
    elif d <= -HUE_MAX_DIFF:
        d += HUE_LEVELS
    return d


@njit(cache=True, inline="always")
def _bilinear_cell(h, w, u, v):
    """Top-left corner and fractions of the bilinear cell holding pixel (u, v); ok False outside."""
    if not (u >= 0.0 and v >= 0.0 and u <= w - 1.0 and v <= h - 1.0):
        return 0, 0, 0.0, 0.0, False
    x0 = min(int(u), w - 2)
    y0 = min(int(v), h - 2)
    return x0, y0, u - x0, v - y0, True


@njit(cache=True)
def sample_bilinear(img, u, v):
    """Bilinear sample of a float plane at pixel (u, v); (value, ok)."""
    h, w = img.shape
    x0, y0, ax, ay, ok = _bilinear_cell(h, w, u, v)
    if not ok:
        return 0.0, False
    i00 = float(img[y0, x0])
    i01 = float(img[y0, x0 + 1])
    i10 = float(img[y0 + 1, x0])
    i11 = float(img[y0 + 1, x0 + 1])
    a = i00 + ax * (i01 - i00)
    b = i10 + ax * (i11 - i10)
    return a + ay * (b - a), True


@njit(cache=True)
def sample_hue(img, u, v):
    """Bilinear sample of the circular hue plane: corners unwrapped around the top-left one."""
    h, w = img.shape
    x0, y0, ax, ay, ok = _bilinear_cell(h, w, u, v)
    if not ok:
        return 0.0, False
    h00 = float(img[y0, x0])
    h01 = h00 + _wrap_hue(float(img[y0, x0 + 1]) - h00)
    h10 = h00 + _wrap_hue(float(img[y0 + 1, x0]) - h00)
    h11 = h00 + _wrap_hue(float(img[y0 + 1, x0 + 1]) - h00)
    a = h00 + ax * (h01 - h00)
    b = h10 + ax * (h11 - h10)
    val = a + ay * (b - a)
    if val < 0.0:
        val += HUE_LEVELS
    elif val >= HUE_LEVELS:
        val -= HUE_LEVELS
    return val, True


@njit(cache=True)
def _camera_terms(M, c, pts, mh, mb, mw, code, p, hp, hue, bright, origin, margin, dbuf, okbuf, off):
    """Hue and brightness difference sums of the model seen by one camera under X_cam = M X + c.

    Returns (sum |ΔH| w, sum w, sum |ΔB| (after the optional mean removal is done by the caller),
    number in view); ΔB per point is left in ``dbuf`` with validity in ``okbuf``. ``off`` [N,2]:
    pixel offsets added to each point's projection (``exact_offsets``), or [0,2] for none.
    """
    n = pts.shape[0]
    h, w = hue.shape
    has_off = off.shape[0] == n
    sh = 0.0
    sw = 0.0
    nin = 0
    for i in range(n):
        X = M[0, 0] * pts[i, 0] + M[0, 1] * pts[i, 1] + M[0, 2] * pts[i, 2] + c[0]
        Y = M[1, 0] * pts[i, 0] + M[1, 1] * pts[i, 1] + M[1, 2] * pts[i, 2] + c[1]
        Z = M[2, 0] * pts[i, 0] + M[2, 1] * pts[i, 1] + M[2, 2] * pts[i, 2] + c[2]
        u, v, ok = project_any(code, p, hp, X, Y, Z)
        if has_off:
            u += off[i, 0]
            v += off[i, 1]
        u -= origin[0]
        v -= origin[1]
        if ok:
            ok = u >= margin and v >= margin and u <= w - 1.0 - margin and v <= h - 1.0 - margin
        okbuf[i] = ok
        if not ok:
            dbuf[i] = 0.0
            sh += mw[i] * HUE_MAX_DIFF
            sw += mw[i]
            continue
        nin += 1
        b, _ = sample_bilinear(bright, u, v)
        dbuf[i] = b - mb[i]
        if mw[i] > 0.0:
            hv, _ = sample_hue(hue, u, v)
            sh += mw[i] * abs(_wrap_hue(hv - mh[i]))
            sw += mw[i]
    return sh, sw, nin


@njit(cache=True)
def _brightness_sum(dbuf, okbuf, zero_mean):
    """Σ|ΔB| over points in view (minus their mean if ``zero_mean``) plus the out-of-view penalty."""
    n = dbuf.shape[0]
    mean = 0.0
    k = 0
    for i in range(n):
        if okbuf[i]:
            mean += dbuf[i]
            k += 1
    if zero_mean and k > 0:
        mean /= k
    else:
        mean = 0.0
    s = 0.0
    for i in range(n):
        if okbuf[i]:
            s += abs(dbuf[i] - mean)
        else:
            s += BRIGHT_MAX_DIFF
    return s


def gene_transforms(genes: np.ndarray, R_LH: np.ndarray, t_LH: np.ndarray, R_RL: np.ndarray,
                    t_RL: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-gene (M_L[P,3,3], c_L[P,3], M_R, c_R) with X_cam = M X_m + c for model points X_m in Σ_H(m).

    X_n = Rz(ε3)ᵀ (X_m − t) (the inverse of eq. 4's ᵐT_n), X_L = R_LH X_n + t_LH, X_R = R_RL X_L + t_RL.
    """
    c, s = np.cos(genes[:, 3]), np.sin(genes[:, 3])
    Rzt = np.zeros((len(genes), 3, 3))
    Rzt[:, 0, 0], Rzt[:, 0, 1], Rzt[:, 1, 0], Rzt[:, 1, 1], Rzt[:, 2, 2] = c, s, -s, c, 1.0
    ML = R_LH @ Rzt
    cL = t_LH - np.einsum("pij,pj->pi", ML, genes[:, :3])
    MR = R_RL @ ML
    cR = cL @ R_RL.T + t_RL
    return (np.ascontiguousarray(ML), np.ascontiguousarray(cL), np.ascontiguousarray(MR),
            np.ascontiguousarray(cR))


@njit(cache=True, parallel=True)
def population_fitness_kernel(ML, cL, MR, cR, pts, mh, mb, mw, code_l, p_l, h_l, code_r, p_r, h_r, lh, lb, rh, rb,
                              lo, ro, hue_scale, bright_scale, zero_mean, margin, off_l, off_r):
    """F = (F_H + F_B)/2 (eq. 1) of P candidates given as per-camera transforms; (F[P], in-view fraction[P]).

    ``pts`` [N,3] are the model points in Σ_H(m), ``mh, mb, mw`` their hue, brightness and hue
    weight. Eq. 2–3 differences are taken in both images (S(φ) = left ∪ right projections).
    ``h_l``/``h_r``: the cameras' flat-port housings (empty: central lens), projected exactly;
    ``off_l``/``off_r`` [N,2] per-point pixel offsets ([0,2]: none), see ``exact_offsets``.
    """
    P = ML.shape[0]
    n = pts.shape[0]
    F = np.empty(P)
    frac = np.empty(P)
    dbuf = np.empty((P, n))
    okbuf = np.empty((P, n), dtype=np.bool_)
    for j in prange(P):
        shl, swl, nl = _camera_terms(ML[j], cL[j], pts, mh, mb, mw, code_l, p_l, h_l, lh, lb, lo, margin, dbuf[j], okbuf[j], off_l)
        sbl = _brightness_sum(dbuf[j], okbuf[j], zero_mean)
        shr, swr, nr = _camera_terms(MR[j], cR[j], pts, mh, mb, mw, code_r, p_r, h_r, rh, rb, ro, margin, dbuf[j], okbuf[j], off_r)
        sbr = _brightness_sum(dbuf[j], okbuf[j], zero_mean)
        sw = swl + swr
        dh = (shl + shr) / sw if sw > 0.0 else 0.0   # eq. 2, mean over S(φ)
        db = (sbl + sbr) / (2.0 * n)                  # eq. 3, mean over S(φ)
        fh = 1.0 / (1.0 + dh / hue_scale)
        fb = 1.0 / (1.0 + db / bright_scale)
        F[j] = 0.5 * (fh + fb) if sw > 0.0 else fb    # eq. 1
        frac[j] = (nl + nr) / (2.0 * n)
    return F, frac


def population_fitness(genes, pts, mh, mb, mw, R_LH, t_LH, R_RL, t_RL, code_l, p_l, code_r, p_r,
                       lh, lb, rh, rb, hue_scale, bright_scale, zero_mean, margin, lo=None, ro=None,
                       h_l=None, h_r=None, corrected=None):
    """F of every gene [P,4] = (x, y, z, ε3) in one call; (F[P], in-view fraction[P]).

    ``lo``/``ro`` are the image pixels of the planes' origins when they cover only a ROI;
    ``h_l``/``h_r`` the flat-port housings (``RigGeometry.h_l``; None: central lenses).
    ``corrected``: ``(left, right)`` :class:`CorrectedCamera` (or None for a central lens) — that
    camera is projected through its central model plus per-point offsets instead of exactly.
    """
    h_l = np.zeros(0) if h_l is None else np.ascontiguousarray(h_l, dtype=float)
    h_r = np.zeros(0) if h_r is None else np.ascontiguousarray(h_r, dtype=float)
    lo = np.zeros(2) if lo is None else np.asarray(lo, dtype=float)
    ro = np.zeros(2) if ro is None else np.asarray(ro, dtype=float)
    ML, cL, MR, cR = gene_transforms(np.asarray(genes, dtype=float).reshape(-1, 4), R_LH, t_LH, R_RL, t_RL)
    off_l = off_r = np.zeros((0, 2))
    cc_l, cc_r = corrected if corrected is not None else (None, None)
    if cc_l is not None:   # X_central = X_lens − c·e_z: the central model's own frame
        code_l, p_l, h_l, off_l = cc_l.code, cc_l.params, np.zeros(0), cc_l.offsets
        cL = cL - np.array([0.0, 0.0, cc_l.axial_offset_m])
    if cc_r is not None:
        code_r, p_r, h_r, off_r = cc_r.code, cc_r.params, np.zeros(0), cc_r.offsets
        cR = cR - np.array([0.0, 0.0, cc_r.axial_offset_m])
    return population_fitness_kernel(ML, cL, MR, cR, pts, mh, mb, mw, code_l, p_l, h_l, code_r, p_r, h_r,
                                     lh, lb, rh, rb, lo, ro, float(hue_scale), float(bright_scale),
                                     bool(zero_mean), float(margin), off_l, off_r)


@dataclass
class CorrectedCamera:
    """A flat-port camera as the GA's fitness sees it: its central model (kernel ``code``/``params``,
    projection centre ``axial_offset_m`` along the axis) plus ``offsets`` [N,2], each model
    point's exact pixel minus the central model's, taken at one pose (``exact_offsets``).

    The offsets are sub-pixel over the depth range and change with the pose by far less than a
    pixel across the GA's search box (a few cm, a few degrees), so the fitness keeps the exact
    refraction's optimum while every projection is a central one (the exact one solves for the
    refraction angle per point: ~2.4x the cost of the whole fitness, seed b2fa07b's figures).
    """

    code: int
    params: np.ndarray
    axial_offset_m: float
    offsets: np.ndarray


def exact_offsets(camera, approx, X_cam: np.ndarray) -> np.ndarray:
    """Per-point pixel offsets [N,2]: the flat-port ``camera``'s exact projection of lens-frame
    points ``X_cam`` [N,3] minus its central model's (``approx``, a ``CentralApproximation``);
    0 where either cannot project (those points are out of view under the exact model too)."""
    X = np.asarray(X_cam, float).reshape(-1, 3)
    u_e, ok_e = camera.project(X)
    u_c, ok_c = approx.camera.project(X - np.array([0.0, 0.0, approx.axial_offset_m]))
    d = u_e - u_c
    good = ok_e & ok_c & np.all(np.isfinite(d), axis=1)
    return np.ascontiguousarray(np.where(good[:, None], d, 0.0))


@njit(cache=True, parallel=True)
def depth_fitness(depths, A, B, mh, mb, mw, M_RH, c_RH, code_r, p_r, h_r, rh, rb, ro,
                  hue_scale, bright_scale, zero_mean, margin):
    """Fitness [K] of the model placed on the seabed plane z_H = depth for each candidate depth [K].

    The model points on that plane are ``A + B·depth`` [N,3] in Σ_H (left-camera rays met by
    the plane), seen by the right camera ``X_R = M_RH X_H + c_RH``: the stereo measurement of
    the seabed distance when a new model is made (the paper's "z from the right camera").
    """
    K = depths.shape[0]
    n = A.shape[0]
    F = np.empty(K)
    no_offsets = np.zeros((0, 2))
    for k in prange(K):
        pts = A + B * depths[k]
        dbuf = np.empty(n)
        okbuf = np.empty(n, dtype=np.bool_)
        sh, sw, _ = _camera_terms(M_RH, c_RH, pts, mh, mb, mw, code_r, p_r, h_r, rh, rb, ro, margin, dbuf, okbuf,
                                  no_offsets)
        sb = _brightness_sum(dbuf, okbuf, zero_mean)
        dh = sh / sw if sw > 0.0 else 0.0
        db = sb / n
        fh = 1.0 / (1.0 + dh / hue_scale)
        fb = 1.0 / (1.0 + db / bright_scale)
        F[k] = 0.5 * (fh + fb) if sw > 0.0 else fb
    return F


@njit(cache=True, parallel=True)
def point_depths(depths, A, B, px_l, lb, lo, M_RH, c_RH, R_HL, t_HL, code_l, p_l, h_l, code_r, p_r, h_r,
                 rb, ro, radius, step, margin):
    """Per-point plane sweep: for each model point the depth [K candidates] whose small patch
    (a (2r+1)² grid of left pixels, ``step`` px apart, carried to the plane z_H = d through its
    ray and into the right image) matches best by zero-mean SAD of brightness.

    Returns (best depth [N] (NaN where no candidate was in view), cost at the best [N],
    second-best cost away from the best's neighbours [N]) for a distinctiveness test.
    ``px_l`` [N,2] are left pixels; A, B their plane rays (X_H = A + B d) in Σ_H; ``h_l``/``h_r``
    the cameras' flat-port housings (empty: central lens).
    """
    n = A.shape[0]
    K = depths.shape[0]
    w = 2 * radius + 1
    best_d = np.full(n, np.nan)
    best_c = np.full(n, np.inf)
    second_c = np.full(n, np.inf)
    central = h_l.shape[0] == 0
    for i in prange(n):
        # left patch: values, and the patch pixels' rays in Σ_H. A central lens: one exact
        # unprojection for the centre, its neighbours a few px away by the local pinhole step
        # (du/fx, dv/fy), exact to well under 0.01 px for any lens smooth over the patch. Behind
        # a flat port every patch pixel's ray is unprojected exactly (its origin is on the glass)
        vals = np.empty(w * w)
        rays = np.empty((w * w, 3))
        orgs = np.empty((w * w, 3))
        ok_l = True
        _, _, _, dxr, dyr, dzr, okr = unproject_any(code_l, p_l, h_l, px_l[i, 0], px_l[i, 1])
        if not okr:
            continue
        x0 = dxr / dzr
        y0 = dyr / dzr
        k = 0
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                u = px_l[i, 0] + dx * step
                v = px_l[i, 1] + dy * step
                b, ok = sample_bilinear(lb, u - lo[0], v - lo[1])
                if not ok:
                    ok_l = False
                vals[k] = b
                if central:
                    ox, oy, oz = 0.0, 0.0, 0.0
                    lx, ly, lz = x0 + dx * step / p_l[0], y0 + dy * step / p_l[1], 1.0
                else:
                    ox, oy, oz, lx, ly, lz, okp = unproject_any(code_l, p_l, h_l, u, v)
                    if not okp:
                        ok_l = False
                        ox, oy, oz, lx, ly, lz = 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
                for r in range(3):
                    rays[k, r] = R_HL[r, 0] * lx + R_HL[r, 1] * ly + R_HL[r, 2] * lz
                    orgs[k, r] = R_HL[r, 0] * ox + R_HL[r, 1] * oy + R_HL[r, 2] * oz + t_HL[r]
                k += 1
        if not ok_l:
            continue
        mean_l = vals.mean()
        costs = np.full(K, np.inf)
        for j in range(K):
            d = depths[j]
            if not (d > t_HL[2]):
                continue
            s = 0.0
            rv = np.empty(w * w)
            good = True
            for q in range(w * w):
                if rays[q, 2] <= 1e-9:
                    good = False
                    break
                lam = (d - orgs[q, 2]) / rays[q, 2]
                if not (lam > 0.0):
                    good = False
                    break
                X = orgs[q, 0] + lam * rays[q, 0]
                Y = orgs[q, 1] + lam * rays[q, 1]
                Z = d
                XR = M_RH[0, 0] * X + M_RH[0, 1] * Y + M_RH[0, 2] * Z + c_RH[0]
                YR = M_RH[1, 0] * X + M_RH[1, 1] * Y + M_RH[1, 2] * Z + c_RH[1]
                ZR = M_RH[2, 0] * X + M_RH[2, 1] * Y + M_RH[2, 2] * Z + c_RH[2]
                u, v, ok = project_any(code_r, p_r, h_r, XR, YR, ZR)
                if not ok:
                    good = False
                    break
                b, ok = sample_bilinear(rb, u - ro[0], v - ro[1])
                if not ok:
                    good = False
                    break
                rv[q] = b
            if not good:
                continue
            mean_r = rv.mean()
            for q in range(w * w):
                s += abs((vals[q] - mean_l) - (rv[q] - mean_r))
            costs[j] = s / (w * w)
        jb = -1
        cb = np.inf
        for j in range(K):
            if costs[j] < cb:
                cb = costs[j]
                jb = j
        if jb < 0:
            continue
        c2 = np.inf
        for j in range(K):
            if abs(j - jb) > 1 and costs[j] < c2:
                c2 = costs[j]
        d = depths[jb]
        if 0 < jb < K - 1 and np.isfinite(costs[jb - 1]) and np.isfinite(costs[jb + 1]):
            den = costs[jb - 1] - 2.0 * costs[jb] + costs[jb + 1]
            if den > 0:
                d += 0.5 * (costs[jb - 1] - costs[jb + 1]) / den * (depths[1] - depths[0])
        best_d[i] = d
        best_c[i] = cb
        second_c[i] = c2
    return best_d, best_c, second_c


