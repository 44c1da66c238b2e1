"""Offline refinement after the last frame: long tracks from a re-matching pass, one BA, every pose refined.

Tracking keeps a point only in the keyframes where KLT happened to follow it, so tracks are
short (a few keyframes) and the non-keyframes, which saw the same points, add nothing to the
map. Recorded input can be read again, so after the last frame (COLMAP-style, offline):

1. every frame — keyframes and the frames between them — is re-read and every map point seen
   by a nearby keyframe is projected into it with the frame's tracked pose and searched there
   by Lucas–Kanade from that keyframe's image, seeded at the projection (guided search;
   ORB-SLAM's SearchByProjection with KLT in place of the descriptor window). A find far from
   the projection is rejected; so is one the refined frame pose does not explain;
   At each keyframe, before its frames are searched, corners away from its points that the
   previous keyframe also sees become new points (``vbm.slam.densify``, ``new_points``);
   a frame that sees again a place mapped long before (a survey's next line, its return to the
   start) is also searched from the older keyframes seeing most of its view (``_Revisits``);
2. a point re-found in a keyframe at another point's observation is the same point: the two are
   fused (ORB-SLAM's Fuse);
3. one global BA (pycolmap) over all keyframes with all their observations plus an evenly
   spread subset of the non-keyframes with theirs (bounded problem size on long dives);
4. every frame's pose is refined against the final map (motion-only LM on its observations).

A non-keyframe outside the BA needs its observations for its own pose only (step 4): it is
searched after the pass, while the local-BA child solves step 3 on one core (``defer_mb``).

Each map of the atlas is refined on its own: a frame is searched only from the keyframes of
the map its pose is in (after merges), with that map's points, and each map's first keyframe
holds its gauge in the BA. A frame the pass cannot re-locate keeps its tracked pose — a posed
frame never becomes unposed.

Memory stays bounded: the pass keeps a few keyframe images and the frames waiting for the
next keyframe (per map); observations of at most ``max_stored_frames`` frames are kept (evenly spread).
"""
from __future__ import annotations

import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, Iterable

import cv2
import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from vbm.geometry.lie import pose_inverse
from vbm.slam.densify import add_new_points, find_new_points
from vbm.slam.loop_closing import fuse_points
from vbm.slam.map import Map
from vbm.slam.optimizer import BAProblem, apply_solution, solve_problem
from vbm.slam.tracking import project


_HOMOGRAPHY_POINTS = 300     # points a keyframe-to-frame homography is fitted to at most (``_Matcher._homography``)
_AFFINE_MARGIN = 0.8         # no homography fit when the points' affine map changes the view by less than this x the
                             # warp limit (``_Matcher._homography``)


@dataclass
class _Item:
    """A frame waiting to be re-matched."""

    rec: int                 # index into the records
    frame: int               # video frame index
    gray: np.ndarray | None  # the image searched (``search_image``); None until ``prepared`` is normalised
    T_cw: np.ndarray
    kf: int                  # keyframe id, or −1
    segment: int             # the map the frame's pose is in (its reference keyframe's, after merges)
    prepared: np.ndarray | None = None   # tracking's grey image, normalised into ``gray`` where it is searched


def frame_poses(slam: Any) -> tuple[list[np.ndarray | None], np.ndarray]:
    """World→camera pose of every record (None without one) and its segment (−1 without a pose).

    As tracking recorded it: relative to the reference keyframe, whose pose has since moved with
    BA and loop corrections (translation rescaled by the Sim(3) scale gained since).
    """
    out: list[np.ndarray | None] = []
    seg = np.full(len(slam.records), -1)
    for i, r in enumerate(slam.records):
        kp = slam.keyframe_pose(r.ref_kf) if (r.T_c_ref is not None and r.ref_kf >= 0) else None
        if kp is None:
            out.append(None)
            continue
        T_kf, s, scale_now = kp
        T_rel = r.T_c_ref.copy()
        T_rel[:3, 3] *= scale_now / r.ref_scale
        out.append(T_rel @ T_kf)
        seg[i] = s
    return out, seg


def map_statistics(m: Map, f: float, frame_obs: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                   frame_T: dict[int, np.ndarray] | None = None, refraction: Any = None) -> dict[str, float]:
    """Reprojection RMS (px), observation counts and mean track length of the map (and frames).

    With ``refraction`` the residuals are the exact flat-port ones (observations corrected).

    Track length: keyframes observing an alive point with ≥ 2 observations, averaged over those
    points; with frame observations also the frames (keyframes included) that observe it.
    """
    n_obs = m.n_observations()
    alive = m.alive[: m.n_points] & (n_obs >= 2)
    sq, n_kf_obs = 0.0, 0
    for kf in m.keyframes.values():
        if not len(kf.pids):
            continue
        sel = alive[kf.pids]
        xp, z = project(kf.T_cw, m.xyz[kf.pids[sel]])
        xo = kf.xn[sel] if refraction is None else refraction.correct_keyframe(kf.T_cw, m.xyz[kf.pids[sel]],
                                                                                kf.xn[sel])
        e = np.sum(((xp - xo) * f) ** 2, axis=1)
        e = e[np.isfinite(e) & (z > 0)]
        sq += float(e.sum())
        n_kf_obs += len(e)
    out = {"keyframes": len(m.keyframes), "points": int(alive.sum()), "keyframe_observations": n_kf_obs,
           "mean_track_length_keyframes": round(n_kf_obs / max(1, int(alive.sum())), 3)}
    n_fr = 0
    if frame_obs:
        per_point = np.zeros(m.n_points, np.int64)
        for i, (pid, xn) in frame_obs.items():
            T = frame_T.get(i) if frame_T else None
            sel = alive[pid]
            per_point[pid[sel]] += 1
            n_fr += int(sel.sum())
            if T is not None:
                xp, z = project(T, m.xyz[pid[sel]])
                xo = xn[sel] if refraction is None else refraction.correct_keyframe(T, m.xyz[pid[sel]], xn[sel])
                e = np.sum(((xp - xo) * f) ** 2, axis=1)
                e = e[np.isfinite(e) & (z > 0)]
                sq += float(e.sum())
        out["frame_observations"] = n_fr
        out["mean_track_length_frames"] = round(float(per_point[alive].mean()) if alive.any() else 0.0, 3)
    else:
        out["frame_observations"] = 0
    out["reprojection_rms_px"] = round(float(np.sqrt(sq / max(1, n_kf_obs + n_fr))), 4)
    return out


