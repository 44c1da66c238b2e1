"""Twin keyframes: one video frame that became a keyframe of two maps later joined into one.

A map begun at a loss starts from the last frame the old map posed (``Atlas.start_bridge``);
when the old map had made that frame a keyframe too, the joined map holds two keyframes of the
same image with nearly the same pose (a shared-frame merge fuses no points: the two maps'
features were found separately). Left so, the frame has two poses, COLMAP's images.txt names one
image twice, and the two parts of the map meet only through the gauge each keeps in global BA.

After the last frame each such pair becomes one keyframe: the two keyframes' observations of one
seabed feature — the same image place within ``fuse_px``, the same depth seen from the frame
within ``max_log_depth`` and ORB descriptors within ``max_hamming`` — fuse into one map point
(ORB-SLAM's Fuse after a map merge), the dropped twin's other observations move to the kept one,
and the dropped keyframe follows the kept one through the atlas like a culled keyframe. The kept
twin is a map's first keyframe when one of them is (that map's gauge), else the older one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from vbm.slam.loop_closing import fuse_points
from vbm.slam.map import KeyFrame, Map
from vbm.slam.tracking import project


@dataclass
class TwinFusion:
    """One pair made one keyframe: ``dropped`` now follows ``kept``; ``fused`` points became one."""

    frame: int
    kept: int
    dropped: int
    fused: int
    moved_observations: int


def find_twins(m: Map) -> list[tuple[int, int]]:
    """(keyframe, keyframe) pairs of one map that are the same frame, in frame order; a frame
    that is a keyframe three times gives two pairs with the oldest."""
    by: dict[tuple[int, int], list[int]] = {}
    for k, kf in m.keyframes.items():
        by.setdefault((kf.segment, kf.frame), []).append(k)
    out = []
    for _, ks in sorted(by.items(), key=lambda kv: kv[0][::-1]):      # by frame
        ks = sorted(ks)
        out += [(ks[0], k) for k in ks[1:]]
    return out


def same_points(m: Map, a: KeyFrame, b: KeyFrame, f: float, cfg: dict[str, Any]) -> np.ndarray:
    """(point seen by ``b``, point seen by ``a``) pairs that are one seabed feature: mutual nearest
    image places within ``fuse_px`` (``f``: focal length in pixels), depths from ``a`` agreeing
    within ``max_log_depth`` and descriptors within ``max_hamming``."""
    ia, ib = m.alive[a.pids], m.alive[b.pids]
    pa, xa, pb, xb = a.pids[ia], a.xn[ia], b.pids[ib], b.xn[ib]
    common = np.intersect1d(pa, pb)             # already one point: nothing to fuse
    sa, sb = ~np.isin(pa, common), ~np.isin(pb, common)
    pa, xa, pb, xb = pa[sa], xa[sa], pb[sb], xb[sb]
    if not len(pa) or not len(pb):
        return np.zeros((0, 2), np.int64)
    r = float(cfg["fuse_px"]) / f
    d_ba, j_ba = cKDTree(xa).query(xb, k=1, distance_upper_bound=r)
    _, j_ab = cKDTree(xb).query(xa, k=1, distance_upper_bound=r)
    ib_ = np.flatnonzero(np.isfinite(d_ba))
    ja = j_ba[ib_]
    ib_ = ib_[j_ab[ja] == ib_]                   # mutual nearest
    ja = j_ba[ib_]
    if not len(ib_):
        return np.zeros((0, 2), np.int64)
    _, za = project(a.T_cw, m.xyz[pa[ja]])
    _, zb = project(a.T_cw, m.xyz[pb[ib_]])
    ok = (za > 0) & (zb > 0)
    lr = np.full(len(za), np.inf)
    lr[ok] = np.abs(np.log(zb[ok] / za[ok]))
    ham = np.unpackbits(m.desc[pa[ja]] ^ m.desc[pb[ib_]], axis=1).sum(1)
    keep = (lr <= float(cfg["max_log_depth"])) & (ham <= int(cfg["max_hamming"]))
    return np.stack([pb[ib_][keep], pa[ja][keep]], 1).astype(np.int64)


def fuse_twin(m: Map, kept: KeyFrame, dropped: KeyFrame, f: float, cfg: dict[str, Any]) -> TwinFusion:
    """Make twins ``kept`` and ``dropped`` one keyframe (see the module doc); the caller removes
    ``dropped`` from the map and tells the atlas (``Atlas.keyframe_removed``)."""
    pairs = same_points(m, kept, dropped, f, cfg)
    fused = fuse_points(m, pairs)
    move = ~np.isin(dropped.pids, kept.pids) & m.alive[dropped.pids]
    if move.any():
        m.add_observations(kept, dropped.pids[move], dropped.xn[move])
    return TwinFusion(int(kept.frame), int(kept.id), int(dropped.id), int(fused), int(move.sum()))
