"""The atlas: a run's map segments, their merges, and keyframe poses through removals.

ORB-SLAM's Atlas / LoopClosing split: ``loop_closing`` finds and verifies a place seen again
(the Sim(3) between two keyframes); the atlas keeps which map segment each keyframe and point
belongs to, the first keyframe of each segment (its gauge), the segments merged into others,
the Sim(3) scale each keyframe has accumulated, and the removed keyframes' poses relative to
the parent that replaced them. All segments share one ``Map`` (one id space for points and
keyframes); a segment is the label ``KeyFrame.segment`` / ``Map.segment``.
"""
from __future__ import annotations

import numpy as np

from vbm.slam.loop_closing import apply_sim3_to_keyframe, fuse_points
from vbm.slam.map import Map


class Atlas:
    """Segment bookkeeping over one ``Map``."""

    def __init__(self, m: Map):
        self.map = m
        self.segment_first_kf: dict[int, int] = {}
        self.merged: dict[int, int] = {}          # segment -> segment it was merged into
        self.removed_kf: dict[int, tuple[int, np.ndarray, float]] = {}  # id -> (parent, T_removed_parent, parent scale)
        self.kf_scale: dict[int, float] = {}      # accumulated scale of Sim(3) corrections per keyframe

    def keyframe_removed(self, k: int, parent: int, T_k_parent: np.ndarray) -> None:
        """Remember where culled keyframe ``k`` sat relative to ``parent`` (its frames follow it)."""
        self.removed_kf[k] = (parent, T_k_parent, self.kf_scale.get(parent, 1.0))

    def merge(self, new: int, old: int, S: np.ndarray, pairs: np.ndarray) -> None:
        """Move segment ``new`` into ``old``'s world frame by the similarity S (X_old = S X_new).

        Its points and keyframes take the label ``old``; matched point pairs (new id, old id)
        are fused into the old map's points.
        """
        m = self.map
        side = sorted(k for k, x in m.keyframes.items() if x.segment == new)
        pts = np.flatnonzero(m.alive[: m.n_points] & (m.segment[: m.n_points] == new))
        m.xyz[pts] = m.xyz[pts] @ S[:3, :3].T + S[:3, 3]
        m.segment[pts] = old
        for k in side:
            sc = apply_sim3_to_keyframe(m.keyframes[k], S)
            self.kf_scale[k] = self.kf_scale.get(k, 1.0) * sc
            m.keyframes[k].segment = old
        fuse_points(m, pairs)
        self.merged[new] = old

    def keyframe_pose(self, k: int) -> tuple[np.ndarray, int, float] | None:
        """(world→camera pose, segment, accumulated scale) of keyframe ``k``.

        A removed keyframe follows its parent: T_k = T_k_parent · T_parent, the translation of
        T_k_parent rescaled by the Sim(3) corrections the parent received since the removal.
        """
        T = np.eye(4)
        seen = 0
        while k not in self.map.keyframes:
            if k not in self.removed_kf or seen > 10_000:
                return None
            parent, T_k_p, s_at = self.removed_kf[k]
            T_k_p = T_k_p.copy()
            T_k_p[:3, 3] *= self.kf_scale.get(parent, 1.0) / s_at
            T = T @ T_k_p
            k = parent
            seen += 1
        kf = self.map.keyframes[k]
        return T @ kf.T_cw, kf.segment, self.kf_scale.get(k, 1.0)