class _Matcher:
    """Guided KLT search of map points from nearby keyframe images into a frame."""

    def __init__(self, slam: Any, cfg: dict[str, Any], approximated: bool = False):
        self.m: Map = slam.map
        self.fe = slam.fe
        k = slam.cfg["klt"]
        w = int(cfg["klt_window"])
        self.win = (w, w)
        self.levels = int(cfg["klt_levels"])
        self.criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(k["iterations"]), float(k["eps"]))
        self.max_error = float(k["max_error"])
        self.radius = float(cfg["search_radius_px"])
        self.margin = float(cfg["margin_px"])
        self.f = float(self.fe.f)
        self.reference = str(cfg["reference"])
        self.remeasure = bool(cfg["remeasure_keyframes"])
        # a flat port tracked through its central approximation is warped as that central camera
        # too unless warp_central_approximation is off (the model's error grows with the spread of
        # viewing directions a track covers, which the warp widens; on, measured better: d4a38a6)
        self.warp_min_change = float(cfg["warp_min_change"]) \
            if (not approximated or bool(cfg["warp_central_approximation"])) else 0.0
        self.n_warped = 0
        self._count_lock = threading.Lock()     # match() runs in several threads (refinement.threads)
        self.max_points = int(cfg["max_points_per_frame"])
        self.grid = (int(slam.cfg["frontend"]["orb"]["grid_cols"]), int(slam.cfg["frontend"]["orb"]["grid_rows"]))
        if self.reference not in ("first", "nearest"):
            from vbm.errors import ConfigError
            raise ConfigError(f"expected first or nearest, got {self.reference!r}", field="refinement.reference")

    def match(self, item: _Item, refs: list[tuple[int, int, np.ndarray]],
              radius_factor: float = 1.0, levels: int | None = None,
              executor: ThreadPoolExecutor | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(point ids, normalised coordinates) re-found in ``item``; refs are (kf id, frame, grey image).

        A keyframe's own points are searched too when ``remeasure_keyframes`` (their observation
        is measured again from the same patch as every other observation of the point).
        ``levels``: KLT pyramid levels (default ``klt_levels``). ``executor``: idle threads the
        searches from the reference images are spread over (not one of its own threads)."""
        m = self.m
        own = set(m.keyframes[item.kf].pids.tolist()) if item.kf >= 0 and item.kf in m.keyframes else set()
        taken = np.zeros(m.n_points, bool)
        if own and not self.remeasure:
            taken[np.fromiter(own, np.int64, len(own))] = True
        # each point is searched once, from one keyframe image: the oldest in memory that sees it
        # (the anchor tracking's KLT refinement used too, so all of a point's observations measure
        # the same patch) or the nearest in time (the least change of viewpoint)
        order = (lambda r: r[1]) if self.reference == "first" else (lambda r: (abs(r[1] - item.frame), r[1]))
        cand = []                                   # (ref image, point ids, ref px, predicted px)
        for k, frame, img in sorted(refs, key=order):
            kf = m.keyframes.get(k)
            if kf is None or k == item.kf or not len(kf.pids) or kf.segment != item.segment:
                continue
            # points of the frame's own map only: another map has its own world frame and scale
            sel = m.alive[kf.pids] & ~taken[kf.pids] & (m.segment[kf.pids] == item.segment)
            pid, xn_ref = kf.pids[sel], kf.xn[sel]
            if not len(pid):
                continue
            taken[pid] = True
            xp, z = project(item.T_cw, m.xyz[pid])
            front = z > 0
            pred = np.full((len(pid), 2), np.nan)
            pred[front] = self.fe.to_pixels(xp[front])
            ok = front & self.fe.in_image(pred, self.margin)
            if ok.any():
                cand.append((img, pid[ok], xn_ref[ok], pred[ok]))
        if not cand:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        if item.kf < 0 and self.max_points > 0:     # a non-keyframe: an even spread of points is enough
            keep = self._spread(np.concatenate([c[3] for c in cand]), np.concatenate([c[1] for c in cand]))
            bounds = np.cumsum([0] + [len(c[1]) for c in cand])
            cand = [(img, pid[keep[a:b]], xr[keep[a:b]], pr[keep[a:b]])
                    for (img, pid, xr, pr), a, b in zip(cand, bounds[:-1], bounds[1:])]
        pids_out, px_out = [], []
        cand = [c for c in cand if len(c[1])]
        lv = self.levels if levels is None else int(levels)
        jobs = [(img, item.gray, self.fe.to_pixels(xn_ref), pred, lv) for img, _, xn_ref, pred in cand]
        # each reference image's search is independent (OpenCV releases the GIL): a frame processed
        # alone (a keyframe) spreads them over the idle re-matching threads; the same results in order
        found = list(executor.map(lambda a: self._klt(*a), jobs)) if executor is not None and len(jobs) > 1 \
            else [self._klt(*a) for a in jobs]
        for (img, pid, xn_ref, pred), (p1, st, err) in zip(cand, found):
            p1 = p1.reshape(-1, 2).astype(float)
            good = (st.ravel() == 1) & (err.ravel() < self.max_error) & \
                (np.linalg.norm(p1 - pred, axis=1) < self.radius * radius_factor) & self.fe.in_image(p1, 1.0)
            pids_out.append(pid[good])
            px_out.append(p1[good])
        if not pids_out:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        return np.concatenate(pids_out), self.fe.normalize(np.concatenate(px_out))

    def _homography(self, p0: np.ndarray, pred: np.ndarray) -> np.ndarray | None:
        """The homography taking the reference image into the frame's view, or None when it is not worth it.

        Lucas–Kanade fits a translation of the template only: a patch turned by a few degrees
        (a survey's turn) or seen from nearer is measured off its centre or lost. The points'
        own correspondences (reference pixel → predicted pixel) give a homography; the
        reference warped by it has the frame's orientation and scale, and warped(H p0) is
        exactly ref(p0), so the template stays centred on the point. None (no resampling)
        when the homography's linear part at the points differs from the identity by less
        than ``warp_min_change`` (a turn of ~1.7° or a 3 % scale change; testing the rotation
        only gave 1.68 vs 1.80 mm ATE on reef_lens but 12.8 vs 7.7 mm on a survey whose altitude
        sweeps 0.5–3 m, housings bench no-port 320×240). The fit takes at most
        ``_HOMOGRAPHY_POINTS`` of the points, evenly through their list: OpenCV's fit costs ~1 ms
        per 1,000 points, and the refinement fits ~2,500 homographies (reef_lens 450 frames, all
        points: 1.5 s CPU; 300 points: 0.694 vs 0.695 mm ATE, 100 points: 0.733 mm).
        """
        if self.warp_min_change <= 0 or len(p0) < 8:
            return None
        if len(p0) > _HOMOGRAPHY_POINTS:     # a least-squares fit to exact projections: a spread subset is as good
            j = np.linspace(0, len(p0) - 1, _HOMOGRAPHY_POINTS).round().astype(int)
            p0, pred = p0[j], pred[j]
        # most views need no warp (a video's keyframes a few frames apart): the least-squares affine
        # map of the points, ~20x cheaper than the homography's fit, decides those (its linear part
        # is the homography's Jacobian averaged over the points); the homography is fitted only
        # when that is within _AFFINE_MARGIN of the limit or beyond it
        if _affine_change(np.ascontiguousarray(p0, np.float64), np.ascontiguousarray(pred, np.float64)) \
                < _AFFINE_MARGIN * self.warp_min_change:
            return None
        H, _ = cv2.findHomography(p0.astype(np.float32), pred.astype(np.float32), 0)
        if H is None or not np.all(np.isfinite(H)):
            return None
        c = p0.mean(0)
        w = H[2, :2] @ c + H[2, 2]
        u = (H[:2, :2] @ c + H[:2, 2]) / w
        J = (H[:2, :2] - np.outer(u, H[2, :2])) / w        # d(H p)/dp at the points' centre
        if _norm2x2(J - np.eye(2)) < self.warp_min_change:
            return None
        return H

    def _warped(self, img: np.ndarray, p0: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whole reference image warped into the frame's view (see ``_homography``), and ``p0`` with it."""
        H = self._homography(p0, pred)
        if H is None:
            return img, p0
        with self._count_lock:
            self.n_warped += 1
        warped = cv2.warpPerspective(img, H, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        return warped, cv2.perspectiveTransform(p0.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)

    def _klt(self, ref: np.ndarray, gray: np.ndarray, p0: np.ndarray,
             pred: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """KLT of reference pixels ``p0`` into ``gray`` seeded at ``pred``: (found px, status, error).

        Only the region around the predictions is searched: the reference is resampled (by the
        homography of ``_homography``, else shifted by whole pixels: an exact copy) into that box
        of the frame and both are cropped to it, so a reference seeing a few points of the frame
        costs a small pyramid and warp, not the whole image's (a frame searched from tens of
        keyframes). The box's corner is a multiple of the coarsest pyramid level's step, so the
        pyramids sample as the whole image's do.
        """
        H = self._homography(p0, pred)
        exact = H is None
        if exact:
            d = np.round(np.median(pred - p0, axis=0))
            H = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]], [0.0, 0.0, 1.0]])
        else:
            with self._count_lock:
                self.n_warped += 1
        step = 2 ** levels
        pad = 2 * self.win[0] + 8
        h, w = gray.shape[:2]
        x0, y0 = (np.maximum(np.floor((pred.min(0) - pad) / step) * step, 0)).astype(int)
        x1, y1 = np.minimum(np.ceil(pred.max(0) + pad), [w, h]).astype(int)
        M = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ H
        size = (int(x1 - x0), int(y1 - y0))
        if exact:
            tmpl = cv2.warpAffine(ref, M[:2], size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        else:
            tmpl = cv2.warpPerspective(ref, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        q0 = cv2.perspectiveTransform(p0.reshape(-1, 1, 2).astype(np.float64), M).astype(np.float32)
        off = np.array([x0, y0], float)
        p1, st, err = cv2.calcOpticalFlowPyrLK(tmpl, np.ascontiguousarray(gray[y0:y1, x0:x1]), q0,
                                               np.ascontiguousarray(pred - off, np.float32).reshape(-1, 1, 2),
                                               winSize=self.win, maxLevel=levels, criteria=self.criteria,
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        return p1.reshape(-1, 2).astype(float) + off, st, err

    def _spread(self, px: np.ndarray, pid: np.ndarray) -> np.ndarray:
        """Mask keeping at most ``max_points`` over a grid, the most-observed points of each cell first."""
        n = len(px)
        if n <= self.max_points:
            return np.ones(n, bool)
        gc, gr = self.grid
        cell = (np.minimum((px[:, 0] * gc / self.fe.w).astype(int), gc - 1)
                + gc * np.minimum((px[:, 1] * gr / self.fe.h).astype(int), gr - 1))
        n_obs = np.fromiter((len(self.m.point_kfs[p]) for p in pid.tolist()), np.int64, n)
        order = np.lexsort((pid, -n_obs, cell))
        cs = cell[order]
        first = np.r_[0, np.flatnonzero(cs[1:] != cs[:-1]) + 1]
        rank = np.arange(n) - np.repeat(first, np.diff(np.r_[first, n]))
        per_cell = max(1, int(np.ceil(self.max_points / (gc * gr))))
        keep = np.zeros(n, bool)
        keep[order[rank < per_cell]] = True
        return keep


@njit(cache=True, nogil=True)
def _affine_change(p: np.ndarray, q: np.ndarray) -> float:
    """‖A − I‖₂ of the least-squares affine map p → q (A = QᵀP (PᵀP)⁻¹ on centred points; inf
    when the points are collinear): how much the view turns or scales (``_Matcher._homography``)."""
    n = p.shape[0]
    mp0, mp1, mq0, mq1 = 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        mp0 += p[i, 0]
        mp1 += p[i, 1]
        mq0 += q[i, 0]
        mq1 += q[i, 1]
    mp0, mp1, mq0, mq1 = mp0 / n, mp1 / n, mq0 / n, mq1 / n
    s00, s01, s11, c00, c01, c10, c11 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        x, y = p[i, 0] - mp0, p[i, 1] - mp1
        u, v = q[i, 0] - mq0, q[i, 1] - mq1
        s00 += x * x
        s01 += x * y
        s11 += y * y
        c00 += u * x
        c01 += u * y
        c10 += v * x
        c11 += v * y
    det = s00 * s11 - s01 * s01
    if not det > 1e-9 * (s00 * s11 + 1e-300):
        return np.inf
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    a00 = c00 * i00 + c01 * i01 - 1.0
    a01 = c00 * i01 + c01 * i11
    a10 = c10 * i00 + c11 * i01
    a11 = c10 * i01 + c11 * i11 - 1.0
    return _spectral_norm(a00, a01, a10, a11)


@njit(cache=True, nogil=True)
def _spectral_norm(a00: float, a01: float, a10: float, a11: float) -> float:
    """Spectral norm of the 2×2 matrix [[a00, a01], [a10, a11]]: its larger singular value,
    √((‖A‖²_F + √(‖A‖⁴_F − 4 det²)) / 2)."""
    fro = a00 * a00 + a01 * a01 + a10 * a10 + a11 * a11
    det = a00 * a11 - a01 * a10
    return np.sqrt(0.5 * (fro + np.sqrt(max(fro * fro - 4.0 * det * det, 0.0))))


def _norm2x2(A: np.ndarray) -> float:
    """Spectral norm of a 2×2 matrix (``_spectral_norm``)."""
    return float(_spectral_norm(float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1])))


class _Revisits:
    """Older keyframe images searched in a frame that sees their points again (a survey's return).

    The re-matching pass searches a frame from the few keyframes kept around it in time, so a
    place seen again — the next line of a lawn-mower survey, the return to the start — is
    mapped twice by two sets of points that only ORB descriptors (``search_all_keyframes``)
    link, and few: the view has turned by up to 180°. Every keyframe image is kept (within
    ``revisit_images_mb``); a frame is also searched from the ``revisit_keyframes`` older
    keyframes, beyond those kept around it, of which most points project into it (at least
    ``revisit_min_points``), by the same warped KLT, so the points of the first pass are
    re-found and, in a keyframe, fused with their twins of the second (COLMAP links them by
    matching every overlapping image pair).
    """

    def __init__(self, m: Map, fe: Any, cfg: dict[str, Any]):
        self.m, self.fe = m, fe
        self.n = int(cfg["revisit_keyframes"])
        self.min_points = int(cfg["revisit_min_points"])
        self.margin = float(cfg["margin_px"])
        self.max_images = max(2, int(float(cfg["revisit_images_mb"]) * 2 ** 20 / max(1, fe.w * fe.h)))
        self.images: dict[int, tuple[int, int, np.ndarray]] = {}   # added between drains only (main thread)
        self.n_used = 0
        self._lock = threading.Lock()       # references() runs in several threads (refinement.threads)
        self._extents: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}   # per keyframe, see _extent
        # the image's extent in normalised coordinates (as in search_all_keyframes): beyond it the
        # lens polynomial can fold a far point back into the image
        corners = np.array([[0, 0], [fe.w - 1, 0], [0, fe.h - 1], [fe.w - 1, fe.h - 1]], float)
        self.lim = 1.1 * np.abs(fe.normalize(corners)).max(0)

    def add(self, k: int, frame: int, gray: np.ndarray) -> None:
        if self.n <= 0:
            return
        self.images[k] = (k, frame, gray)
        if len(self.images) > self.max_images:      # over the memory bound: an even spread of every other one
            for j in sorted(self.images)[:-1:2]:
                del self.images[j]

    def changed(self) -> None:
        """The map's observations or points changed (a keyframe was processed): extents are stale."""
        self._extents.clear()

    def _extent(self, k: int, kf: Any) -> tuple[np.ndarray, np.ndarray, float]:
        """Keyframe ``k``'s alive points, their median and 3× their median distance from its centre.

        The same for every frame until the map changes (``changed``), so kept: a frame weighs
        every stored keyframe, ~30 medians per frame otherwise."""
        e = self._extents.get(k)
        if e is None:
            pid = kf.pids[self.m.alive[kf.pids]]
            X = self.m.xyz[pid]
            e = (pid, np.median(X, 0) if len(pid) else np.zeros(3),
                 3.0 * float(np.median(np.linalg.norm(X - pose_inverse(kf.T_cw)[:3, 3], axis=1))) if len(pid) else 0.0)
            with self._lock:
                self._extents[k] = e
        return e

    def references(self, item: _Item, skip: set[int]) -> list[tuple[int, int, np.ndarray]]:
        """Up to ``n`` stored keyframe images (not in ``skip``) of the frame's map that see most of its view."""
        if self.n <= 0 or not self.images:
            return []
        m = self.m
        C = pose_inverse(item.T_cw)[:3, 3]
        cand = []
        for k, ref in self.images.items():
            kf = m.keyframes.get(k)
            if k in skip or k == item.kf or kf is None or kf.segment != item.segment or not len(kf.pids):
                continue
            pid, centre, reach = self._extent(k, kf)
            if len(pid) < self.min_points:
                continue
            # cheap test first: the keyframe's points must lie within the frame's view distance
            if np.linalg.norm(centre - C) > reach:
                continue
            cand.append((k, ref, pid))
        if not cand:
            return []
        # whether a point is in view does not depend on the keyframe: each point projected once
        # (the keyframes share most of their points)
        need = np.zeros(m.n_points, bool)
        for _, _, pid in cand:
            need[pid] = True
        idx = np.flatnonzero(need)
        xp, z = project(item.T_cw, m.xyz[idx])
        front = (z > 0) & np.all(np.abs(xp) < self.lim, 1)
        seen = np.zeros(m.n_points, bool)
        seen[idx[front]] = self.fe.in_image(self.fe.to_pixels(xp[front]), self.margin)
        scored = []
        for k, ref, pid in cand:
            n_in = int(seen[pid].sum())
            if n_in >= self.min_points:
                scored.append((n_in, k, ref))
        scored.sort(key=lambda t: (-t[0], t[1]))
        with self._lock:
            self.n_used += min(self.n, len(scored))
        return [ref for _, _, ref in scored[: self.n]]


