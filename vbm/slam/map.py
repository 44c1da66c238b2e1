"""The SLAM map: keyframes, map points (struct-of-arrays, growable) and the covisibility graph.

Map points live in column arrays (positions, descriptors, colours, observation counts) so that
projection, matching and bundle-adjustment setup are vectorised; ``MapPoint`` is a read-only
view of one row for people and tests. A keyframe keeps its pose, its observations (map point
ids with normalised coordinates) and its ORB keypoints/descriptors for relocalisation and
place recognition — never its image (memory stays bounded).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass
class KeyFrame:
    """A keyframe: pose T_cw (world→camera), observations and ORB features."""

    id: int
    frame: int
    timestamp: float
    T_cw: np.ndarray
    segment: int = 0
    pids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    xn: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    kp_xn: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    desc: np.ndarray = field(default_factory=lambda: np.zeros((0, 32), np.uint8))
    kp_pid: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    bow: dict | None = None
    alive: bool = True

    def add_observations(self, pids: np.ndarray, xn: np.ndarray) -> None:
        """Append observations (ids [M], normalised coordinates [M,2])."""
        self.pids = np.concatenate([self.pids, np.asarray(pids, np.int64)])
        self.xn = np.concatenate([self.xn, np.asarray(xn, float).reshape(-1, 2)])

    def remove_observations(self, pids: np.ndarray) -> None:
        """Drop the observations of the given map point ids."""
        pids = np.asarray(pids, np.int64).ravel()
        if len(pids) == 1:
            # one id (a fused point, a BA outlier: the common case): find it and cut it out by slices,
            # ~10x faster than isin and a boolean mask over ~1,000 observations
            at = np.flatnonzero(self.pids == pids[0])
            if len(at) == 0:
                return
            if len(at) == 1:
                i = int(at[0])
                self.pids = np.concatenate([self.pids[:i], self.pids[i + 1:]])
                self.xn = np.concatenate([self.xn[:i], self.xn[i + 1:]])
                return
        keep = ~np.isin(self.pids, pids)
        self.pids, self.xn = self.pids[keep], self.xn[keep]

    @property
    def T_wc(self) -> np.ndarray:
        """Camera-to-world pose."""
        T = np.eye(4)
        R = self.T_cw[:3, :3]
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ self.T_cw[:3, 3]
        return T


@dataclass(frozen=True)
class MapPoint:
    """A read-only view of one map point."""

    id: int
    xyz: np.ndarray
    descriptor: np.ndarray
    color: np.ndarray
    keyframes: tuple[int, ...]
    alive: bool


class Map:
    """Keyframes, map points and covisibility (shared-point counts between keyframes)."""

    def __init__(self, capacity: int = 4096):
        self.keyframes: dict[int, KeyFrame] = {}
        self._n = 0
        self.xyz = np.zeros((capacity, 3))
        self.desc = np.zeros((capacity, 32), np.uint8)
        self.color = np.zeros((capacity, 3), np.uint8)
        self.alive = np.zeros(capacity, bool)
        self.segment = np.zeros(capacity, np.int32)
        # frames in which a point should have been seen / was matched (ORB-SLAM's found ratio)
        self.n_visible = np.zeros(capacity, np.int32)
        self.n_found = np.zeros(capacity, np.int32)
        self.point_kfs: list[list[int]] = []
        self.covis: dict[int, Counter] = {}
        self._next_kf = 0

    # -- points ---------------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        """Number of point ids ever created (dead ones included)."""
        return self._n

    @property
    def n_alive(self) -> int:
        return int(self.alive[: self._n].sum())

    def _grow(self, need: int) -> None:
        cap = len(self.alive)
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("xyz", "desc", "color", "alive", "segment", "n_visible", "n_found"):
            a = getattr(self, name)
            b = np.zeros((new,) + a.shape[1:], a.dtype)
            b[:cap] = a
            setattr(self, name, b)

    def add_points(self, xyz: np.ndarray, desc: np.ndarray, color: np.ndarray, segment: int = 0) -> np.ndarray:
        """Create points; returns their ids [M]."""
        m = len(xyz)
        self._grow(self._n + m)
        ids = np.arange(self._n, self._n + m)
        self.xyz[ids] = xyz
        self.desc[ids] = desc
        self.color[ids] = color
        self.alive[ids] = True
        self.segment[ids] = segment
        self.n_visible[ids] = 1
        self.n_found[ids] = 1
        self.point_kfs.extend([] for _ in range(m))
        self._n += m
        return ids

    def kill_points(self, ids: np.ndarray) -> None:
        """Mark points dead (culled); their observations are ignored from now on."""
        ids = np.asarray(ids, np.int64)
        self.alive[ids] = False

    def point(self, pid: int) -> MapPoint:
        return MapPoint(pid, self.xyz[pid].copy(), self.desc[pid].copy(), self.color[pid].copy(),
                        tuple(self.point_kfs[pid]), bool(self.alive[pid]))

    def n_observations(self) -> np.ndarray:
        """Observation count per point id [n_points]."""
        return np.fromiter((len(k) for k in self.point_kfs), np.int64, self._n)

    # -- keyframes ------------------------------------------------------------------------
    def new_keyframe(self, frame: int, timestamp: float, T_cw: np.ndarray, segment: int = 0) -> KeyFrame:
        kf = KeyFrame(self._next_kf, frame, timestamp, np.array(T_cw, float), segment)
        self.keyframes[kf.id] = kf
        self.covis[kf.id] = Counter()
        self._next_kf += 1
        return kf

    def add_observations(self, kf: KeyFrame, pids: np.ndarray, xn: np.ndarray) -> None:
        """Record that keyframe ``kf`` sees points ``pids`` at ``xn``, updating covisibility."""
        pids = np.asarray(pids, np.int64)
        kf.add_observations(pids, xn)
        cv = self.covis[kf.id]
        for p in pids.tolist():
            lst = self.point_kfs[p]
            for k2 in lst:
                cv[k2] += 1
                self.covis[k2][kf.id] += 1
            lst.append(kf.id)

    def remove_observation(self, kf: KeyFrame, pids: np.ndarray) -> None:
        """Forget that ``kf`` sees ``pids`` (BA outliers); covisibility counts follow."""
        pids = np.asarray(pids, np.int64)
        kf.remove_observations(pids)
        cv = self.covis[kf.id]
        for p in pids.tolist():
            lst = self.point_kfs[p]
            if kf.id in lst:
                lst.remove(kf.id)
                for k2 in lst:
                    cv[k2] -= 1
                    self.covis[k2][kf.id] -= 1

    def remove_keyframe(self, kf_id: int) -> None:
        """Delete a redundant keyframe and its observations."""
        kf = self.keyframes.pop(kf_id)
        for p in kf.pids.tolist():
            lst = self.point_kfs[p]
            if kf_id in lst:
                lst.remove(kf_id)
        for k2 in self.covis.pop(kf_id):
            if k2 in self.covis:
                self.covis[k2].pop(kf_id, None)
        kf.alive = False

    def covisible(self, kf_id: int, min_shared: int = 1) -> list[int]:
        """Keyframes sharing ≥ ``min_shared`` points with ``kf_id``, most shared first (ties by id)."""
        c = self.covis.get(kf_id, {})
        return [k for k, n in sorted(c.items(), key=lambda kv: (-kv[1], kv[0]))
                if n >= min_shared and k in self.keyframes]

    def local_points(self, kf_ids: list[int]) -> np.ndarray:
        """Ids of alive points seen by any of ``kf_ids`` (sorted, unique)."""
        if not kf_ids:
            return np.zeros(0, np.int64)
        p = np.unique(np.concatenate([self.keyframes[k].pids for k in kf_ids]))
        return p[self.alive[p]]
