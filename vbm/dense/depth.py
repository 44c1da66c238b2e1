"""Depth of every pixel of a keyframe from posed neighbour frames: plane sweep with ZNCC.

The images are first resampled into a *virtual pinhole* camera (``VirtualCamera``): for a
central lens model that is exact undistortion; for a flat port it is the port's central
approximation (``FlatPortCamera.central_approximation``), whose error is a few hundredths of
a pixel near the working distance — small enough to *search* along its epipolar lines. The
sweep (Collins 1996; Gallup et al. 2007) tests fronto-parallel planes, equally spaced in
inverse depth, by warping each neighbour with the plane's homography
``H = K (R + t nᵀ / d) K⁻¹`` and scoring a window's zero-mean normalised cross-correlation
(robust to the gain and backscatter differences between views under water). The score is
tracked plane by plane (no cost volume is held), the winner refined by a parabola.

Confidence is multi-view consistency: a plane's joint score is the mean ZNCC of the neighbours
that see the pixel there, scored only where at least ``min_views`` do, and a depth is kept
only when at least ``min_views`` neighbours prefer (each on its own) a plane within
``consistency_planes`` of the joint winner, the joint ZNCC is high and the window has texture.
With two neighbours that is both (every view must agree); with more, a neighbour that does not
see the pixel (the image's leading or trailing band along the track) or is occluded there no
longer vetoes it (COLMAP's geometric-consistency filter keeps a depth seen consistently by 2).

Geometry is then exact: with a non-central camera (flat port), each match — the keyframe's
raw pixel and the neighbours' raw pixels at the winning plane — is triangulated from the
camera's exact refracted rays (least squares over all rays), so the depth carries no
approximation error.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.camera.base import CameraModel
from vbm.dense._sweep_kernels import keep_best_plane, score_neighbour
from vbm.errors import DataError


@dataclass
class VirtualCamera:
    """The pinhole of the depth images and the resampling from the raw images into it."""

    K: np.ndarray            # 3×3 of the depth images
    width: int
    height: int
    map_x: np.ndarray        # [h,w] float32 raw-image x of each virtual pixel (cv2.remap)
    map_y: np.ndarray
    valid: np.ndarray        # [h,w] bool: the virtual pixel comes from inside the raw image
    exact: CameraModel       # the run's camera (exact rays)
    search: CameraModel      # the central model the search uses (= exact for central cameras)
    rays_o: np.ndarray | None   # [h*w,3] exact ray origins (camera frame) of each pixel; None if central
    rays_d: np.ndarray | None   # [h*w,3] exact unit directions

    @property
    def f(self) -> float:
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def remap(self, image: np.ndarray) -> np.ndarray:
        """A raw image resampled into the virtual camera (bilinear)."""
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def virtual_camera(camera: CameraModel, scale: float, working_distance: float | None,
                   exact_rays: bool = True) -> VirtualCamera:
    """The virtual pinhole for ``camera`` at ``scale`` × its resolution (see module docstring).

    ``exact_rays`` keeps a non-central camera's exact rays for triangulation; they are metric,
    so poses must then be metric too.
    """
    if camera.is_central:
        search = camera
    else:
        if working_distance is None or not working_distance > 0:
            raise DataError("a flat-port camera needs the run's working distance to set up its depth search",
                            field="working_distance")
        search, _ = camera.central_approximation(float(working_distance))
    w, h = int(round(camera.width * scale)), int(round(camera.height * scale))
    sx, sy = w / camera.width, h / camera.height
    # pixel centres: u_v + 0.5 = s (u + 0.5)
    K = np.array([[search.fx * sx, 0, (search.cx + 0.5) * sx - 0.5],
                  [0, search.fy * sy, (search.cy + 0.5) * sy - 0.5], [0, 0, 1.0]])
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    xy = np.stack([(uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1]], axis=1)
    raw = search.distort(xy)
    ok = np.all(np.isfinite(raw), axis=1) & camera.in_image(np.nan_to_num(raw, nan=-1e9), margin=0.0)
    raw = np.where(ok[:, None], raw, -1.0)
    map_x = raw[:, 0].reshape(h, w).astype(np.float32)
    map_y = raw[:, 1].reshape(h, w).astype(np.float32)
    rays_o = rays_d = None
    if not camera.is_central and exact_rays:
        o, d = camera.unproject(raw)
        bad = ~(np.all(np.isfinite(o), axis=1) & np.all(np.isfinite(d), axis=1))
        ok &= ~bad
        rays_o = np.where(bad[:, None], 0.0, o).astype(np.float64)
        rays_d = np.where(bad[:, None], [0.0, 0.0, 1.0], d).astype(np.float64)
    return VirtualCamera(K, w, h, map_x, map_y, ok.reshape(h, w), camera, search, rays_o, rays_d)


@dataclass
class DepthMap:
    """One keyframe's depth: camera-frame points of the valid pixels and the depth image."""

    depth: np.ndarray         # [h,w] float32 z in the keyframe's (virtual) camera frame, NaN = no depth
    points_cam: np.ndarray    # [M,3] camera-frame points of the valid pixels (exact geometry)
    pixels: np.ndarray        # [M] flat indices of the valid pixels
    score: np.ndarray         # [M] joint ZNCC of each kept depth
    n_planes: int
    depth_range: tuple[float, float]

    def depth_step(self, z: float) -> float:
        """The depth between two adjacent sweep planes at depth ``z``: z² Δ(1/z)."""
        near, far = self.depth_range
        return float(z) ** 2 * (1.0 / near - 1.0 / far) / max(self.n_planes - 1, 1)