def search_image(fe: Any, fr: Any, mode: str, sigma: float) -> np.ndarray:
    """The grey image the refinement's KLT searches in (``refinement.klt_image``).

    ``tracking``: tracking's (CLAHE and the frontend's enhancement); ``raw``: the plain grey
    image; ``normalized``: the grey image with its local mean and contrast removed,
    128 + 40 (g − μ) / √(σ_local² + 4), μ and σ_local² Gaussian-weighted over ``sigma`` px
    (the +4, 2 grey levels, keeps flat sand from being stretched into noise). Lucas–Kanade
    assumes a patch keeps its brightness between views; vignetting and a light that moves with
    the camera break that smoothly across the image, which the normalisation removes (tested),
    while CLAHE's per-tile histogram mapping is fixed to the image, not the scene, so the same
    patch is mapped differently as it crosses tiles. ``tracking_normalized`` (the default):
    tracking's image so normalised — what CLAHE leaves of the gain is removed, and the frame is
    not decoded a second time. With revisits (a patch seen again from the other side of the
    image, where the vignetting differs most), tracking → tracking_normalized (σ 10 px): reef_lens
    450 frames seed 0 0.872 → 0.745 mm ATE, seed 1 1.362 → 0.952 mm (the same tracked maps),
    sample_data 0.267 → 0.261 mm; σ 6 px lost frames 2-3 px off (test_refinement: the coarse
    pyramid levels lose their texture), σ 16 px gave sample_data 0.300 mm.
    Before revisits, tracking → normalized: seed 0 1.27 → 1.07 mm, seed 1 1.54 → 1.28 mm, but
    sample_data 0.28 → 0.31 mm; raw 1.87 vs 1.77 mm (tracking) on an older map.
    """
    if mode not in ("tracking", "raw", "normalized", "tracking_normalized"):
        from vbm.errors import ConfigError
        raise ConfigError(f"expected tracking, raw, normalized or tracking_normalized, got {mode!r}",
                          field="refinement.klt_image")
    if mode in ("tracking", "tracking_normalized"):
        gray = getattr(fr, "gray", None)        # prepared like tracking's (vbm.slam.processing)
        g = gray if gray is not None else fe.preprocess(fr.image)
        return g if mode == "tracking" else _normalize(g, sigma)
    from vbm.slam.frontend import downscale
    img = fr.image
    if img is None:         # tracking's prepared frames were kept (vbm.slam.processing): no input image
        from vbm.errors import ConfigError
        raise ConfigError(f"klt_image {mode} needs the input read again: set frontend.keep_prepared_mb to 0",
                          field="refinement.klt_image")
    if hasattr(img, "gray_at"):
        g = img.gray_at((fe.w, fe.h))
    else:
        g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        if (g.shape[1], g.shape[0]) != (fe.w, fe.h):
            g = downscale(g, (fe.w, fe.h))
    return g if mode == "raw" else _normalize(g, sigma)


