"""The atlas: a run's map segments, their merges, and keyframe poses through removals.

ORB-SLAM's Atlas / LoopClosing split: ``loop_closing`` finds and verifies a place seen again
(the Sim(3) between two keyframes); the atlas keeps which map segment each keyframe and point
belongs to, the first keyframe of each segment (its gauge), the segments merged into others,
the Sim(3) scale each keyframe has accumulated, and the removed keyframes' poses relative to
the parent that replaced them. All segments share one ``Map`` (one id space for points and
keyframes); a segment is the label ``KeyFrame.segment`` / ``Map.segment``.

It also decides how maps are joined: by a frame two maps share (a map begun at a loss from
the last frame the old map posed, ``try_bridge``; refused ones are kept and tried again,
``retry_bridges``), by a verified place seen again (``close_loop``: a loop within a map or a
merge of two), and after the last frame by place recognition over every remaining pair
(``merge_one_pair``). ``SlamSystem`` orchestrates: it calls these and follows a merge that moved
the map it is tracking (``Joined``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from vbm.geometry.lie import pose_inverse
from vbm.geometry.triangulation import camera_centre
from vbm.slam.bow import Vocabulary
from vbm.slam.loop_closing import (LoopCandidate, apply_sim3_to_keyframe, correct_loop, fuse_points,
                                   other_maps_near_in_time, verify)
from vbm.slam.map import KeyFrame, Map
from vbm.slam.map_scale import depth_log_ratios, log_ratio_stats, plane_scale
from vbm.slam.wide_baseline import local_window


@dataclass
class Joined:
    """A merge that moved map ``moved`` into ``into``'s world frame; ``scale`` multiplies the moved
    map's translations (the tracker's velocity follows it when it was tracking ``moved``)."""

    moved: int
    into: int
    scale: float


class Atlas:
    """Segment bookkeeping over one ``Map``, and the joining of its segments.

    ``cfg`` is the tracking configuration (``relocalization.bridge``, ``wide_baseline.window``,
    ``loop_closing``, ``seed``); ``events`` and ``stats`` are the run's event list and counters
    (shared with ``SlamSystem``, so run.json lists them in the order they happened).
    """

    def __init__(self, m: Map, cfg: dict[str, Any], events: list[dict[str, Any]] | None = None,
                 stats: dict[str, int] | None = None):
        self.map = m
        self.cfg = cfg
        self.events: list[dict[str, Any]] = [] if events is None else events
        self.stats: dict[str, int] = {} if stats is None else stats
        self.pending_bridges: list[dict[str, Any]] = []   # refused shared-frame merges, tried again later
        # what the merge checks tried and why they refused, per kind (for run.json)
        self.checks: dict[str, dict[str, int]] = {"tracking": {}, "final": {}, "shared_frame": {}}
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
        self.final_tried: set[tuple[int, int]] = set()   # keyframe pairs the final pass verified (and refused)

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

        A removed keyframe follows its parent: T_k = T_k_parent · T_parent. The translation of
        each link of a chain k → p₀ → p₁ → … → root (each culled into the next) is rescaled by
        every Sim(3) correction since that link was made: g_j = s(p_j) / s_at_j, where s(p_j) is
        p_j's accumulated scale (frozen at its own removal, after which its corrections went to
        p_{j+1}), and link i takes ∏_{j≥i} g_j. The accumulated scale returned for a removed ``k``
        is its own (frozen) scale times ∏_j g_j, so a frame recorded against ``k`` with
        ``ref_scale`` = k's scale then is rescaled by the whole chain's corrections too. (Link i
        took g_i alone before: a map rescaled after tracking, ``approx_exact``'s working-distance
        scale 0.68 on the 30 mm tube survey, left the frames of a keyframe culled twice up to
        0.09 map units off, and the refinement, which searches from those poses, found 12-60 of
        their ~900 points and turned them by up to 11.5°.)
        """
        links: list[tuple[np.ndarray, float]] = []
        k0, seen = k, 0
        while k not in self.map.keyframes:
            if k not in self.removed_kf or seen > 10_000:
                return None
            parent, T_k_p, s_at = self.removed_kf[k]
            links.append((T_k_p, self.kf_scale.get(parent, 1.0) / s_at))
            k = parent
            seen += 1
        kf = self.map.keyframes[k]
        G, g = [1.0] * len(links), 1.0
        for i in range(len(links) - 1, -1, -1):  # link i takes prod_{j>=i} g_j
            g *= links[i][1]
            G[i] = g
        T = np.eye(4)
        for (T_k_p, _), G_i in zip(links, G):    # T_k0,p0 · T_p0,p1 · … (in that order: the same bits as before
            T_k_p = T_k_p.copy()                 # when nothing was rescaled)
            T_k_p[:3, 3] *= G_i
            T = T @ T_k_p
        T = T @ kf.T_cw
        scale = self.kf_scale.get(k0, 1.0) * g if links else self.kf_scale.get(k, 1.0)
        return T, kf.segment, scale

    def gauges(self, segment: int, first: int, min_shared: int) -> list[int]:
        """Keyframes a global BA of ``segment`` holds fixed: ``first``, and the gauge of each part
        merged in through a shared frame that no points connect (``min_shared`` shared points make a
        covisibility edge) to a part already held. Once a merge by place recognition or a loop fuses
        points across a shared-frame join, the parts are one problem: a second fixed keyframe there
        would hold the join's scale error in place instead of letting the BA remove it."""
        m = self.map
        kfs = sorted(k for k, x in m.keyframes.items() if x.segment == segment)
        row = {k: r for r, k in enumerate(kfs)}
        edges = np.array([(row[k], row[k2]) for k in kfs for k2, n in m.covis.get(k, {}).items()
                          if n >= min_shared and k2 in row], np.int64).reshape(-1, 2)
        graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(kfs), len(kfs)))
        labels = connected_components(graph, directed=False)[1]
        comp = dict(zip(kfs, labels.tolist()))
        out = [first]
        held = {comp.get(first)}
        for g in self.gauge_kfs.get(segment, []):
            if g in comp and comp[g] not in held:
                out.append(g)
                held.add(comp[g])
        return out

    def count(self, kind: str, what: str) -> None:
        """One more ``what`` in the merge checks of ``kind`` (run.json's merge_checks)."""
        c = self.checks[kind]
        c[what] = c.get(what, 0) + 1

    def surviving(self, k: int) -> int | None:
        """Keyframe ``k``, or the nearest surviving parent it was culled into."""
        seen = 0
        while k not in self.map.keyframes:
            if k not in self.removed_kf or seen > 10_000:
                return None
            k = self.removed_kf[k][0]
            seen += 1
        return k

    # -- maps joined by a shared frame ---------------------------------------------------
    def start_bridge(self, bridge: dict[str, Any], kf0: int, f: float) -> Joined | None:
        """A map that started (first keyframe ``kf0``) from a frame the previous map posed
        (``bridge``: that map's segment, frame, keyframe, the frame's pose relative to it and
        the keyframe's scale then): merge it by that shared frame now; if refused, keep it for
        ``retry_bridges``."""
        p = {"bridge": bridge, "kf0": kf0, "tries": 0}
        got = self.try_bridge(p, f)
        if got is False:
            self.pending_bridges.append(p)
        return got or None

    def retry_bridges(self, f: float, final: bool = False) -> list[Joined]:
        """Try the refused shared-frame merges again: a new map's first points come from a short
        baseline and cover little of the shared frame; a few keyframes later the map holds many
        more points there, refined by local BA, and the depth-ratio scale is better determined.
        During tracking a pending bridge is tried at each of its map's next ``retry_keyframes``
        keyframes; ``final``: once more after the last frame, with every map as it ended."""
        if not self.pending_bridges:
            return []
        n_max = int(self.cfg["relocalization"]["bridge"]["retry_keyframes"])
        keep, joined = [], []
        for p in self.pending_bridges:
            if not final and p["tries"] >= n_max:
                keep.append(p)
                continue
            p["tries"] += 1
            got = self.try_bridge(p, f, retry=True)
            if got is False:
                keep.append(p)
            elif got is not None:
                joined.append(got)
        self.pending_bridges = keep
        return joined

    def try_bridge(self, p: dict[str, Any], f: float, retry: bool = False) -> Joined | bool | None:
        """Merge two maps by a frame both posed: the merge (``Joined``), False refused (worth
        another try), None nothing to do (already in one map, or a keyframe is gone).

        The old map's pose of that frame gives the rotation and translation of the Sim(3); its
        scale is the median ratio of the old map's depths to the new map's at the same image
        places: each map's local points around the frame projected into it, old ones paired with
        new ones within ``bridge.radius_px`` (a seabed's depth varies smoothly across the image;
        ``f`` is the focal length in pixels). Refused with fewer than ``bridge.min_pairs`` pairs,
        a spread of log-ratios above ``bridge.max_spread`` or a standard error of their median
        above ``bridge.max_scale_error``. The map with fewer keyframes moves into the other's frame.
        """
        m, bc, b = self.map, self.cfg["relocalization"]["bridge"], p["bridge"]
        kp_old = self.keyframe_pose(b["kf"])
        k_new = self.surviving(p["kf0"])
        k_old = self.surviving(b["kf"])
        if kp_old is None or k_new is None or k_old is None:
            return None
        T_kf_old, seg_old, scale_now = kp_old
        kf0 = m.keyframes[k_new]
        T_new = self.keyframe_pose(p["kf0"])[0]    # the shared frame in the new map
        seg_new = kf0.segment
        if seg_new == seg_old:
            return None
        T_c_kf = b["T_c_kf"].copy()
        T_c_kf[:3, 3] *= scale_now / b["kf_scale"]
        T_old = T_c_kf @ T_kf_old                       # the shared frame in the old map (world -> camera)
        win = int(self.cfg["wide_baseline"]["window"])
        lo = m.local_points(local_window(m, k_old, win))
        lo = lo[m.alive[lo] & (m.segment[lo] == seg_old)]
        ln = m.local_points(local_window(m, k_new, win))
        ln = ln[m.alive[ln] & (m.segment[ln] == seg_new)]
        lr = depth_log_ratios(T_old, m.xyz[lo], T_new, m.xyz[ln], float(bc["radius_px"]) / f)
        med, spread, se = log_ratio_stats(lr)
        self.count("shared_frame", "tries")
        how = "shared frame"
        if len(lr) < int(bc["min_pairs"]) or not spread <= float(bc["max_spread"]) or \
                not se <= float(bc["max_scale_error"]):
            refusal = "few pairs" if len(lr) < int(bc["min_pairs"]) else \
                "log-ratio spread" if not spread <= float(bc["max_spread"]) else "scale error"
            # no image places in common: the camera's steady speed, else the seabed plane (on a
            # rough reef the plane of one half of a view tilts from the other's: 1 fps survey,
            # first 40 s, ATE 1.54 % of the path with the plane first, 0.16 % with the speed
            # first). The speed only then: pairs that disagree say one map is wrong.
            speed = self._speed_scale(b, k_new, T_new, scale_now) if refusal == "few pairs" else None
            plane = (speed, float("nan")) if speed is not None else \
                plane_scale(m.xyz[lo] @ T_old[:3, :3].T + T_old[:3, 3], m.xyz[ln] @ T_new[:3, :3].T + T_new[:3, 3],
                             bc["plane"]) if bool(bc["plane"]["enabled"]) else None
            if plane is None or (speed is None and not plane[1] <= float(bc["max_scale_error"])):
                self.count("shared_frame", refusal)
                if not retry:
                    self.stats["bridge_refused"] = self.stats.get("bridge_refused", 0) + 1
                    self.events.append({"event": "bridge_refused", "frame": kf0.frame, "segment": seg_new,
                                        "pairs": int(len(lr)), "log_scale_spread": spread, "scale_error": se})
                return False
            med, se = plane
            how = "shared frame, seabed plane" if speed is None else "shared frame, camera speed"
        s = float(np.exp(med))
        S = pose_inverse(T_old) @ np.diag([s, s, s, 1.0]) @ T_new    # X_old = S X_new
        n_new = sum(1 for x in m.keyframes.values() if x.segment == seg_new)
        n_old = sum(1 for x in m.keyframes.values() if x.segment == seg_old)
        info = {"frame": kf0.frame, "keyframe": k_new, "loop_keyframe": k_old, "inliers": int(len(lr)),
                "found": how + (" (retried)" if retry else ""), "log_scale_spread": spread,
                "scale_error": se}
        if n_new <= n_old:
            moved, into, gauge = seg_new, seg_old, k_new
            self.merge(seg_new, seg_old, S, np.zeros((0, 2), np.int64), info)
        else:       # the old map is the smaller one: it moves into the new map's frame
            moved, into = seg_old, seg_new
            gauge = self.segment_first_kf.get(seg_old, k_old)
            gauge = gauge if gauge in m.keyframes else k_old
            self.merge(seg_old, seg_new, np.linalg.inv(S), np.zeros((0, 2), np.int64), info)
        # no points join the two parts: the moved part keeps a gauge of its own in global BA
        self.gauge_kfs.setdefault(into, []).append(gauge)
        key = "bridged_late" if retry else "bridged"
        self.stats[key] = self.stats.get(key, 0) + 1
        self.events.append({"event": "segment_merged", "frame": kf0.frame, "keyframe": k_new,
                            "loop_keyframe": k_old, "inliers": int(len(lr)),
                            "at": how + (" (retried)" if retry else "")})
        return Joined(moved, into, s if moved == seg_new else 1.0 / s)

    def _speed_scale(self, b: dict[str, Any], k_new: int, T_new: np.ndarray, scale_now: float) -> float | None:
        """Log scale (old / new) of two maps sharing a frame from the camera's speed: the old map's
        last frame-to-frame motion (``bridge["speed"]``, map units per second when the bridge
        began) against the new map's first step (the shared frame to the next keyframe).

        The last resort when the maps share no image places and no seabed plane fits both: at
        low frame rates over rough ground (a 1 fps survey at ~1 m altitude, where three
        consecutive frames have no view in common) nothing in the images fixes the new map's
        scale, and a map of its own is one more trajectory a user cannot join. A survey camera
        moves at a steady speed over one frame gap; ``bridge.speed.max_change`` bounds how far
        the old map's last two speeds may differ (when both are known: a map of two frames has
        one) for it to be trusted. None when disabled, unknown or unsteady."""
        sc = self.cfg["relocalization"]["bridge"].get("speed", {})
        v = b.get("speed")
        if not sc or not bool(sc["enabled"]) or v is None or v[0] is None or not v[0] > 0:
            return None
        if v[1] is not None and v[1] > 0 and abs(np.log(v[0] / v[1])) > np.log1p(float(sc["max_change"])):
            return None
        m = self.map
        kf0 = m.keyframes[k_new]
        nxt = [x for x in m.keyframes.values() if x.segment == kf0.segment and x.timestamp > kf0.timestamp]
        if not nxt:
            return None
        k1 = min(nxt, key=lambda x: x.timestamp)
        dt = k1.timestamp - kf0.timestamp
        step = float(np.linalg.norm(camera_centre(k1.T_cw) - camera_centre(T_new)))
        if not dt > 0 or not step > 0:
            return None
        v_old = v[0] * scale_now / b["kf_scale"]
        return float(np.log(v_old / (step / dt)))

    # -- maps joined by a place seen again -----------------------------------------------
    def close_loop(self, kf: KeyFrame, c: int, loop: LoopCandidate, lc: dict[str, Any]) -> tuple[dict[int, int], int | None]:
        """Keyframe ``kf`` sees again the place of keyframe ``c`` (``loop``: the verified Sim(3) and
        matched point pairs). In one map: the loop is corrected (pose graph, ``correct_loop``) with
        the map's first keyframe fixed. In two: the newer map moves into the older one's world frame
        (when tracking went back to an older map and meets a newer one, the newer one moves by
        S⁻¹) and the matched points fuse. Returns the current side's points that became their
        loop-side twins (for the tracks), and the map tracking is in now when it changed."""
        m = self.map
        cand = m.keyframes[c]
        remap = dict(loop.pairs.tolist())      # current-side point -> its loop-side twin
        where = {"frame": kf.frame, "keyframe": kf.id, "loop_keyframe": c, "inliers": loop.n_inliers,
                 "found": "tracking"}
        if cand.segment != kf.segment and cand.segment < kf.segment:
            old = cand.segment
            self.merge(kf.segment, old, loop.S, loop.pairs, where)
            return remap, old
        if cand.segment != kf.segment:
            self.merge(cand.segment, kf.segment, np.linalg.inv(loop.S), loop.pairs[:, ::-1], where)
            return {}, None
        side = sorted(k for k, x in m.keyframes.items() if x.segment == kf.segment and k > c)
        correct_loop(m, loop, side, c, self.kf_scale, self.loop_edges,
                     {"pose_graph": lc["pose_graph"], "fixed": [self.segment_first_kf.get(kf.segment, -1)]})
        return remap, None

    def merge_one_pair(self, voc: Vocabulary, f: float, adjust: Callable[[int, list[int]], None]) -> bool:
        """Try every pair of maps (newer into older) by place recognition and Sim(3) verification;
        merge the first pair that holds and adjust the joined map (``adjust(segment, around)``: a
        global BA around the two keyframes). True if a merge happened.

        Each keyframe of the newer map proposes ``final_candidates`` of the older one by bag of
        words (offline there is time for more than tracking's ``candidates``) plus the ones nearest in
        time, and the Sim(3) is checked by ``final_sim3_check`` (reprojection). The older map's
        keyframes are ranked by their score standardised by their own typical score against the
        other maps' keyframes (``Vocabulary.query_standardised``): by the plain score, on a
        lawn-mower survey the neighbouring line's keyframes, seen turned by 180° and from another
        altitude, rank 10th–60th of the map's behind keyframes that score high against anything.
        A keyframe pair verified once is not verified again when a merge restarts the pass."""
        lc = self.cfg["loop_closing"]
        m = self.map
        if not voc.ready:
            return False
        segs = self.segments()
        n_cand = int(lc.get("final_candidates", lc["candidates"]))
        vcfg = {**lc, "sim3_check": lc.get("final_sim3_check", lc["sim3_check"])}
        standardised = bool(lc["final_standardised"])
        for i, old in enumerate(segs):
            old_kfs = set(self.keyframes_of(old))
            typical = voc.typical_scores(sorted(old_kfs), [k for k in m.keyframes if k not in old_kfs]) \
                if standardised else {}
            for new in segs[i + 1:]:
                self.count("final", "map pairs")
                for k in self.keyframes_of(new):
                    v = voc.vectors.get(k)
                    if not v:
                        continue
                    kf = m.keyframes[k]
                    if standardised:
                        cands = [c for c, _ in voc.query_standardised(v, n_cand, old_kfs, typical,
                                                                      float(lc["min_score"]))]
                    else:
                        cands = [c for c, score in voc.query(v, n_cand, only=old_kfs)
                                 if score >= float(lc["min_score"])]
                    cands += other_maps_near_in_time(m, kf, set(cands), float(lc["time_window_s"]),
                                                     int(lc["time_candidates"]), segment=old)
                    for c in cands:
                        if (k, c) in self.final_tried:    # refused before a merge re-started the pass
                            continue
                        self.final_tried.add((k, c))
                        self.count("final", "candidates")
                        loop = verify(m, kf, m.keyframes[c], f, vcfg, seed=int(self.cfg["seed"]) + k,
                                      why=self.checks["final"])
                        if loop is not None:
                            self.merge(new, old, loop.S, loop.pairs,
                                       {"frame": kf.frame, "keyframe": k, "loop_keyframe": c,
                                        "inliers": loop.n_inliers, "found": "finish"})
                            adjust(old, [k, c])
                            self.events.append({"event": "segment_merged", "frame": kf.frame, "keyframe": k,
                                                "loop_keyframe": c, "inliers": loop.n_inliers, "at": "finish"})
                            return True
                        if bool(lc["pnp_merge"]) and self._merge_by_pnp(new, old, kf, m.keyframes[c], f, adjust):
                            return True
        return False

    def _merge_by_pnp(self, new: int, old: int, kf: KeyFrame, cand: KeyFrame, f: float,
                      adjust: Callable[[int, list[int]], None]) -> bool:
        """Merge map ``new`` into ``old`` by keyframe ``kf`` located in ``old`` around ``cand`` by
        PnP (``loop_closing.locate_keyframe``), when the 3D–3D check refused the pair: at low frame
        rates the two keyframes share too few keypoints that both maps mapped (1 fps reef survey,
        seed 2: lanes seen again at 50-70 % overlap gave 15-57 3D–3D matches, nearly all wrong;
        located by PnP, 19 of its ~150 truly overlapping candidate pairs held with 48-145 inliers and
        none of its ~9,700 other candidates did). The located keyframe is then a frame both maps
        pose, as in a shared-frame merge: the rotation and translation from its two poses, the scale
        from the two maps' depths there; the keypoints that show a point of each map fuse the two.
        With fewer than ``global_ba.connect_min_shared`` such points the moved map keeps a gauge of
        its own in global BA (``gauges``) until a later merge or loop connects the parts."""
        from vbm.slam.loop_closing import locate_keyframe

        lc = self.cfg["loop_closing"]
        args = (f, lc, self.cfg["tracking"], self.cfg["relocalization"]["bridge"], int(self.cfg["wide_baseline"]["window"]))
        r = locate_keyframe(self.map, kf, cand, *args, why=self.checks["final"])
        S = pairs = None
        if r is not None:
            S, pairs = r.S, r.pairs
        else:
            # the other way round: the older map's keyframe in the newer map (PnP is not symmetric:
            # the keyframe with more of its keypoints in the overlap, or more mapped points, wins)
            r = locate_keyframe(self.map, cand, kf, *args, why=self.checks["final"])
            if r is None:
                return False
            S, pairs = np.linalg.inv(r.S), r.pairs[:, ::-1]
        first = self.segment_first_kf.get(new, kf.id)
        gauge = first if first in self.map.keyframes else kf.id
        self.merge(new, old, S, pairs,
                   {"frame": kf.frame, "keyframe": kf.id, "loop_keyframe": cand.id, "inliers": r.n_inliers,
                    "found": "finish, PnP" + (" (older map's keyframe)" if r.kf_current == cand.id else ""),
                    "fused_pairs": int(len(pairs)), "depth_pairs": r.scale_pairs,
                    "log_scale_spread": r.log_scale_spread, "scale_error": r.scale_error})
        self.gauge_kfs.setdefault(old, []).append(gauge)
        adjust(old, [kf.id, cand.id])
        self.events.append({"event": "segment_merged", "frame": kf.frame, "keyframe": kf.id,
                            "loop_keyframe": cand.id, "inliers": r.n_inliers, "at": "finish, PnP"})
        self.count("final", "merged by PnP")
        return True
