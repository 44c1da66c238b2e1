"""Which frames each keyframe is matched with, its depth range, and the frames decoded once, in order.

Every posed frame of the run can be a neighbour (the trajectory has a pose for each), so a
keyframe gets the frames whose baseline is closest to ``baseline_ratio`` × its scene depth —
half before it in time and half after, so that a surface hidden on one side is seen on the
other. The video is decoded once, front to back; a frame is kept (as a small grey image in
the virtual camera) only while a keyframe still needs it, so memory stays bounded however
long the dive is.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from vbm.dense.depth import VirtualCamera
from vbm.dense.run_input import RunInput
from vbm.errors import ConfigError, DataError


@dataclass
class KeyframePlan:
    """One keyframe to give depth: its frame, its neighbours' frames and its depth range (run units)."""

    frame: int
    neighbours: list[int]
    depth_range: tuple[float, float]
    median_depth: float


def _scene_depths(run: RunInput, frame: int, T_wc: np.ndarray, vcam: VirtualCamera) -> np.ndarray:
    """Depths (camera z) of the sparse points this keyframe sees (observed, else inside its view)."""
    P = run.points
    idx = run.kf_points.get(int(frame))
    if idx is not None and len(idx) >= 10:
        P = P[idx]
    Rcw = T_wc[:3, :3].T
    Pc = (P - T_wc[:3, 3]) @ Rcw.T
    Pc = Pc[Pc[:, 2] > 0]
    if idx is None or len(idx) < 10:
        uv = Pc[:, :2] / Pc[:, 2:3] * [vcam.K[0, 0], vcam.K[1, 1]] + [vcam.K[0, 2], vcam.K[1, 2]]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < vcam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < vcam.height)
        Pc = Pc[inside]
    return Pc[:, 2]


def _fill_spacing(run: RunInput, kfs: np.ndarray, vcam: VirtualCamera, ratio: float, gap_s: float) -> np.ndarray:
    """The keyframes plus posed frames between those farther apart than ``ratio`` × their scene depth.

    A depth map is valid only where both neighbours see the pixel, a band of about half the image
    along the motion (survey at 1.3 m: 0.75 of 1.4 m); where keyframes lie 14–17 frames apart,
    seabed between them was seen by one depth map only and TSDF fusion (``fusion.min_weight`` 2)
    left it out of the map: holes across the track.
    """
    out = [int(kfs[0])] if len(kfs) else []
    centres = run.T_wc[:, :3, 3]
    for a, b in zip(kfs[:-1], kfs[1:]):
        ia, ib = int(np.searchsorted(run.frames, a)), int(np.searchsorted(run.frames, b))
        z = _scene_depths(run, int(a), run.T_wc[ia], vcam)
        dist = float(np.linalg.norm(centres[ib] - centres[ia]))
        if len(z) >= 5 and ib - ia > 1 and abs(run.timestamps[ib] - run.timestamps[ia]) <= gap_s:
            step = ratio * float(np.median(z))
            n_extra = int(np.ceil(dist / step)) - 1 if step > 0 else 0
            if n_extra > 0:
                between = np.arange(ia + 1, ib)
                along = np.linalg.norm(centres[between] - centres[ia], axis=1)
                for k in range(1, n_extra + 1):
                    out.append(int(run.frames[between[np.argmin(np.abs(along - k * dist / (n_extra + 1)))]]))
        out.append(int(b))
    return np.unique(np.asarray(out, np.int64))