class NormalizeAhead:
    """Tracking's kept grey frames normalised (``_normalize``) for the refinement during the frame loop.

    The refinement searches every frame's ``tracking_normalized`` image (~4 ms of CPU per 960×540
    frame, a fifth of the pass's CPU on the 1080p survey); the image depends on the frame alone,
    not on the map, so it can be made before the pass, on the core the frame loop leaves partly
    idle. One thread at the lowest CPU priority (nice 19: it gets a core when the loop's threads,
    at normal priority, leave one) takes each frame after the loop has tracked it; ``stop()`` (at
    the refinement's start) ends it after the frame in hand, and the frames it had not reached are
    normalised by the pass as before, so a loaded machine loses nothing and the images are the
    same bytes either way. It holds the GIL only between OpenCV's and the compiled kernels' calls
    (which release it). Its images are kept within ``max_bytes`` (beside the kept grey frames);
    frames beyond that are left to the pass.
    """

    def __init__(self, sigma: float, max_bytes: int):
        self.sigma, self.max_bytes = float(sigma), int(max_bytes)
        self._queue: deque[tuple[int, np.ndarray]] = deque()
        self._done: dict[int, np.ndarray] = {}
        self._bytes = 0
        self._stop = False
        self._cv = threading.Condition()
        self.cpu_s = 0.0
        self._thread = threading.Thread(target=self._run, name="vbm-normalize-ahead", daemon=True)
        self._thread.start()

    def add(self, index: int, gray: np.ndarray) -> None:
        """Queue a tracked frame's prepared grey image (not copied: it is not written to again)."""
        if gray is None or self._bytes + gray.nbytes > self.max_bytes:
            return
        self._bytes += gray.nbytes
        with self._cv:
            self._queue.append((int(index), gray))
            self._cv.notify()

    def _run(self) -> None:
        import os
        try:   # the lowest priority (Linux: nice is per thread): what it does not reach, the pass makes
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except (AttributeError, OSError):
            pass
        t0 = time.thread_time()
        try:
            while True:
                with self._cv:
                    while not self._queue and not self._stop:
                        self._cv.wait()
                    if self._stop:
                        return
                    index, gray = self._queue.popleft()
                self._done[index] = _normalize(gray, self.sigma)
        finally:
            self.cpu_s = time.thread_time() - t0

    def stop(self) -> dict[int, np.ndarray]:
        """End the thread (after the frame it is on) and hand over {frame index: normalised image}."""
        with self._cv:
            self._stop = True
            self._queue.clear()
            self._cv.notify()
        self._thread.join()
        return self._done