def _box(img: np.ndarray, win: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (win, win), normalize=True, borderType=cv2.BORDER_REPLICATE)


def _plane_homographies(K: np.ndarray, R: np.ndarray, t: np.ndarray, inv_depths: np.ndarray) -> np.ndarray:
    """H_k = K (R + t nᵀ w_k) K⁻¹ for fronto-parallel planes z = 1/w_k (keyframe → neighbour)."""
    Kinv = np.linalg.inv(K)
    n = np.array([0.0, 0.0, 1.0])
    H = K @ (R[None] + inv_depths[:, None, None] * np.outer(t, n)[None]) @ Kinv
    return H


def plane_sweep(ref: np.ndarray, neighbours: list[np.ndarray], T_nr: list[np.ndarray], vcam: VirtualCamera,
                depth_range: tuple[float, float], cfg: dict[str, Any]) -> DepthMap:
    """Depth of the keyframe image ``ref`` (grey, virtual camera) from ``neighbours`` (same camera).

    ``T_nr[j]`` maps keyframe-camera coordinates to neighbour j's (4×4, rigid; run units).
    ``depth_range`` (near, far) in the same units. Returns a ``DepthMap`` (see class).
    """
    h, w = ref.shape
    win = int(cfg.get("window_px", 7)) | 1
    z_near, z_far = map(float, depth_range)
    if not (0 < z_near < z_far):
        raise DataError(f"bad depth range {z_near:g}..{z_far:g}", field="depth_range")
    # planes: at most plane_step_px of disparity between neighbours, for the widest baseline
    Rs = [T[:3, :3] for T in T_nr]
    ts = [T[:3, 3] for T in T_nr]
    b = max(float(np.linalg.norm(t)) for t in ts)
    span_px = vcam.f * b * (1.0 / z_near - 1.0 / z_far)
    n_planes = int(np.clip(np.ceil(span_px / float(cfg.get("plane_step_px", 0.75))) + 1, 8,
                           int(cfg.get("max_planes", 192))))
    inv = np.linspace(1.0 / z_far, 1.0 / z_near, n_planes)
    dw = inv[1] - inv[0]

    I = ref.astype(np.float32)
    mu = _box(I, win)
    var = np.maximum(_box(I * I, win) - mu * mu, 0.0)
    texture = np.sqrt(var) >= float(cfg.get("min_texture", 2.0))
    J = len(neighbours)
    min_views = max(1, min(int(cfg.get("min_views", 2)), J))
    Hs = [_plane_homographies(vcam.K, R, t, inv) for R, t in zip(Rs, ts)]
    nan = np.float32(np.nan)
    best = np.full((h, w), -np.inf, np.float32)
    best_k = np.full((h, w), -1, np.int32)
    left = np.full((h, w), np.nan, np.float32)
    right = np.full((h, w), np.nan, np.float32)
    prev = np.full((h, w), np.nan, np.float32)
    own_best = [np.full((h, w), -np.inf, np.float32) for _ in range(J)]
    own_k = [np.full((h, w), -1, np.int32) for _ in range(J)]
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    eps = np.float32(1e-3)
    ones = np.ones((h, w), np.uint8)
    total = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.float32)
    for k in range(n_planes):
        total.fill(0.0)
        count.fill(0.0)
        for j in range(J):
            Hk = Hs[j][k]
            Wp = cv2.warpPerspective(neighbours[j], Hk, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
            inside = cv2.warpPerspective(ones, Hk, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
            # one 3-channel box filter gives E[W], E[W²], E[IW] over the window
            m = _box(cv2.merge([Wp, Wp * Wp, I * Wp]), win)
            score_neighbour(m, mu, var, inside, own_best[j], own_k[j], total, count, k, eps)
        # the mean over the neighbours that see the pixel at this plane (at least min_views of them)
        keep_best_plane(total, count, best, best_k, left, right, prev, k, min_views)
    # parabola through (k−1, k, k+1) of the joint score
    denom = left - 2 * best + right
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.where(np.isfinite(denom) & (denom < 0), 0.5 * (left - right) / denom, 0.0)
    off = np.clip(off, -0.5, 0.5)
    interior = (best_k > 0) & (best_k < n_planes - 1)
    keep = interior & texture & vcam.valid & (best >= float(cfg.get("min_zncc", 0.6)))
    tol = float(cfg.get("consistency_planes", 1.5))
    agree = np.zeros((h, w), np.int32)
    for j in range(J):
        has = own_best[j] > -1.0
        agree += has & (np.abs(own_k[j] - best_k) <= tol)
    keep &= agree >= min_views
    bpx = int(cfg.get("border_px", 4))
    if bpx > 0:
        keep[:bpx], keep[-bpx:], keep[:, :bpx], keep[:, -bpx:] = False, False, False, False
    invd = inv[0] + (best_k + off) * dw
    depth = np.where(keep, 1.0 / np.where(keep, invd, 1.0), np.nan).astype(np.float32)

    pix = np.flatnonzero(keep.ravel())
    uv = np.stack([pix % w, pix // w], axis=1).astype(float)
    zk = depth.ravel()[pix].astype(float)
    Kinv = np.linalg.inv(vcam.K)
    P = (np.column_stack([uv, np.ones(len(uv))]) @ Kinv.T) * zk[:, None]
    if vcam.rays_o is not None and len(pix):
        P = _exact_points(P, pix, uv, Rs, ts, vcam)
        good = np.all(np.isfinite(P), axis=1) & (P[:, 2] > 0)
        pix, P, zk = pix[good], P[good], zk[good]
        depth = np.full((h, w), np.nan, np.float32)
        depth.ravel()[pix] = P[:, 2]
    return DepthMap(depth, P, pix, best.ravel()[pix], n_planes, (z_near, z_far))


def _exact_points(P: np.ndarray, pix: np.ndarray, uv: np.ndarray, Rs: list[np.ndarray], ts: list[np.ndarray],
                  vcam: VirtualCamera) -> np.ndarray:
    """Least-squares intersection of the exact rays of the keyframe pixel and its matches (camera frame).

    The match in neighbour j is where the search model puts the winning point; its raw pixel's
    exact ray is brought into the keyframe's frame (X_r = Rᵀ (X_n − t)).
    """
    o_list = [vcam.rays_o[pix]]
    d_list = [vcam.rays_d[pix]]
    K = vcam.K
    for R, t in zip(Rs, ts):
        Xn = P @ R.T + t
        with np.errstate(invalid="ignore", divide="ignore"):
            xy = Xn[:, :2] / Xn[:, 2:3]
        raw = vcam.search.distort(xy)
        ok = np.all(np.isfinite(raw), axis=1) & vcam.exact.in_image(np.nan_to_num(raw, nan=-1e9))
        o, d = vcam.exact.unproject(np.where(ok[:, None], raw, 0.0))
        o = (o - t) @ R          # Rᵀ (o − t), row vectors
        d = d @ R
        bad = ~ok | ~np.all(np.isfinite(o), axis=1) | ~np.all(np.isfinite(d), axis=1)
        o[bad] = 0.0
        d[bad] = 0.0             # a zero direction drops out of the normal equations below
        o_list.append(o)
        d_list.append(d)
    A = np.zeros((len(pix), 3, 3))
    bvec = np.zeros((len(pix), 3))
    eye = np.eye(3)
    n_rays = np.zeros(len(pix))
    for o, d in zip(o_list, d_list):
        has = np.any(d != 0, axis=1)
        M = eye[None] - d[:, :, None] * d[:, None, :]
        M[~has] = 0.0
        A += M
        bvec += np.einsum("nij,nj->ni", M, o)
        n_rays += has
    out = np.full_like(P, np.nan)
    ok = n_rays >= 2
    if ok.any():
        det = np.linalg.det(A[ok])
        good = np.abs(det) > 1e-12
        idx = np.flatnonzero(ok)[good]
        out[idx] = np.linalg.solve(A[idx], bvec[idx][:, :, None])[:, :, 0]
    return out