def plan_keyframes(run: RunInput, vcam: VirtualCamera, cfg: dict[str, Any]) -> list[KeyframePlan]:
    """The keyframes that get a depth map, each with its neighbours and depth range."""
    J = int(cfg.get("neighbours", 2))
    ratio = float(cfg.get("baseline_ratio", 0.12))
    min_ratio = float(cfg.get("min_baseline_ratio", 0.04))
    gap = float(cfg.get("max_frame_gap_s", 4.0))
    lo_p, hi_p = cfg.get("range_percentiles", [2, 98])
    margin = float(cfg.get("range_margin", 0.35))
    kfs = run.kf_frames
    cap = cfg.get("max_keyframes")
    if cap is not None and len(kfs) > int(cap):
        kfs = kfs[np.unique(np.round(np.linspace(0, len(kfs) - 1, int(cap))).astype(int))]
    elif cfg.get("max_spacing_ratio") is not None:
        kfs = _fill_spacing(run, kfs, vcam, float(cfg["max_spacing_ratio"]), gap)
    # keyframe poses are bundle-adjusted; other frames' poses are less exact in rotation, which
    # depth over a short baseline feels most (0.1 deg at baseline/depth 0.12 is ~1.5 % of depth).
    # But keyframes can lie far apart (a survey over open sand: 17 frames, baseline/depth 0.34,
    # where ZNCC windows no longer look alike and 16 % of the pixels got depth): "auto" takes a
    # keyframe when one lies within keyframe_tolerance × the wanted baseline, else the best frame.
    source = str(cfg.get("neighbours_from", "auto"))
    if source not in ("auto", "keyframes", "frames"):
        raise ConfigError(f"depth.neighbours_from must be auto, keyframes or frames, got {source!r}",
                          field="neighbours_from")
    tolerance = float(cfg.get("keyframe_tolerance", 0.5))
    is_kf = np.isin(run.frames, run.kf_frames)
    centres = run.T_wc[:, :3, 3]
    axes = run.T_wc[:, :3, 2]
    plans: list[KeyframePlan] = []
    for f in kfs:
        i = int(np.searchsorted(run.frames, f))
        T = run.T_wc[i]
        z = _scene_depths(run, f, T, vcam)
        if len(z) < 5:
            continue
        zl, zh, zm = (float(np.percentile(z, q)) for q in (lo_p, hi_p, 50))
        near, far = zl * (1 - margin), zh * (1 + margin)
        near = max(near, 0.05 * zm)
        base = np.linalg.norm(centres - centres[i], axis=1)
        near_in_time = np.abs(run.timestamps - run.timestamps[i]) <= gap
        same_view = axes @ axes[i] > np.cos(np.radians(30.0))   # roughly the same viewing direction
        usable = near_in_time & same_view & (base >= min_ratio * zm)
        usable[i] = False
        if source == "keyframes":
            usable &= is_kf
        cost = np.abs(base - ratio * zm)
        chosen: list[int] = []
        before = np.flatnonzero(usable & (run.frames < f))
        after = np.flatnonzero(usable & (run.frames > f))
        sides = [before, after]
        want = [J // 2, J - J // 2]
        for s, side in enumerate(sides):
            if source == "auto":
                kf_side = side[is_kf[side]]
                good = kf_side[cost[kf_side] <= tolerance * ratio * zm]
                if len(good) >= want[s]:
                    side = good
            if len(side):
                chosen += side[np.argsort(cost[side], kind="stable")[:want[s]]].tolist()
        if len(chosen) < J:     # one side has too few: fill from the rest
            rest = np.setdiff1d(np.flatnonzero(usable), chosen)
            chosen += rest[np.argsort(cost[rest], kind="stable")[:J - len(chosen)]].tolist()
        if not chosen:
            continue
        plans.append(KeyframePlan(int(f), sorted(int(run.frames[c]) for c in chosen), (near, far), zm))
    if not plans:
        raise DataError("no keyframe has a neighbour with enough baseline for depth (camera barely moved?)",
                        path=run.run_dir)
    return plans


def stream_keyframes(run: RunInput, plans: list[KeyframePlan], vcam: VirtualCamera,
                     on_frame: Callable[[int], None] | None = None, depth: bool = True
                     ) -> Iterator[tuple[KeyframePlan, np.ndarray, np.ndarray | None, list[np.ndarray]]]:
    """Decode the video once and yield (plan, keyframe colour BGR [virtual], its grey, neighbours' grey).

    Grey images are float32 in the virtual camera; a decoded frame is kept only while a
    pending keyframe needs it. ``depth`` False: the keyframes' colour images only (grey None,
    no neighbours decoded), for colouring after the depth maps.
    """
    from vbm.io.video import FrameReader

    if not depth:
        plans = [replace(p, neighbours=[]) for p in plans]
    needed: dict[int, int] = {}
    for p in plans:
        for f in [p.frame, *p.neighbours]:
            needed[f] = needed.get(f, 0) + 1
    first, last = min(needed), max(needed)
    reader = FrameReader(run.video, start_frame=first, end_frame=last + 1, topic=run.topic)
    cache: dict[int, np.ndarray] = {}
    colour: dict[int, np.ndarray] = {}
    kf_set = {p.frame for p in plans}
    pending = sorted(plans, key=lambda p: max([p.frame, *p.neighbours]))
    pi = 0
    for fr in reader:
        if on_frame is not None:
            on_frame(fr.index)
        if fr.index in needed:
            img = vcam.remap(fr.image)
            cache[fr.index] = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) if depth else None
            if fr.index in kf_set:
                colour[fr.index] = img
        while pi < len(pending) and max([pending[pi].frame, *pending[pi].neighbours]) <= fr.index:
            p = pending[pi]
            pi += 1
            if all(f in cache for f in [p.frame, *p.neighbours]):
                yield p, colour[p.frame], cache[p.frame], [cache[f] for f in p.neighbours]
            for f in [p.frame, *p.neighbours]:
                needed[f] -= 1
                if needed[f] == 0:
                    cache.pop(f, None)
                    colour.pop(f, None)
        if pi >= len(pending):
            break
