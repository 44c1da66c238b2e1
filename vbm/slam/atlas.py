"""The atlas: a run's map segments, their merges, and keyframe poses through removals.

ORB-SLAM's Atlas / LoopClosing split: ``loop_closing`` finds and verifies a place seen again
(the Sim(3) between two keyframes); the atlas keeps which map segment each keyframe and point
belongs to, the first keyframe of each segment (its gauge), the segments merged into others,
the Sim(3) scale each keyframe has accumulated, and the removed keyframes' poses relative to
the parent that replaced them. All segments share one ``Map`` (one id space for points and
keyframes); a segment is the label ``KeyFrame.segment`` / ``Map.segment``.
"""
from __future__ import annotations

from typing import Any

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
        self.merges: list[dict[str, Any]] = []    # what each merge joined, where and how (for run.json)
        self.loop_edges: set[tuple[int, int]] = set()   # (keyframe, keyframe) of every loop and merge, for the pose graph
        # keyframes held fixed in a segment's global BA beside its first: the first keyframe of each
        # map merged in through a shared frame (no points connect the two parts: each needs a gauge)
        self.gauge_kfs: dict[int, list[int]] = {}
        self._next_label = 1                      # the first map is 0

    def new_segment(self) -> int:
        """Label for a new map (never one in use, even after tracking returned to an older map)."""
        self._next_label += 1
        return self._next_label - 1

    def release_segment(self, label: int) -> None:
        """Give back the label ``new_segment`` just returned, unused (a new map that did not start)."""
        if label == self._next_label - 1:
            self._next_label -= 1

    def keyframe_removed(self, k: int, parent: int, T_k_parent: np.ndarray) -> None:
        """Remember where culled keyframe ``k`` sat relative to ``parent`` (its frames follow it)."""
        self.removed_kf[k] = (parent, T_k_parent, self.kf_scale.get(parent, 1.0))

    def segments(self) -> list[int]:
        """Labels of the maps that hold keyframes, oldest first."""
        return sorted({kf.segment for kf in self.map.keyframes.values()})

    def keyframes_of(self, segment: int) -> list[int]:
        """Ids of the keyframes of one map, in order."""
        return sorted(k for k, x in self.map.keyframes.items() if x.segment == segment)

    def merged_into(self, segment: int) -> set[int]:
        """Labels of every map merged (directly or through others) into ``segment``."""
        out: set[int] = set()
        todo = [segment]
        while todo:
            s = todo.pop()
            for new, old in self.merged.items():
                if old == s and new not in out:
                    out.add(new)
                    todo.append(new)
        return out

    def root(self, segment: int) -> int:
        """The label a map has now: its own, or that of the map it was merged into (through others)."""
        while segment in self.merged:
            segment = self.merged[segment]
        return segment

    def merges_report(self, number: dict[int, int]) -> list[dict[str, Any]]:
        """The merges for run.json; ``into_segment`` is the file segment number of where the map ended."""
        return [{**r, "into_segment": number.get(self.root(r["into"]))} for r in self.merges]

    def merge(self, new: int, old: int, S: np.ndarray, pairs: np.ndarray, info: dict[str, Any] | None = None) -> None:
        """Move segment ``new`` into ``old``'s world frame by the similarity S (X_old = S X_new).

        Its points and keyframes take the label ``old``; matched point pairs (new id, old id)
        are fused into the old map's points. ``info`` (where the merge was found) is kept for run.json.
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
        self.gauge_kfs.setdefault(old, []).extend(self.gauge_kfs.pop(new, []))   # its own gauges come along
        if info and "keyframe" in info and "loop_keyframe" in info:
            self.loop_edges.add((int(info["keyframe"]), int(info["loop_keyframe"])))
        self.merges.append({"map": int(new), "into": int(old), "keyframes": len(side),
                            "scale": float(np.cbrt(np.linalg.det(S[:3, :3]))), "fused_points": int(len(pairs)),
                            **(info or {})})

    def rescale(self, segment: int, c: float) -> None:
        """Scale map ``segment`` by ``c`` about its world origin (points, keyframes, and through
        ``kf_scale`` every frame tracked against them): a metric scale found after tracking."""
        S = np.diag([c, c, c, 1.0])
        m = self.map
        pts = np.flatnonzero(m.alive[: m.n_points] & (m.segment[: m.n_points] == segment))
        m.xyz[pts] *= c
        for k, kf in m.keyframes.items():
            if kf.segment == segment:
                self.kf_scale[k] = self.kf_scale.get(k, 1.0) * apply_sim3_to_keyframe(kf, S)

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