def _normalize(g: np.ndarray, sigma: float) -> np.ndarray:
    """128 + 40 (g − μ) / √(σ_local² + 4) (see ``search_image``).

    μ and σ_local² are smooth over ``sigma``: they are blurred at 1/s of the size (area
    averages, s the power of two keeping the blur's σ/s ≥ 3 px) and interpolated back, a 1/s²
    of the full-size blur's cost (a 97-tap kernel at σ 16 px costs about as much per
    frame as the KLT search itself). The gain 40 / √(σ_local² + 4) is as smooth, so it is taken
    at 1/s of the size too and interpolated (one square root per s² pixels). The per-pixel
    arithmetic is compiled (``_centre``, ``_apply``: one pass each, float32), not numpy's
    passes over float temporaries. A 960×540 frame of the 1080p survey: ~4.8 → ~3.5 ms CPU (loaded
    machine), the bytes within 1 grey level of the full-size gain's (mean 0.03; σ 6 px: 2, mean 0.1;
    cutting the kernel at 3σ instead of OpenCV's 4σ would save ~0.8 ms more but moves them by up
    to 4 levels where the contrast is low and the gain high).
    """
    h, w = g.shape[:2]
    s = int(2 ** max(0, np.floor(np.log2(max(sigma, 1e-6) / 3.0))))
    size = (max(1, w // s), max(1, h // s))

    def small(a: np.ndarray) -> np.ndarray:
        a = a if s == 1 else cv2.resize(a, size, interpolation=cv2.INTER_AREA)
        return cv2.GaussianBlur(a, (0, 0), sigma / s)

    def full(a: np.ndarray) -> np.ndarray:
        return a if s == 1 else cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)

    g = np.ascontiguousarray(g)
    d, dd = _centre(g, full(small(g.astype(np.float32))))
    gain = np.float32(40.0) / np.sqrt(np.maximum(small(dd), np.float32(0.0)) + np.float32(4.0))
    return _apply(d, full(gain))


@njit(cache=True, nogil=True)
def _centre(g: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d = g − μ and d² (float32)."""
    d = np.empty(g.shape, np.float32)
    dd = np.empty(g.shape, np.float32)
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            v = np.float32(g[i, j]) - mu[i, j]
            d[i, j] = v
            dd[i, j] = v * v
    return d, dd


@njit(cache=True, nogil=True)
def _apply(d: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """clip(128 + d · gain, 0, 255) as uint8 (float32)."""
    out = np.empty(d.shape, np.uint8)
    for i in range(d.shape[0]):
        for j in range(d.shape[1]):
            v = np.float32(128.0) + d[i, j] * gain[i, j]
            out[i, j] = np.uint8(min(max(v, np.float32(0.0)), np.float32(255.0)))
    return out


def refine_pose(T_cw: np.ndarray, X: np.ndarray, xn: np.ndarray, f: float, outlier_px: float,
                iterations: int = 10, refraction: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Motion-only least-squares refinement with one outlier re-classification: (pose, inlier mask).

    With ``refraction`` (``vbm.slam.refraction.ExactRefraction``) the observations are corrected
    at the current pose before each pass and the outlier test is on the exact residuals.
    Gauss–Newton in numpy (``_pose_gauss_newton``), not OpenCV's ``solvePnPRefineLM`` (the same
    cost and minimum: poses 4e-9 apart on 2,000 points), at about a third of its CPU: the
    refinement calls it ~2 times per frame on ~2,000 points.
    """
    if len(X) < 6:
        return T_cw, np.zeros(len(X), bool)
    Xc = np.ascontiguousarray(X, np.float64)
    xn = np.ascontiguousarray(xn, np.float64)
    xc = xn if refraction is None else np.ascontiguousarray(refraction.correct_keyframe(T_cw, Xc, xn))
    T = T_cw
    mask = np.ones(len(X), bool)
    for _ in range(2):
        T = _pose_gauss_newton(T, Xc[mask], xc[mask], int(iterations))
        if refraction is not None:      # re-linearised at the new pose
            xc = np.ascontiguousarray(refraction.correct_keyframe(T, Xc, xn))
        xp, z = project(T, Xc)
        mask = (z > 0) & (np.linalg.norm(xp - xc, axis=1) * f < outlier_px)
        if mask.sum() < 6:
            return T_cw, mask
    return T, mask


def _pose_gauss_newton(T_cw: np.ndarray, X: np.ndarray, xn: np.ndarray, iterations: int,
                       tol: float = 1e-10) -> np.ndarray:
    """Least-squares pose on normalised reprojection errors by Gauss–Newton.

    The cost OpenCV's ``solvePnPRefineLM`` (K = I) minimises, from a start near its minimum (a
    tracked pose): a left perturbation exp(δ)·T, δ = (ω, v), with the pinhole Jacobian
    d(x/z, y/z)/dδ (Hartley–Zisserman; Barfoot, State Estimation 7.1); a step that raises the
    cost is halved (at most 4 times), and it stops when the step is below ``tol``. Compiled
    (``_gauss_newton``): the refinement calls this ~1,500 times on ~2,000 points, where numpy's
    N×6 temporaries and per-step calls cost ~2.5 of the pass's ~25 s CPU (reef_lens 450 frames).
    """
    R, t = _gauss_newton(np.ascontiguousarray(T_cw[:3, :3], np.float64),
                         np.ascontiguousarray(T_cw[:3, 3], np.float64), X, xn, int(iterations), float(tol))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _gauss_newton(R: np.ndarray, t: np.ndarray, X: np.ndarray, xn: np.ndarray, iterations: int,
                  tol: float) -> tuple[np.ndarray, np.ndarray]:
    """``_pose_gauss_newton``'s iterations on (R, t); the normal equations of each step are those
    summed at the previous step's end point (one pass over the points per step)."""
    A, g = np.empty((6, 6)), np.empty(6)
    A1, g1 = np.empty((6, 6)), np.empty(6)
    R1, t1 = np.empty((3, 3)), np.empty(3)
    cost = _normal_equations(R, t, X, xn, A, g)
    for _ in range(max(0, iterations)):
        d = _solve_spd6(A, g)
        if not np.all(np.isfinite(d)):
            break
        accepted = False
        for _ in range(5):
            dR = _rodrigues(-d[0], -d[1], -d[2])
            for r in range(3):
                for c in range(3):
                    R1[r, c] = dR[r, 0] * R[0, c] + dR[r, 1] * R[1, c] + dR[r, 2] * R[2, c]
                t1[r] = dR[r, 0] * t[0] + dR[r, 1] * t[1] + dR[r, 2] * t[2] - d[3 + r]
            c1 = _normal_equations(R1, t1, X, xn, A1, g1)
            if c1 <= cost * (1.0 + 1e-9):    # (at the minimum the cost changes by rounding only)
                accepted = True
                break
            d = 0.5 * d
        if not accepted:
            break
        R, R1, t, t1, A, A1, g, g1 = R1, R, t1, t, A1, A, g1, g
        cost = c1
        if np.sqrt(np.sum(d * d)) < tol:
            break
    return R.copy(), t.copy()


@njit(cache=True, nogil=True, error_model="numpy")
def _solve_spd6(A: np.ndarray, g: np.ndarray) -> np.ndarray:
    """x with A x = g for the 6×6 JᵀJ by Cholesky; nan when A is not positive definite (a degenerate view)."""
    L = np.zeros((6, 6))
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.full(6, np.nan)
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    y = np.empty(6)
    for i in range(6):
        s = g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(6)
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(cache=True, nogil=True)
def _rodrigues(wx: float, wy: float, wz: float) -> np.ndarray:
    """The rotation exp([ω]×) (Rodrigues' formula, as cv2.Rodrigues)."""
    th = np.sqrt(wx * wx + wy * wy + wz * wz)
    K = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    a, b = np.sin(th) / th, (1.0 - np.cos(th)) / (th * th)
    return np.eye(3) + a * K + b * (K @ K)


@njit(cache=True, nogil=True, error_model="numpy")
def _normal_equations(R: np.ndarray, t: np.ndarray, X: np.ndarray, xn: np.ndarray, A: np.ndarray,
                      g: np.ndarray) -> float:
    """The cost Σ ‖r‖² (inf or nan with a point behind the camera, as numpy's) and, in ``A`` and ``g``,
    JᵀJ and Jᵀr of the residuals r = (a, b) − xn, a = x/z, b = y/z, over δ = (ω, v):
    d a/dδ = (−ab, 1 + a², −b, 1/z, 0, −a/z), d b/dδ = (−1 − b², ab, a, 0, 1/z, −b/z)."""
    cost = 0.0
    A[:] = 0.0
    g[:] = 0.0
    ju = np.empty(6)
    jv = np.empty(6)
    for i in range(X.shape[0]):
        px = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        py = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        pz = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        iz = 1.0 / pz
        a, b = px * iz, py * iz
        ab = a * b
        ju[0], ju[1], ju[2], ju[3], ju[4], ju[5] = -ab, 1.0 + a * a, -b, iz, 0.0, -a * iz
        jv[0], jv[1], jv[2], jv[3], jv[4], jv[5] = -1.0 - b * b, ab, a, 0.0, iz, -b * iz
        ru, rv = a - xn[i, 0], b - xn[i, 1]
        cost += ru * ru + rv * rv
        for r in range(6):
            g[r] += ju[r] * ru + jv[r] * rv
            for c in range(r, 6):
                A[r, c] += ju[r] * ju[c] + jv[r] * jv[c]
    for r in range(6):
        for c in range(r):
            A[r, c] = A[c, r]
    return cost


def _shift_px(T0: np.ndarray, T1: np.ndarray, X: np.ndarray, f: float) -> float:
    """Median distance (px, focal ``f``) between the projections of ``X`` by the two poses (inf without points)."""
    if not len(X):
        return float("inf")
    a, _ = project(T0, X)
    b, _ = project(T1, X)
    return float(np.median(np.linalg.norm(a - b, axis=1))) * f


def _fuse_in_keyframe(m: Map, k: int, pid: np.ndarray, xn: np.ndarray, f: float,
                      fuse_px: float) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Split new keyframe observations into (kept ids, their xn) and duplicate pairs (drop, keep).

    A re-found point landing on another point's observation in the keyframe is that point.
    The one with fewer observations is fused into the other.
    """
    kf = m.keyframes[k]
    if not len(kf.pids) or not len(pid):
        return pid, xn, []
    tree = cKDTree(kf.xn * f)
    d, j = tree.query(xn * f, distance_upper_bound=fuse_px)
    hit = np.isfinite(d)
    pairs = []
    n_obs = m.n_observations()
    for a, b in zip(pid[hit].tolist(), kf.pids[j[hit]].tolist()):
        if a != b and m.alive[a] and m.alive[b]:
            pairs.append((a, b) if n_obs[a] <= n_obs[b] else (b, a))
    return pid[~hit], xn[~hit], pairs


def search_all_keyframes(m: Map, fe: Any, cfg: dict[str, Any]) -> tuple[int, list[tuple[int, int]]]:
    """Re-find every map point in every keyframe of its map that sees it, by ORB descriptor.

    The re-matching pass searches a point only from the few keyframes kept around a frame, so a
    place seen again later — the next line of a lawn-mower survey, the return to the start — is
    mapped twice, by two sets of points the BA never links (drift between them stays). Here each
    keyframe's ORB keypoints are matched to all of its map's points projected into it (its pose
    after the pass; ORB-SLAM's SearchByProjection / Fuse over the whole map, which COLMAP gets
    from matching every image pair that overlaps): a keypoint that is no map point yet becomes
    an observation of the point; one that already is another point fuses the two.
    ``fe`` is the tracking frontend (its camera: pixels, image bounds). Returns (observations
    added, duplicate pairs (drop, keep) to fuse).
    """
    from vbm.slam.local_mapping import match_projected

    f = float(fe.f)
    # the image's extent in normalised coordinates (its corners undistorted; a margin for the
    # sides' bulge): a projection beyond it is not distorted, where the lens polynomial can fold
    # a far point back into the image
    corners = np.array([[0, 0], [fe.w - 1, 0], [0, fe.h - 1], [fe.w - 1, fe.h - 1]], float)
    lim = 1.1 * np.abs(fe.normalize(corners)).max(0)
    radius = float(cfg["all_keyframes_radius_px"])
    max_ham, ratio = int(cfg["all_keyframes_max_hamming"]), float(cfg["all_keyframes_ratio"])
    n_obs = m.n_observations()
    alive = m.alive[: m.n_points] & (n_obs >= 2)
    n_added, pairs = 0, []
    for k in sorted(m.keyframes):
        kf = m.keyframes[k]
        if not len(kf.kp_xn):
            continue
        cand = alive & (m.segment[: m.n_points] == kf.segment)
        cand[kf.pids] = False
        pts = np.flatnonzero(cand)
        if not len(pts):
            continue
        xn, z = project(kf.T_cw, m.xyz[pts])
        ok = (z > 0) & np.all(np.abs(xn) < lim, 1)
        ok[ok] = fe.in_image(fe.to_pixels(xn[ok]), 0.0)      # only what the keyframe sees is matched
        pts, xn = pts[ok], xn[ok]
        pi, kj = match_projected(xn * f, m.desc[pts], kf.kp_xn.astype(float) * f, kf.desc, radius, max_ham, ratio)
        if not len(pi):
            continue
        p, q = pts[pi], kf.kp_pid[kj]
        twin = (q >= 0) & m.alive[np.maximum(q, 0)] & (q != p)
        pairs += [(a, b) if n_obs[a] <= n_obs[b] else (b, a) for a, b in zip(p[twin].tolist(), q[twin].tolist())]
        new = q < 0
        if new.any():
            m.add_observations(kf, p[new], kf.kp_xn[kj[new]].astype(float))
            kf.kp_pid[kj[new]] = p[new]
            n_added += int(new.sum())
    return n_added, pairs


def refine_offline(slam: Any, frames: Iterable[Any], cfg: dict[str, Any], approximated: bool = False,
                   ba_worker: Any = None, normalized: dict[int, np.ndarray] | None = None) -> dict[str, Any]:
    """Run the offline refinement on a finished ``SlamSystem`` over the frames read again.

    ``approximated``: the camera is a flat port tracked through its central approximation
    (its keyframe images are warped for the search as that central camera's, unless
    ``warp_central_approximation`` is off). ``ba_worker``: the tracker's local-BA child
    (``optimizer.BAWorker``), which then solves the global BA (the same solution; this process's
    GIL stays free for what runs beside it, see ``BAWorker.solve``); its CPU is in ``cpu_s``.
    ``normalized``: frames' search images already made (``NormalizeAhead``, frame index -> image; with
    ``klt_image: tracking_normalized`` only), taken from the dict as they are used.

    ``frames`` yields objects with ``.index`` and ``.image`` (the same frames as tracking).
    Keyframes, points and the records' poses are updated in place; returns the figures for
    run.json (time, before/after reprojection RMS, observation counts, track lengths).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    child0 = float(getattr(ba_worker, "cpu_s", 0.0))
    m: Map = slam.map
    f = float(slam.fe.f)
    rf = slam.fe.refraction         # exact flat-port residuals (metric map), or None
    before = map_statistics(m, f, refraction=rf)
    poses, seg_of = frame_poses(slam)
    recs = slam.records
    rec_of = {r.index: i for i, r in enumerate(recs) if poses[i] is not None}
    # (frame, map) -> keyframe: a frame that ended one map and started the next is a keyframe of both
    kf_of_frame = {(kf.frame, kf.segment): k for k, kf in m.keyframes.items()}
    n_posed = len(rec_of)
    store_every = max(1, int(np.ceil(n_posed / max(1, int(cfg["max_stored_frames"])))))
    posed_order = {i: n for n, i in enumerate(sorted(rec_of.values()))}
    n_refs, ahead = int(cfg["reference_keyframes"]), int(cfg["keyframes_ahead"])
    max_pending = int(cfg["max_pending_frames"])
    outlier_px = float(cfg["outlier_px"])
    fuse_px = float(cfg["fuse_px"])
    min_obs = int(cfg["min_observations"])
    retry_factor = float(cfg["retry_radius_factor"])
    grid_frames: set[int] = set()     # non-keyframes searched from revisits too: the BA's frames
    matcher = _Matcher(slam, cfg, approximated)
    fast_levels = int(cfg["fast_klt_levels"])
    fast_shift = float(cfg["fast_max_shift_px"])
    n_full = [0]                      # non-keyframes searched again at every level
    count_lock = threading.Lock()
    new_points = bool(cfg["new_points"])
    n_new_points, t_new = 0, 0.0
    klt_image = str(cfg["klt_image"])
    klt_sigma = float(cfg["klt_image_sigma_px"])
    revisit = _Revisits(m, slam.fe, cfg)
    # 0: the spacing of the BA's even spread of frames (a revisit's observations tie the maps
    # together in the BA; in the other frames they would refine only that frame's pose)
    revisit_every = int(cfg["revisit_every"]) or max(1, int(np.ceil(n_posed / max(1, int(cfg["ba_max_frames"])))))

    # keyframe images per map: a frame is searched only from keyframes of the map its pose is in
    refs: dict[int, deque[tuple[int, int, np.ndarray]]] = {}
    pending: deque[_Item] = deque()
    frame_obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # record -> (pids, xn float32)
    n_new_kf_obs = 0
    n_remeasured = 0
    alias: dict[int, int] = {}                                  # fused point -> its surviving twin
    start_T: dict[int, np.ndarray] = {}                         # frame poses refined on the tracked map
    n_fused = 0
    t_match = 0.0
    n_ahead = 0

    def fuse(pairs: list[tuple[int, int]]) -> None:
        """Fuse each (drop, keep) pair that still stands; the dropped point's alias is its twin."""
        nonlocal n_fused
        done: list[int] = []
        fuse_points(m, np.array(pairs, np.int64).reshape(-1, 2), done)
        for j in done:
            a, b = pairs[j]
            alias[a] = b
            n_fused += 1

    def grid(item: _Item) -> bool:
        """A non-keyframe of the BA's even spread (also searched from revisits)."""
        return item.kf < 0 and revisit_every > 0 and posed_order[item.rec] % revisit_every == 0

    def process(item: _Item, alone: bool = False, own: list[tuple[int, int, np.ndarray]] | None = None) -> None:
        """Re-match one frame; ``alone``: nothing else runs (the pool's threads are idle and search for it).
        ``own``: the keyframe images to search it from (default: those kept for its map now)."""
        nonlocal n_new_kf_obs, n_remeasured
        ex = pool if alone else None
        if item.gray is None:       # a non-keyframe's image is normalised here, in the re-matching threads
            item.gray, item.prepared = _normalize(item.prepared, klt_sigma), None
        own = list(refs.get(item.segment, ())) if own is None else own
        on_grid = grid(item)
        if item.kf >= 0 or on_grid:
            own += revisit.references(item, {r[0] for r in own})
        fast = item.kf < 0 and 0 <= fast_levels < matcher.levels
        pid, xn = matcher.match(item, own, levels=fast_levels if fast else None, executor=ex)
        T, inl = refine_pose(item.T_cw, m.xyz[pid], xn, f, outlier_px, refraction=rf)
        if fast:
            # a non-keyframe is searched with fewer pyramid levels first (its seeds are within
            # the points' own error when its tracked pose is good); when the refined pose moved
            # the projections further than fast_max_shift_px, or too few were found, the seeds
            # were not that good: searched again at every level, from the refined pose if any
            located = inl.sum() >= min_obs
            if not located or _shift_px(item.T_cw, T, m.xyz[pid[inl]], f) > fast_shift:
                start = replace(item, T_cw=T) if located else item
                pid, xn = matcher.match(start, own, executor=ex)
                T, inl = refine_pose(start.T_cw, m.xyz[pid], xn, f, outlier_px, refraction=rf)
                with count_lock:
                    n_full[0] += 1
        if inl.sum() < min_obs:
            # the tracked pose is off by more than the search radius: search wider, locate the
            # frame on those finds (looser outlier test), then search again at the normal radius
            pid, xn = matcher.match(item, own, radius_factor=retry_factor, executor=ex)
            T, inl = refine_pose(item.T_cw, m.xyz[pid], xn, f, outlier_px * retry_factor, refraction=rf)
            if inl.sum() < min_obs:
                return
            item.T_cw = T
            pid, xn = matcher.match(item, own, executor=ex)
            T, inl = refine_pose(T, m.xyz[pid], xn, f, outlier_px, refraction=rf)
            if inl.sum() < min_obs:
                return
        pid, xn = pid[inl], xn[inl]
        if item.kf >= 0 and item.kf in m.keyframes:
            kf = m.keyframes[item.kf]
            if matcher.remeasure and len(kf.pids):
                # own points: the observation measured again replaces tracking's (which followed
                # the point frame to frame, drifting off the patch the other observations measure)
                pos = {p: j for j, p in enumerate(kf.pids.tolist())}
                mine = np.array([p in pos for p in pid.tolist()], bool)
                if mine.any():
                    kf.xn[[pos[p] for p in pid[mine].tolist()]] = xn[mine]
                    n_remeasured += int(mine.sum())
                pid, xn = pid[~mine], xn[~mine]
            pid, xn, pairs = _fuse_in_keyframe(m, item.kf, pid, xn, f, fuse_px)
            fuse(pairs)
            keep = m.alive[pid]
            m.add_observations(m.keyframes[item.kf], pid[keep], xn[keep])
            n_new_kf_obs += int(keep.sum())
            revisit.changed()
        elif on_grid or posed_order[item.rec] % store_every == 0:     # (the BA's frames: always kept)
            frame_obs[item.rec] = (pid.astype(np.int64), xn.astype(np.float32))
            start_T[item.rec] = T
            if on_grid:
                grid_frames.add(item.rec)

    def ready(item: _Item) -> bool:
        later = sum(1 for _, fr, _ in refs.get(item.segment, ()) if fr > item.frame)
        return later >= ahead

    def drain(everything: bool) -> None:
        """Process the waiting frames that are ready, in order; the frames between two keyframes
        concurrently (``threads``). A keyframe's processing changes the map (its observations,
        fused points), a non-keyframe's only reads it and stores its own observations and
        pose, so each keyframe is a barrier and the results are those of one thread, frame by frame."""
        batch = []
        while pending and (everything or ready(pending[0]) or len(pending) > max_pending):
            batch.append(pending.popleft())      # readiness depends on refs only, unchanged here
        j = 0
        while j < len(batch):
            e = j + 1                            # batch[j:e]: one keyframe, or a run of other frames
            while batch[j].kf < 0 and e < len(batch) and batch[e].kf < 0:
                e += 1
            if batch[j].kf >= 0:
                settle()                         # a keyframe changes the map: the frames before it are done
                run_all(batch[j:e])
            else:
                start([it for it in batch[j:e] if not later(it)])
            j = e
        if everything:
            settle()

    def start(items: list[_Item]) -> None:
        """Re-match non-keyframes over the threads without waiting for them (``settle`` does): they
        only read the map, so the main thread meanwhile goes on to the next keyframe's image and new
        points (``find_new_points``, which only reads it too), and waits for them before anything
        changes the map. Each is given the keyframe images kept for its map now, as it would see
        them if it ran now (the main thread adds the next keyframe's meanwhile)."""
        if pool is None:
            run_all(items)
            return
        for it in items:
            outstanding.append(pool.submit(process, it, False, list(refs.get(it.segment, ()))))

    def settle() -> None:
        """Wait for the re-matching ``start`` started (its first error raised, the rest cancelled)."""
        try:
            while outstanding:
                outstanding[0].result()
                outstanding.pop(0)
        finally:
            for fu in outstanding:
                fu.cancel()
            outstanding.clear()

    def run_all(items: list[_Item], own: list[list[tuple[int, int, np.ndarray]]] | None = None) -> None:
        """``process`` the items: one alone, several (non-keyframes) over the threads."""
        if pool is None or len(items) == 1:
            for n, it in enumerate(items):
                process(it, alone=True, own=None if own is None else own[n])
            return
        futures = [pool.submit(process, it, False, None if own is None else own[n]) for n, it in enumerate(items)]
        try:
            for fu in futures:
                fu.result()
        finally:                                  # an error or Ctrl-C: the rest is not started
            for fu in futures:
                fu.cancel()

    def later(item: _Item) -> bool:
        """True for a non-keyframe outside the BA, whose search waits for the global BA (``defer_mb``).

        Such a frame's observations serve its own final pose only (the BA takes keyframes and its
        even spread of frames, ``grid``), so it is searched after the pass, from the same keyframe
        images (kept for it), while the BA is solved in the local-BA child: the single-threaded
        solve leaves a core idle that these searches then use. It then sees the map as the pass left it
        (more observations, fused points) instead of as it was at its turn. At most ``defer_mb`` of
        such frames' images are kept for that (the rest is searched in turn, as before); a frame
        whose observations would not be kept at all (``max_stored_frames``) is not searched.
        Decided in order on the main thread: the same frames wait whatever the threads do."""
        nonlocal deferred_bytes
        if item.kf >= 0 or grid(item):
            return False
        if posed_order[item.rec] % store_every:
            return True                           # its observations would not be kept
        img = item.prepared if item.gray is None else item.gray
        if deferred_bytes + img.nbytes > defer_bytes:
            return False
        deferred_bytes += img.nbytes
        deferred.append((item, list(refs.get(item.segment, ()))))
        return True

    def late() -> None:
        """Search the frames ``later`` kept back (on the map as the pass left it; beside the global BA)."""
        nonlocal t_late, c_late
        ts, cs = time.perf_counter(), time.process_time()
        nonlocal n_late
        items = list(deferred)
        deferred.clear()
        n_late += len(items)
        run_all([it for it, _ in items], [o for _, o in items])
        t_late += time.perf_counter() - ts
        c_late += time.process_time() - cs

    deferred: list[tuple[_Item, list[tuple[int, int, np.ndarray]]]] = []   # (frame, its keyframe images): ``later``
    deferred_bytes, defer_bytes, t_late, c_late, n_late = 0, int(float(cfg["defer_mb"]) * 2 ** 20), 0.0, 0.0, 0
    n_threads = int(cfg.get("threads", 1))
    pool = ThreadPoolExecutor(n_threads, thread_name_prefix="vbm-refine") if n_threads > 1 else None
    outstanding: list[Any] = []          # non-keyframes being re-matched (``start``, ``settle``)
    try:   # the pool is shut down however the pass ends (an error, Ctrl-C)
        for fr in frames:
            i = rec_of.get(int(fr.index))
            if i is None:
                continue
            seg = int(seg_of[i])
            k = kf_of_frame.get((int(fr.index), seg), -1)
            is_kf = k >= 0 and k in m.keyframes and m.keyframes[k].segment == seg
            prepared = getattr(fr, "gray", None) if klt_image == "tracking_normalized" else None
            # made during the frame loop (``NormalizeAhead``): the same bytes as _normalize(prepared) here
            ahead_gray = normalized.pop(int(fr.index), None) if normalized and prepared is not None else None
            n_ahead += int(ahead_gray is not None)
            # a keyframe's image is searched in the frames after it: made now; another frame's, when it
            # is processed (by the re-matching threads, beside each other: the same image either way)
            gray = ahead_gray if ahead_gray is not None else \
                search_image(slam.fe, fr, klt_image, klt_sigma) if is_kf or prepared is None else None
            if is_kf:
                own_refs = list(refs.get(seg, ()))
                found = None
                if new_points and own_refs:
                    ts = time.perf_counter()
                    kp, _, gp = own_refs[-1]
                    orb_gray = gray if klt_image == "tracking" else search_image(slam.fe, fr, "tracking", klt_sigma)
                    # beside the re-matching of the frames before the previous keyframe (``start``)
                    found = find_new_points(m, slam.fe, m.keyframes[k], gray, m.keyframes[kp], gp, fr.image,
                                            cfg, matcher._warped, orb_gray)
                    t_new += time.perf_counter() - ts
                ts = time.perf_counter()
                settle()
                t_match += time.perf_counter() - ts
                if found is not None:
                    n_new_points += add_new_points(m, m.keyframes[k], m.keyframes[kp], found)
                if new_points and own_refs:
                    revisit.changed()
                refs.setdefault(seg, deque(maxlen=n_refs)).append((k, int(fr.index), gray))
                revisit.add(k, int(fr.index), gray)
            pending.append(_Item(i, int(fr.index), gray, poses[i], k, seg, prepared if gray is None else None))
            ts = time.perf_counter()
            drain(False)
            t_match += time.perf_counter() - ts
        ts = time.perf_counter()
        drain(True)
        t_match += time.perf_counter() - ts

        ts = time.perf_counter()
        n_kf_found = 0
        if bool(cfg["all_keyframes"]):
            n_kf_found, pairs = search_all_keyframes(m, slam.fe, cfg)
            fuse(pairs)
        t_search = time.perf_counter() - ts

        # fused points: their frame observations follow the surviving twin
        if alias:
            to = np.arange(m.n_points)
            for a in alias:
                b = a
                while b in alias:
                    b = alias[b]
                to[a] = b
            for i, (pid, xn) in list(frame_obs.items()):
                frame_obs[i] = _dedupe(to[pid], xn)

        t_ba0 = time.perf_counter()
        if not grid_frames:                # the BA then takes its frames from all: these among them
            late()
        ba = _global_ba(slam, frame_obs, start_T, cfg, grid_frames, ba_worker, beside=late)
        late()                             # (a BA that did not run: none left otherwise)
        t_ba = time.perf_counter() - t_ba0

        # every frame's pose against the final map
        ts = time.perf_counter()
        # (the BA's frames too, from their BA pose: the BA took an even subset of their observations,
        # ba_frame_observations; with all of them, 1080p survey 0.1877 -> 0.1868 mm ATE)
        refined: dict[int, np.ndarray] = dict(ba.pop("frame_T"))

        def final_pose(i: int) -> tuple[np.ndarray, np.ndarray]:
            pid, xn = frame_obs[i]
            ok = m.alive[pid]
            return refine_pose(refined.get(i, start_T[i]), m.xyz[pid[ok]], xn[ok].astype(float), f, outlier_px,
                               refraction=rf)
        # each frame on its own (the map is final, a frame's start is its own BA or pass pose): over the
        # re-matching threads (the compiled Gauss-Newton releases the GIL), the results in order as one thread's
        order_ = list(frame_obs)
        results = list(pool.map(final_pose, order_)) if pool is not None else [final_pose(i) for i in order_]
        for i, (T, inl) in zip(order_, results):
            if inl.sum() >= min_obs:
                refined[i] = T
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for k, kf in m.keyframes.items():      # keyframes' own records take the keyframe pose
        i = rec_of.get(kf.frame)
        if i is not None and int(seg_of[i]) == kf.segment:
            refined[i] = kf.T_cw.copy()
    n_written = _write_back(slam, refined)
    t_pose = time.perf_counter() - ts
    after = map_statistics(m, f, frame_obs, refined, rf)
    child_cpu = float(getattr(ba_worker, "cpu_s", 0.0)) - child0
    return {"enabled": True, "time_s": round(time.perf_counter() - t0, 3),
            "cpu_s": round(time.process_time() - c0 + child_cpu, 3),   # this process's and the BA child's
            "ba_child_cpu_s": round(child_cpu, 3) if ba["in_child"] else None,
            "timings_s": {"new_points": round(t_new, 3), "rematch": round(t_match, 3),
                          "all_keyframes_search": round(t_search, 3), "bundle_adjustment": round(t_ba, 3),
                          "rematch_beside_ba": round(t_late, 3), "rematch_beside_ba_cpu": round(c_late, 3),
                          "pose_refinement": round(t_pose, 3)},
            "frames_rematched": n_posed, "frames_rematched_beside_ba": n_late, "frames_normalized_ahead": n_ahead,
            "frames_with_stored_observations": len(frame_obs),
            "frames_in_ba": ba["frames"], "ba_observations": ba["observations"],
            "ba_outliers_removed": ba["outliers"], "ba_iterations": ba["iterations"], "new_keyframe_observations": n_new_kf_obs,
            "all_keyframes_observations": n_kf_found, "keyframe_observations_remeasured": n_remeasured,
            "keyframe_images_warped": matcher.n_warped, "frames_searched_at_all_levels": n_full[0], "revisit_searches": revisit.n_used,
            "points_fused": n_fused, "new_points": n_new_points, "frame_poses_refined": n_written,
            "maps": len({int(seg_of[i]) for i in rec_of.values()}),
            "maps_with_refined_frames": len({int(seg_of[i]) for i in refined}), "before": before, "after": after}


def _dedupe(pid: np.ndarray, xn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    _, first = np.unique(pid, return_index=True)
    first.sort()
    return pid[first], xn[first]


def _global_ba(slam: Any, frame_obs: dict[int, tuple[np.ndarray, np.ndarray]], poses: dict[int, np.ndarray],
               cfg: dict[str, Any], preferred: set[int] | None = None, worker: Any = None,
               beside: Any = None) -> dict[str, Any]:
    """One BA over all keyframes (each segment's first fixed) and a spread subset of frames,
    solved by ``worker`` (a ``BAWorker``) when given and alive, else in this process.

    ``beside``: a function run while the first solve is in the child (before it, when solved
    here), which may read the map and add to ``frame_obs`` / ``poses`` (not the BA's frames):
    the problem is built before it runs and the map changes only after it returns.

    The frames are taken from ``preferred`` when it holds any (those also searched from revisits:
    their observations tie a place's two passes together), else from all with observations.
    (An even spread over all frames took only part of them: reef_lens 450 frames, same tracked
    maps, seed 0 0.745 -> 0.695 mm ATE with these.)"""
    m = slam.map
    cam = slam.fe.camera
    rf = slam.fe.refraction   # observations corrected at the tracked estimate: exact residuals
    kfs = sorted(m.keyframes)
    frames = sorted(frame_obs)
    if preferred:
        frames = sorted(set(frames) & preferred) or frames
    n_max = int(cfg["ba_max_frames"])
    if len(frames) > n_max:
        frames = [frames[j] for j in np.unique(np.linspace(0, len(frames) - 1, n_max).round().astype(int))]
    f = np.array([cam.fx, cam.fy])
    c = np.array([cam.cx, cam.cy])
    # exact refraction: the corrections are taken at the current estimate, so the BA's optimum with
    # them is the exact one only once they no longer move; each further pass takes them again at
    # the previous pass' solution (frames at their BA poses)
    passes = max(1, int(cfg["ba_refraction_passes"])) if rf is not None else 1
    n_outliers, n_iter, frame_T, poses, n_ba_obs = 0, 0, {}, dict(poses), None
    for _ in range(passes):
        n_obs = m.n_observations()
        pts = np.flatnonzero(m.alive[: m.n_points] & (n_obs >= 2))
        if len(kfs) < 2 or len(pts) < 10:
            break
        index_of = np.full(m.n_points, -1, np.int64)
        index_of[pts] = np.arange(len(pts))
        ids, Ts, ok_, opt_, uv_ = [], [], [], [], []
        for k in kfs:
            kf = m.keyframes[k]
            j = index_of[kf.pids] if len(kf.pids) else np.zeros(0, np.int64)
            sel = j >= 0
            ok_.append(np.full(int(sel.sum()), len(ids)))
            opt_.append(j[sel])
            xn = kf.xn[sel] if rf is None else rf.correct_keyframe(kf.T_cw, m.xyz[kf.pids[sel]], kf.xn[sel])
            uv_.append(xn * f + c)
            ids.append(k)
            Ts.append(kf.T_cw)
        n_per = int(cfg["ba_frame_observations"])
        for i in frames:
            pid, xn = frame_obs[i]
            j = index_of[pid]
            sel = np.flatnonzero(j >= 0)
            if len(sel) > n_per:               # an even subset: the frame's pose needs no more, the BA stays small
                sel = sel[np.linspace(0, len(sel) - 1, n_per).round().astype(int)]
            ok_.append(np.full(len(sel), len(ids)))
            opt_.append(j[sel])
            xs = xn[sel].astype(float)
            if rf is not None:
                xs = rf.correct_keyframe(poses[i], m.xyz[pts[j[sel]]], xs)
            uv_.append(xs * f + c)
            ids.append(-1 - i)                 # negative: not a keyframe (apply_solution skips it)
            Ts.append(poses[i])
        fixed_ids = set()                      # each segment's gauge: its first keyframe held
        for s in {m.keyframes[k].segment for k in kfs}:
            seg_kfs = [k for k in kfs if m.keyframes[k].segment == s]
            k0 = slam.atlas.segment_first_kf.get(s)
            fixed_ids.add(k0 if k0 in seg_kfs else seg_kfs[0])
        kfs_arr = np.array(ids, np.int64)
        pb = BAProblem(kfs_arr, np.isin(kfs_arr, list(fixed_ids)), np.array(Ts), pts, m.xyz[pts].copy(),
                       np.concatenate(ok_), np.concatenate(opt_), np.concatenate(uv_),
                       (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height), float(cfg["huber_px"]),
                       int(cfg["ba_iterations"]), float(cfg["ba_function_tolerance"]), int(cfg["ba_dense_max_images"]))
        sol = None
        if worker is not None:
            try:
                worker.submit(pb)
                try:
                    if beside is not None:
                        beside()
                finally:
                    got = worker.collect()      # (also after an error in beside: the child's reply is read)
                sol = got[1] if got is not None else None
            except (RuntimeError, OSError, EOFError):   # the child is gone: solved here instead
                worker = None
        if sol is None:
            if beside is not None:
                beside()                        # (a no-op when it ran already)
            sol = solve_problem(pb)
        beside = None
        n_iter += sol.iterations
        n_outliers += apply_solution(m, pb, sol, float(cfg["ba_outlier_px"]), rf).n_outliers
        frame_T = {-1 - int(k): sol.T_cw[n] for n, k in enumerate(ids) if k < 0}
        poses.update(frame_T)
        n_ba_obs = int(len(pb.obs_kf))
    if n_ba_obs is None:
        return {"frames": 0, "observations": 0, "outliers": 0, "iterations": 0, "frame_T": {}, "in_child": False}
    return {"frames": len(frames), "observations": n_ba_obs, "outliers": n_outliers, "iterations": n_iter,
            "frame_T": frame_T, "in_child": worker is not None}


def _write_back(slam: Any, refined: dict[int, np.ndarray]) -> int:
    """Store refined world→camera poses in the records, relative to their reference keyframes."""
    n = 0
    for i, T_cw in refined.items():
        r = slam.records[i]
        kp = slam.keyframe_pose(r.ref_kf)
        if kp is None:
            continue
        T_kf, _, scale_now = kp
        r.T_c_ref = T_cw @ pose_inverse(T_kf)
        r.ref_scale = scale_now
        n += 1
    return n
