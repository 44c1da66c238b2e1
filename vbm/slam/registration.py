"""Register the leftover frames: every frame tracking left without a pose, located in the final map.

Tracking decides each frame once, in order: frames before the first map initialised, frames
that failed an essential-matrix test, a loss that relocalisation did not catch. COLMAP ends its
incremental mapping by trying every image not yet registered against the finished model; this
is that pass for a recorded run. For each unposed frame (after the last frame and the final
global BA, before the offline refinement so that the frames it registers are re-matched and
take part in the refinement's BA):

1. its ORB features (the denser wide-baseline set) are extracted once;
2. guided: a posed neighbour in time (the nearest posed frame before and after, or a frame this
   pass registered) predicts the pose — that neighbour's pose, and the constant-velocity
   extrapolation from it and the frame beyond it — and the local map of the neighbour's
   reference keyframe is searched around the predicted projections, then matched without a
   prior and re-searched by the found pose (``wide_baseline.track_wide``: ORB-SLAM's
   SearchByProjection, TrackReferenceKeyFrame, TrackLocalMap);
3. otherwise (or as well): the BoW-nearest keyframes of every map are matched by descriptor and
   PnP-RANSAC locates the frame (``relocalizer.relocalize``, ORB-SLAM's relocalisation);
4. the best pose is refined on all its inliers (exact flat-port residuals when the map is
   metric behind a flat port) and accepted only with ``min_inliers`` inliers, an RMS
   reprojection error ≤ ``max_rms_px`` and enough image coverage (``min_spread``).

Frames are tried nearest-to-a-posed-frame first and the pass repeats while it registers
frames, so a run of unposed frames is registered from its ends inwards (each one predicting
the next). A registered frame's record gets the pose relative to the keyframe that sees most
of its inliers, state ``relocalized`` (located against the map by descriptors: trajectory.csv's
states are fixed by DESIGN.md). A posed frame is never touched, except a frame of a small map:

The frames of the maps that hold at most ``small_maps.max_frames`` frames (the main map: the one
with the most) are registered into the main map the same way, one by one (``small_map_frames``):
a map of a few frames has too few points for its Sim(3) to be verified, yet the main map may
hold the frames just before and after it in time. The small map's own motion from a neighbour it
shares with the main map (a twin keyframe, a frame of it registered before) predicts the pose
too, and checks it: the rotation and the step's direction between them must be those of the
small map (``_agrees``). A frame that registers moves to the main map (state ``relocalized``);
one that fails keeps its pose in its own map. A small map with frames registered there then moves
whole by them (``_bridge_small_maps``: by their two poses, as a shared frame, its scale from the
span between two of them, the depths seen from one, or the camera's speed), and the passes run
again from its frames (``small_maps.bridge_rounds``, and once more after the last passes). A run of
small maps still left between two frames of the main map (a 1 fps turn: no frame of it registers)
is then placed by both ends (``vbm.slam.gap_closure``: the chain of its maps' motions and the
two-view steps between them, closed on the main map's frames before and after it).

With ``sift`` on (off by default: see configs/track.yaml), a frame that neither PnP nor ORB's two
views place is tried by SIFT from its neighbour keyframe, scaled by the SIFT tracks it shares with
that neighbour and the record beyond it (``sift_view``, ``vbm.slam.sift_pair``).
"""
from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Iterable

import cv2
import numpy as np

from vbm.geometry.lie import pose_inverse
from vbm.geometry.plane import plane_from_origin
from vbm.geometry.triangulation import camera_centre, checked_triangulation
from vbm.slam.map_scale import depth_log_ratios, log_ratio_stats
from vbm.slam.map import KeyFrame, Map
from vbm.slam.refinement import frame_poses
from vbm.slam.relocalizer import match_descriptors, relocalize
from vbm.slam.tracking import estimate_pose, project, refine_exact
from vbm.slam.two_view import essential_two_view
from vbm.slam.wide_baseline import local_window, track_wide


def record_poses(slam: Any) -> list[tuple[np.ndarray, int, int] | None]:
    """(world→camera pose, map segment, surviving reference keyframe) of every record, None without
    a pose (the poses and segments of ``refinement.frame_poses``)."""
    poses, seg = frame_poses(slam)
    out: list[tuple[np.ndarray, int, int] | None] = []
    for r, T, s in zip(slam.records, poses, seg.tolist()):
        if T is None:
            out.append(None)
            continue
        k = slam.atlas.surviving(r.ref_kf)
        out.append((T, int(s), -1 if k is None else int(k)))
    return out


def _spread(xn: np.ndarray, fe: Any) -> float:
    """Fraction of the image's area that the inliers' bounding box covers (a pose on a clump of
    points in one corner is poorly constrained)."""
    if len(xn) < 3:
        return 0.0
    px = fe.to_pixels(xn)
    span = np.percentile(px, 95, axis=0) - np.percentile(px, 5, axis=0)
    return float(max(0.0, span[0]) * max(0.0, span[1]) / (fe.w * fe.h))


def _ransac_plane(P: np.ndarray, cfg: dict[str, Any], iterations: int = 200
                  ) -> tuple[float, np.ndarray, float, int] | None:
    """The seabed plane through points P [N,3] in a camera's frame: (the camera's distance to it,
    unit normal, robust residual spread over that distance, inliers). RANSAC on three points
    (inliers within ``max_residual`` x the median depth), least squares on the inliers: a few
    badly triangulated points (depth far off) tilt a plain least-squares fit. None with fewer
    than ``min_points`` points or inliers."""
    P = P[np.all(np.isfinite(P), 1) & (P[:, 2] > 0)]
    n_min = int(cfg["min_points"])
    if len(P) < n_min:
        return None
    thr = 0.3 * float(cfg["max_residual"]) * float(np.median(P[:, 2]))
    rng = np.random.default_rng(0)
    best = np.zeros(len(P), bool)
    for _ in range(iterations):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs((P - a) @ n) < thr
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < max(n_min, 0.5 * len(P)):
        return None
    return plane_from_origin(P[best])


@dataclass
class Registered:
    """A frame located in a map: pose, map, reference keyframe, and the keypoint ↔ point matches."""

    T_cw: np.ndarray
    segment: int
    ref_kf: int
    n_inliers: int
    rms_px: float
    kp_idx: np.ndarray          # inlier keypoints of the frame
    pids: np.ndarray            # their map points
    how: str                    # guided, place_recognition or two_view
    new_points: tuple[np.ndarray, np.ndarray, int] | None = None   # (world xyz, keypoint idx, keyframe idx there)
    kf_kp: np.ndarray | None = None                                 # for two_view: the keyframe's keypoints matched
    scale_from: str = ""                                            # two_view: map (depths, seabed plane) or velocity


class _Registrar:
    """Locates one frame's ORB features in the final map (guided by neighbours, then by BoW)."""

    def __init__(self, slam: Any, cfg: dict[str, Any]):
        self.slam = slam
        self.m: Map = slam.map
        self.fe = slam.fe
        self.cfg = cfg
        self.track_cfg = {**slam.cfg["tracking"], "outlier_px": float(cfg["outlier_px"])}
        self.wide_cfg = {**slam.cfg["wide_baseline"], "search_radius_px": float(cfg["search_radius_px"]),
                         "min_inliers": int(cfg["min_inliers"]),
                         "ransac_iterations": int(cfg["ransac_iterations"])}
        self.reloc_cfg = {**slam.cfg["relocalization"], "candidates": int(cfg["bow_candidates"]),
                          "recent_keyframes": 1, "min_inliers": int(cfg["min_inliers"]),
                          "ransac_iterations": int(cfg["ransac_iterations"]),
                          "accept_inliers": int(cfg["accept_inliers"])}
        self.plane_cfg = slam.cfg["relocalization"]["bridge"]["plane"]
        self.window = int(cfg["window"])
        self.stats = {"guided": 0, "place_recognition": 0, "two_view": 0}
        if bool(cfg["sift"]["enabled"]):
            self.stats["sift_view"] = 0
        self.sift: dict[int, tuple[Any, np.ndarray]] = {}   # record -> (SIFT features, normalised), for sift_view
        self.sift_refused: dict[str, int] = defaultdict(int)
        # frames of small maps: record -> (pose in its own map, that map); and every record's pose
        # in the small maps that see its frame (record -> {map: pose}: a twin keyframe, or the
        # record's own pose before it was registered elsewhere)
        self.own: dict[int, tuple[np.ndarray, int]] = {}
        self.twin: dict[int, dict[int, np.ndarray]] = {}
        # the main map and the small maps' frames ({record: map}), for ``_left_to_gap_closure``
        self.main: int | None = None
        self.small: dict[int, int] = {}
        self.deferred: set[int] = set()       # records whose unchecked velocity-scaled pose was refused

    def _left_to_gap_closure(self, i: int, poses: list[tuple[np.ndarray, int, int] | None]) -> bool:
        """Whether record ``i`` lies in a run that gap closure will place by both ends: past unposed
        records and small maps' frames, the nearest records before and after it are the main map's
        (``_between_main_frames``), with gap closure on (and taking unposed frames, for one)."""
        gc = self.cfg["gap_closure"]
        if self.main is None or not bool(gc["enabled"]) or not bool(self.cfg["two_view"]["defer_unchecked_velocity"]):
            return False
        if i not in self.small and not bool(gc["unposed_frames"]):
            return False
        # a record this pass registered into a small map is of the run too
        labels = set(self.small.values())
        in_small = {**{k: p[1] for k, p in enumerate(poses) if p is not None and p[1] in labels}, **self.small}
        return _between_main_frames([i], poses, in_small, self.main)

    def _neighbours(self, i: int, poses: list[tuple[np.ndarray, int, int] | None],
                    target: int | None = None) -> list[int]:
        """The nearest posed record on each side of ``i`` within ``neighbour_frames`` (posed in map
        ``target`` when given)."""
        out = []
        n, reach = len(poses), int(self.cfg["neighbour_frames"])

        def usable(j: int) -> bool:
            return poses[j] is not None and (target is None or poses[j][1] == target)

        for step in (-1, 1):
            j = i + step
            while 0 <= j < n and abs(j - i) <= reach and not usable(j):
                j += step
            if 0 <= j < n and abs(j - i) <= reach and usable(j) and poses[j][2] in self.m.keyframes:
                out.append(j)
        return sorted(out, key=lambda j: (abs(j - i), j))

    def predictions(self, i: int, poses: list[tuple[np.ndarray, int, int] | None],
                    target: int | None = None) -> list[tuple[np.ndarray, int, int]]:
        """(predicted pose, segment, reference keyframe) from the nearest posed records on each side:
        the neighbour's pose, and the constant-velocity extrapolation from it and the record beyond.
        For a frame of a small map (``target``: the map it is registered into), also its motion from
        the neighbour in its own map (the neighbour's pose there: a twin keyframe of the same frame,
        or a frame of that map registered before), the translation at the target map's speed: at a
        turn the rotation between the frames is what constant velocity gets wrong."""
        from vbm.geometry.lie import se3_exp, se3_log
        out = []
        recs = self.slam.records
        own = self.own.get(i)
        for j in self._neighbours(i, poses, target):
            T_j, seg, k = poses[j]
            out.append((T_j, seg, k))
            b = j + (1 if j > i else -1)
            speed = None
            if 0 <= b < len(poses) and poses[b] is not None and poses[b][1] == seg:
                V = T_j @ pose_inverse(poses[b][0])          # motion b -> j, one record
                out.append((se3_exp(abs(j - i) * se3_log(V)) @ T_j, seg, k))
                dt = abs(recs[j].timestamp - recs[b].timestamp)
                speed = float(np.linalg.norm(V[:3, 3])) / dt if dt > 0 else None
            if own is not None and own[1] in self.twin.get(j, {}):
                T_rel = own[0] @ pose_inverse(self.twin[j][own[1]])     # j -> i in the small map
                step = float(np.linalg.norm(T_rel[:3, 3]))
                if speed is not None and step > 0:
                    T_rel[:3, 3] *= speed * abs(recs[i].timestamp - recs[j].timestamp) / step
                else:
                    T_rel[:3, 3] = 0.0
                out.append((T_rel @ T_j, seg, k))
        return out

    def register(self, i: int, kp_px: np.ndarray, kp_desc: np.ndarray,
                 poses: list[tuple[np.ndarray, int, int] | None], seed: int,
                 target: int | None = None) -> Registered | None:
        """Record ``i`` located by PnP on the map's points (guided, then place recognition), or
        failing that by two-view geometry with its neighbour keyframe; None if nothing passes.
        With ``target`` only in that map (a frame of a small map, see ``small_map_frames``), and the
        pose must agree with the frame's own map (``_agrees``)."""
        m, fe = self.m, self.fe
        # a small map's frame may pass with fewer inliers when its own map confirms the pose (``_agrees``)
        min_inl = int(self.cfg["min_inliers"] if target is None else self.cfg["small_maps"]["min_inliers"])
        if len(kp_px) < min_inl:
            return None
        wide_cfg = {**self.wide_cfg, "min_inliers": min_inl}
        reloc_cfg = {**self.reloc_cfg, "min_inliers": min_inl}
        xn_all = fe.normalize(kp_px)
        best: tuple[np.ndarray, np.ndarray, np.ndarray, str] | None = None      # (T, kp idx, pids, how)
        for T_pred, seg, k in self.predictions(i, poses, target):
            lp = m.local_points(local_window(m, k, self.window))
            lp = lp[m.segment[lp] == seg]
            r = track_wide(m, fe, kp_px, kp_desc, lp, T_pred, wide_cfg, self.track_cfg, seed)
            if r is not None and r.est.ok and (best is None or len(r.pids) > len(best[2])):
                best = (r.est.T_cw, r.kp_idx, r.pids, "guided")
        if best is None or len(best[2]) < int(self.cfg["accept_inliers"]):
            cv2.setRNGSeed(seed)
            r = relocalize(m, self.slam.voc, fe, kp_px, kp_desc, reloc_cfg, self.track_cfg,
                           segments=None if target is None else {target})
            if r is not None and (best is None or r.n_inliers > len(best[2])):
                best = (r.T_cw, r.kp_idx, r.pids, "place_recognition")
        out = self._checked(best, xn_all, min_inl) if best is not None else None
        if out is None and bool(self.cfg["two_view"]["enabled"]):
            out = self.two_view(i, kp_px, kp_desc, poses, seed, target)
        out = self._in_target(i, out, poses, target)
        if out is None and self.sift:     # (also when ORB's pose was refused by the small map's own)
            out = self._in_target(i, self.sift_view(i, kp_px, kp_desc, poses, target), poses, target)
        if out is not None:
            self.stats[out.how] = self.stats.get(out.how, 0) + 1
        return out

    def _in_target(self, i: int, out: Registered | None, poses: list[tuple[np.ndarray, int, int] | None],
                   target: int | None) -> Registered | None:
        """``out`` if it may stand: with ``target``, in that map and agreeing with the frame's own map."""
        if out is not None and target is not None:
            agree, n_checked = self._agrees(i, out, poses)
            if out.segment != target or not agree or \
                    (out.n_inliers < int(self.cfg["min_inliers"]) and n_checked == 0):
                return None
        return out

    def _agrees(self, i: int, res: Registered, poses: list[tuple[np.ndarray, int, int] | None]) -> tuple[bool, int]:
        """Whether a small map's frame registered elsewhere moved from its neighbours there as it
        moved in its own map, and how many neighbours were checked: for each posed neighbour it
        shares with its own map (a twin keyframe, a frame of its map registered before) the rotation
        between the two within ``small_maps.max_rotation_deg`` and the direction of the step within
        ``max_direction_deg`` of those in its own map (a small map's relative poses are accurate up
        to its scale; a wrong pose on a few matches is not held to them). Without such a neighbour
        only the PnP checks decide, with the leftover frames' ``min_inliers``."""
        own = self.own.get(i)
        if own is None:
            return True, 0
        sc = self.cfg["small_maps"]
        lim_r, lim_t = np.deg2rad(float(sc["max_rotation_deg"])), np.deg2rad(float(sc["max_direction_deg"]))
        reach = int(self.cfg["neighbour_frames"])
        depth = float(np.median((self.m.xyz[res.pids] @ res.T_cw[:3, :3].T + res.T_cw[:3, 3])[:, 2])) \
            if len(res.pids) else np.inf        # (a two-view pose on new points only: the rotation alone)

        def angle(c: float) -> float:
            return float(np.arccos(np.clip(c, -1.0, 1.0)))

        n = 0
        for j in range(max(0, i - reach), min(len(poses), i + reach + 1)):
            if j == i or poses[j] is None or poses[j][1] != res.segment or own[1] not in self.twin.get(j, {}):
                continue
            A = res.T_cw @ pose_inverse(poses[j][0])                 # j -> i where it is registered
            B = own[0] @ pose_inverse(self.twin[j][own[1]])          # j -> i in its own map
            if angle((np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0) > lim_r:
                return False, n + 1
            ta, tb = A[:3, 3], B[:3, 3]
            # the step's direction only where the step is long against the scene depth (a step of a
            # video frame is mostly the poses' noise)
            if np.linalg.norm(ta) >= float(sc["min_step"]) * depth and np.linalg.norm(tb) > 0 and \
                    angle(float(ta @ tb) / (np.linalg.norm(ta) * np.linalg.norm(tb))) > lim_t:
                return False, n + 1
            n += 1
        return True, n

    def _checked(self, best: tuple[np.ndarray, np.ndarray, np.ndarray, str], xn_all: np.ndarray,
                 min_inl: int) -> Registered | None:
        """The PnP pose refined on its inliers and accepted by inlier count, RMS and image coverage."""
        m, fe = self.m, self.fe
        T, kp_idx, pids, how = best
        segs = m.segment[pids]            # one map: a pose holds in one world frame only
        seg = int(np.bincount(segs).argmax())
        kp_idx, pids = kp_idx[segs == seg], pids[segs == seg]
        est = estimate_pose(m.xyz[pids], xn_all[kp_idx], T, fe.f, {**self.track_cfg, "min_inliers": min_inl})
        est = refine_exact(est, m.xyz[pids], xn_all[kp_idx], self.track_cfg, fe.refraction)
        if not est.ok or est.n_inliers < min_inl:
            return None
        kp_idx, pids = kp_idx[est.inliers], pids[est.inliers]
        X, xo = m.xyz[pids], xn_all[kp_idx]
        if fe.refraction is not None:
            xo = fe.refraction.correct_keyframe(est.T_cw, X, xo)
        xp, _ = project(est.T_cw, X)
        rms = float(np.sqrt(np.mean(np.sum((xp - xo) ** 2, 1)))) * float(fe.f)
        if rms > float(self.cfg["max_rms_px"]) or _spread(xn_all[kp_idx], fe) < float(self.cfg["min_spread"]):
            return None
        votes: dict[int, int] = {}        # the reference: the keyframe of that map seeing most inliers
        for p in pids.tolist():
            for k in m.point_kfs[p]:
                if k in m.keyframes and m.keyframes[k].segment == seg:
                    votes[k] = votes.get(k, 0) + 1
        if not votes:
            return None
        k_ref = max(votes.items(), key=lambda kv: (kv[1], -kv[0]))[0]
        return Registered(est.T_cw, seg, k_ref, est.n_inliers, rms, kp_idx, pids, how)

    def two_view(self, i: int, kp_px: np.ndarray, kp_desc: np.ndarray,
                 poses: list[tuple[np.ndarray, int, int] | None], seed: int,
                 target: int | None = None) -> Registered | None:
        """Locate record ``i`` from its neighbour's keyframe by the essential matrix, scaled by the map.

        At a low frame rate a leftover frame may overlap its neighbour widely but the map's points
        (triangulated from the neighbour and the frame beyond it) only in a thin band: PnP has
        too few points. The two views' ORB matches give the relative pose up to scale (5-point
        RANSAC, Nistér); the scale is the median ratio of the map's depths to the two-view depths
        of the matched keypoints that are map points, or with too few of those the ratio of the
        camera's distances to the seabed plane each set of points lies on (``Atlas``'s plane
        scale, the same checks). The matches not yet in the map become new points (the next
        leftover frame may register on them).
        """
        m, fe = self.m, self.fe
        tv = self.cfg["two_view"]
        f = float(fe.f)
        xn_all = fe.normalize(kp_px)
        for j in self._neighbours(i, poses, target):
            k = poses[j][2]
            kf = m.keyframes.get(k)
            if kf is None or kf.frame != self.slam.records[j].index or not len(kf.desc):
                continue                  # the neighbour must be a keyframe (its features are kept)
            qi, ti = match_descriptors(kp_desc, kf.desc, float(tv["match_ratio"]), int(self.wide_cfg["max_hamming"]))
            if len(qi) < int(tv["min_inliers"]):
                continue
            x1, x2 = kf.kp_xn[ti].astype(float), xn_all[qi]
            fit = essential_two_view(x1, x2, tv, f, seed)
            if fit is None:
                continue
            T_rel, good, X1, ok = fit         # keyframe camera -> frame camera, unit baseline
            qi, ti, x2 = qi[good], ti[good], x2[good]
            scale, how_scale = self._scale(kf, ti[ok], X1[ok]), "map"
            if scale is None and bool(tv["velocity_scale"]):
                scale, how_scale = self._velocity_baseline(i, j, poses), "velocity"
            if scale is None:
                continue
            out = self._two_view_result(kf, k, T_rel, scale, qi, ti, x2, X1, ok, how_scale, "two_view")
            if out is not None and how_scale == "velocity" and len(out.pids) < int(tv["min_known"]) and \
                    self._left_to_gap_closure(i, poses):
                self.deferred.add(i)     # a guessed baseline no map point checks: both ends will place it
                continue
            if out is not None:
                return out
        return None

    def sift_view(self, i: int, kp_px: np.ndarray, kp_desc: np.ndarray,
                  poses: list[tuple[np.ndarray, int, int] | None], target: int | None = None) -> Registered | None:
        """Record ``i`` located from its neighbour keyframe j by SIFT, scaled by three views.

        Where ORB's two views fail (a turn at 1 fps: the pair shares a strip of seabed, ORB's
        ratio test over the image keeps few right matches), SIFT gives the motion j -> i up to
        scale (``sift_pair.initialize_by_sift``: its points are ORB keypoints matched along the
        epipolar lines) and the SIFT tracks over the record beyond j, j and i give its scale
        in the map (``sift_pair.three_view_scale``: j and the record beyond it posed there). The
        pose is then that of a two-view registration (``_two_view_result``)."""
        from vbm.slam.sift_pair import initialize_by_sift, three_view_scale
        m, fe, tv = self.m, self.fe, self.cfg["two_view"]
        sc = self.cfg["sift"]
        if i not in self.sift:
            return None
        icfg = {**self.slam.cfg["initializer"], "min_triangulated": int(tv["min_inliers"])}
        f = float(fe.f)
        xn_all = fe.normalize(kp_px)
        for j in self._neighbours(i, poses, target):
            b = j + (1 if j > i else -1)
            k = poses[j][2]
            kf = m.keyframes.get(k)
            refused = self.sift_refused
            if kf is None or kf.frame != self.slam.records[j].index or not len(kf.desc):
                refused["neighbour not a keyframe"] += 1
                continue
            if not (0 <= b < len(poses)) or poses[b] is None or poses[b][1] != poses[j][1] or \
                    j not in self.sift or b not in self.sift:
                refused["record beyond the neighbour not posed"] += 1
                continue
            (sj, xj), (si, xi), (sb, xb) = self.sift[j], self.sift[i], self.sift[b]
            res, ti, qi = initialize_by_sift(sj, si, xj, xi, kf.kp_xn.astype(float), kf.desc, xn_all, kp_desc, f,
                                             icfg, sc)
            if not res.ok or res.median_parallax_deg < float(tv["min_median_parallax_deg"]):
                refused[(res.reason.split(":")[0] if not res.ok else "parallax") + f" (gap {abs(j - i)})"] += 1
                continue
            T_rel = res.T_cw                     # j's camera -> i's, view j's median SIFT depth 1
            hint = three_view_scale(sb, sj, si, xb, xj, xi, poses[b][0] @ pose_inverse(poses[j][0]), T_rel, f, sc)
            if hint is None or not hint[1] <= float(tv["max_scale_error"]):
                refused["three-view scale"] += 1
                continue
            ok = res.good
            out = self._two_view_result(kf, k, T_rel, float(np.exp(hint[0])), qi, ti, xn_all[qi], res.X, ok,
                                        "three views", "sift_view")
            if out is not None:
                return out
            refused["map points disagree"] += 1
        return None

    def _two_view_result(self, kf: KeyFrame, k: int, T_rel: np.ndarray, scale: float, qi: np.ndarray,
                         ti: np.ndarray, x2: np.ndarray, X1: np.ndarray, ok: np.ndarray, how_scale: str,
                         how: str) -> Registered | None:
        """The frame's pose from keyframe ``kf`` by the relative pose ``T_rel`` (two-view units) times
        ``scale``: the keyframe's matched map points (``ti`` its keypoints, ``qi`` the frame's, ``ok``
        the matches that triangulated, ``X1`` in the keyframe's camera) back the pose, the others become
        new points; None when the map's own points disagree with it."""
        m, tv, f = self.m, self.cfg["two_view"], float(self.fe.f)
        T_rel = T_rel.copy()
        T_rel[:3, 3] *= scale
        T_cw = T_rel @ kf.T_cw
        # the keyframe's matched map points back the pose (observations of the frame); the
        # others are new points, in world coordinates
        pid = kf.kp_pid[ti]
        known = ok & (pid >= 0) & m.alive[np.maximum(pid, 0)] & (m.segment[np.maximum(pid, 0)] == kf.segment)
        fresh = ok & (pid < 0)
        Xw = (pose_inverse(kf.T_cw) @ np.c_[scale * X1[fresh], np.ones(int(fresh.sum()))].T).T[:, :3]
        xp, _ = project(T_cw, m.xyz[pid[known]]) if known.any() else (np.zeros((0, 2)), None)
        rms = float(np.sqrt(np.mean(np.sum((xp - x2[known]) ** 2, 1)))) * f if known.any() else 0.0
        if int(known.sum()) >= int(tv["min_known"]) and \
                np.median(np.linalg.norm(xp - x2[known], axis=1)) * f > float(tv["max_known_px"]):
            return None               # the map's own points disagree with the scaled two-view pose
        return Registered(T_cw, kf.segment, k, int(ok.sum()), rms, qi[known], pid[known], how,
                          (Xw, qi[fresh], ti[fresh]), ti[known], how_scale)

    def _velocity_baseline(self, i: int, j: int, poses: list[tuple[np.ndarray, int, int] | None]) -> float | None:
        """The distance from neighbour ``j`` to frame ``i`` (map units) if the camera keeps the speed
        it had between ``j`` and the posed record beyond it (same map): ORB-SLAM's constant-velocity
        model, the last resort for the scale when the map's points give none (a seabed with relief
        seen in a band the map does not cover)."""
        b = j + (1 if j > i else -1)
        if not (0 <= b < len(poses)) or poses[b] is None or poses[b][1] != poses[j][1]:
            return None
        recs = self.slam.records
        dt_jb = abs(recs[j].timestamp - recs[b].timestamp)
        if not dt_jb > 0:
            return None
        from vbm.geometry.triangulation import camera_centre
        d = float(np.linalg.norm(camera_centre(poses[j][0]) - camera_centre(poses[b][0])))
        return d * abs(recs[i].timestamp - recs[j].timestamp) / dt_jb

    def _scale(self, kf: KeyFrame, kf_kp: np.ndarray, X1: np.ndarray) -> float | None:
        """Map units per two-view unit: depth ratios at the keyframe's map points, else the plane."""
        m = self.m
        tv = self.cfg["two_view"]
        pid = kf.kp_pid[kf_kp]
        has = (pid >= 0) & m.alive[np.maximum(pid, 0)] & (m.segment[np.maximum(pid, 0)] == kf.segment)
        if int(has.sum()) >= int(tv["min_depth_pairs"]):
            z_map = (kf.T_cw[:3, :3] @ m.xyz[pid[has]].T).T[:, 2] + kf.T_cw[2, 3]
            lr = np.log(np.maximum(z_map, 1e-9) / np.maximum(X1[has, 2], 1e-9))
            med = float(np.median(lr))
            spread = 1.4826 * float(np.median(np.abs(lr - med)))
            if spread / np.sqrt(len(lr)) <= float(tv["max_scale_error"]):
                return float(np.exp(med))
        pts = kf.pids[m.alive[kf.pids]] if len(kf.pids) else np.zeros(0, np.int64)
        if not len(pts):
            return None
        P_old = (kf.T_cw[:3, :3] @ m.xyz[pts].T).T + kf.T_cw[:3, 3]
        po, pn = _ransac_plane(P_old, self.plane_cfg), _ransac_plane(X1, self.plane_cfg)
        if po is None or pn is None:
            return None
        (do, no, ro, ko), (dn, nn, rn, kn) = po, pn
        if max(ro, rn) > float(self.plane_cfg["max_residual"]) or \
                abs(float(no @ nn)) < np.cos(np.deg2rad(float(self.plane_cfg["max_angle_deg"]))):
            return None
        if np.hypot(ro / np.sqrt(ko), rn / np.sqrt(kn)) > float(tv["max_scale_error"]):
            return None
        return do / dn


def _new_point_matches(fe: Any, T_cw: np.ndarray, kp_xn: np.ndarray, free: np.ndarray, kp_desc: np.ndarray,
                       other: KeyFrame, cfg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints of the frame, keypoints of ``other``, world points) for new map points: ORB
    matches (ratio test) among keypoints that are no map point yet (``free``), kept when they
    triangulate in front of both views, reproject within ``max_reproj_px`` and have
    ``min_parallax_deg`` (ORB-SLAM's new-point checks)."""
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))
    fa = np.flatnonzero(free)
    fb = np.flatnonzero(other.kp_pid < 0)
    if len(fa) < 8 or len(fb) < 8:
        return none
    qa, tb = match_descriptors(kp_desc[fa], other.desc[fb], float(cfg["match_ratio"]), int(cfg["max_hamming"]))
    if not len(qa):
        return none
    a, b = fa[qa], fb[tb]
    X, good, _ = checked_triangulation(T_cw, other.T_cw, kp_xn[a].astype(float), other.kp_xn[b].astype(float),
                                       float(cfg["max_reproj_px"]) / float(fe.f), np.deg2rad(float(cfg["min_parallax_deg"])))
    return a[good], b[good], X[good]


def _add_keyframe(slam: Any, rec: Any, res: Registered, kp_px: np.ndarray, kp_desc: np.ndarray,
                  colors: np.ndarray, cfg: dict[str, Any]) -> tuple[KeyFrame | None, int]:
    """The registered frame joins its map as a keyframe when it brings new points (COLMAP: every
    registered image extends the model): its inliers become observations and the new points are
    those the two-view pose triangulated, or the matches with its most covisible keyframe. A frame
    that adds fewer than ``keyframe_min_new_points`` (a hovering camera: no parallax) stays a
    frame. Returns (keyframe or None, new points)."""
    m, fe = slam.map, slam.fe
    kp_xn = fe.normalize(kp_px).astype(np.float32)
    free = np.ones(len(kp_px), bool)
    free[res.kp_idx] = False
    if res.new_points is not None:
        Xw, qi, ti = res.new_points
        other = m.keyframes[res.ref_kf]
        keep = (other.kp_pid[ti] < 0) & free[qi]
        qi, ti, Xw = qi[keep], ti[keep], Xw[keep]
    else:
        cov = [k for k in _covisible_of(m, res.pids) if m.keyframes[k].segment == res.segment and len(m.keyframes[k].desc)]
        if not cov:
            return None, 0
        other = m.keyframes[cov[0]]
        tc = {**slam.cfg["mapping"], **cfg, "max_hamming": int(slam.cfg["wide_baseline"]["max_hamming"]),
              "max_reproj_px": float(slam.cfg["mapping"]["max_reproj_px"]),
              "min_parallax_deg": float(slam.cfg["mapping"]["min_parallax_deg"])}
        qi, ti, Xw = _new_point_matches(fe, res.T_cw, kp_xn, free, kp_desc, other, tc)
    if len(qi) < int(cfg["keyframe_min_new_points"]):
        return None, 0
    kf = m.new_keyframe(rec.index, rec.timestamp, res.T_cw, res.segment)
    kf.kp_xn, kf.desc = kp_xn, kp_desc
    kf.kp_pid = np.full(len(kp_px), -1, np.int64)
    m.add_observations(kf, res.pids, kp_xn[res.kp_idx].astype(float))
    kf.kp_pid[res.kp_idx] = res.pids
    ids = m.add_points(Xw, kp_desc[qi], colors[qi], res.segment)
    m.add_observations(kf, ids, kp_xn[qi].astype(float))
    m.add_observations(other, ids, other.kp_xn[ti].astype(float))
    kf.kp_pid[qi], other.kp_pid[ti] = ids, ids
    if slam.voc.ready:
        slam.voc.add(kf.id, kp_desc)
    return kf, len(ids)


def _covisible_of(m: Map, pids: np.ndarray) -> list[int]:
    """Keyframes seeing the points ``pids``, most of them first (ties by id)."""
    votes: dict[int, int] = {}
    for p in pids.tolist():
        for k in m.point_kfs[p]:
            if k in m.keyframes:
                votes[k] = votes.get(k, 0) + 1
    return [k for k, _ in sorted(votes.items(), key=lambda kv: (-kv[1], kv[0]))]


def small_map_frames(slam: Any, poses: list[tuple[np.ndarray, int, int] | None],
                     cfg: dict[str, Any]) -> tuple[int | None, dict[int, int]]:
    """(the main map, {record: its map} for every frame of a small map): the maps other than the
    one with the most posed frames that hold at most ``max_frames`` posed frames.

    A map of a few frames (a lawn-mower survey's turn at 1 fps: the camera turns between two
    frames faster than tracking can follow, a new map of 3-6 frames begins and is lost again) has
    too few points for a Sim(3) to be verified against the main map (5-14 descriptor matches),
    yet the main map holds the frames just before and after it in time. Each of its frames is
    then registered into the main map like a leftover frame (guided by the main map's neighbouring
    poses in time, and by the small map's own rotation from a neighbour it shares), every pose
    checked on its own; a frame that fails keeps its pose in its own map."""
    if not bool(cfg["enabled"]):
        return None, {}
    seg = np.array([-1 if p is None else p[1] for p in poses], np.int64)
    labels, counts = np.unique(seg[seg >= 0], return_counts=True)
    if len(labels) < 2:
        return None, {}
    target = int(labels[np.argmax(counts)])
    small_labels = {int(s) for s, n in zip(labels.tolist(), counts.tolist())
                    if s != target and n <= int(cfg["max_frames"])}
    return target, {i: int(s) for i, s in enumerate(seg.tolist()) if s in small_labels}


def _enclosed(poses: list[tuple[np.ndarray, int, int] | None], target: int | None, cfg: dict[str, Any]) -> set[int]:
    """The maps that gap closure may place besides the small ones: those of at most
    ``gap_closure.enclosed_max_frames`` frames inside one gap of the main map
    (``vbm.slam.gap_closure.enclosed_maps``); empty when that is 0."""
    gc = cfg["gap_closure"]
    if not bool(gc["enabled"]):
        return set()
    from vbm.slam.gap_closure import enclosed_maps
    return enclosed_maps(poses, target, int(gc["enclosed_max_frames"]))


def _sim3_pose(T_cw: np.ndarray, S: np.ndarray) -> np.ndarray:
    """A camera pose (world -> camera) moved with its world by the similarity S (X' = s R X + t):
    R' = R_cw Rᵀ, t' = s t_cw − R' t (``loop_closing.apply_sim3_to_keyframe``)."""
    s = float(np.cbrt(np.linalg.det(S[:3, :3])))
    out = np.eye(4)
    out[:3, :3] = T_cw[:3, :3] @ (S[:3, :3] / s).T
    out[:3, 3] = s * T_cw[:3, 3] - out[:3, :3] @ S[:3, 3]
    return out


def _speed(recs: Any, steps: list[tuple[int, np.ndarray]]) -> float | None:
    """The camera's speed (map units per second) over consecutive records of one map
    (``steps``: (record, pose) in time order): the median of its steps, a survey's steady speed
    (one step of a loosely tracked frame is off by tens of per cent)."""
    v = []
    for (i, T_i), (j, T_j) in zip(steps[:-1], steps[1:]):
        dt = abs(recs[j].timestamp - recs[i].timestamp)
        if j - i <= 2 and dt > 0:
            v.append(float(np.linalg.norm(camera_centre(T_j) - camera_centre(T_i))) / dt)
    return float(np.median(v)) if v and np.median(v) > 0 else None


def _two_anchor_sim3(anchors: list[tuple[int, np.ndarray, np.ndarray]], max_rot_deg: float,
                     max_offset: float) -> tuple[np.ndarray, float] | None | bool:
    """(S, scale) placing a small map by two or more of its frames registered in the main map
    (``anchors``: (record, pose there, pose in the small map)): the scale from the distance between
    the two farthest apart in both maps (the map's whole span, not one step's speed), the rotation
    the mean of theirs, the translation through their centroid (X_main = S X_small). None with
    fewer than two apart; False when an anchor sits more than ``max_rot_deg`` or ``max_offset`` x
    that span from where S puts it (its registrations disagree: no join)."""
    if len(anchors) < 2:
        return None
    Ct = np.array([camera_centre(T_t) for _, T_t, _ in anchors])
    Co = np.array([camera_centre(T_o) for _, _, T_o in anchors])
    d_o = np.linalg.norm(Co[:, None] - Co[None], axis=2)
    a, b = np.unravel_index(np.argmax(d_o), d_o.shape)
    span = float(np.linalg.norm(Ct[a] - Ct[b]))
    if not d_o[a, b] > 0 or not span > 0:
        return None
    s = span / float(d_o[a, b])
    M = sum(T_t[:3, :3].T @ T_o[:3, :3] for _, T_t, T_o in anchors)        # R: small-map world -> main
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    t = np.mean(Ct - s * Co @ R.T, axis=0)
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = s * R, t
    for (_, T_t, T_o), c_t in zip(anchors, Ct):
        T = _sim3_pose(T_o, S)
        dR = T[:3, :3] @ T_t[:3, :3].T
        if np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))) > max_rot_deg or \
                np.linalg.norm(camera_centre(T) - c_t) > max_offset * span:
            return False
    return S, s


def _between_main_frames(members: list[int], poses: list[tuple[np.ndarray, int, int] | None],
                         small: dict[int, int], target: int) -> bool:
    """Whether the nearest records before and after a small map's frames (``members``, in time
    order), past unposed records and other small maps' frames, are both posed in the main map: the
    run it lies in is closed at both ends, as ``gap_closure`` needs."""
    def end(k: int, step: int) -> bool:
        while 0 <= k < len(poses) and (poses[k] is None or (k in small and poses[k][1] != target)):
            k += step
        return 0 <= k < len(poses) and poses[k][1] == target
    return end(members[0] - 1, -1) and end(members[-1] + 1, 1)


def _bridge_small_maps(slam: Any, reg: _Registrar, small: dict[int, int], target: int | None,
                       feats: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
                       cfg: dict[str, Any], refused: dict[int, str] | None = None) -> list[dict[str, Any]]:
    """Move a whole small map into the main map by a frame of it the registration placed there.

    A frame registered from a small map into the main map (``register``: its PnP or two-view pose
    checked against the map and against its own map's motion) is a camera both maps pose, as a
    shared frame (``Atlas.try_bridge``): its two poses give the Sim(3)'s rotation and translation,
    the depth ratio of both maps' points seen from it the scale, else the camera's speed there
    in each map (a 1 fps survey's side piece on seabed the main map never mapped: its other frames
    see too few of the main map's points to be registered one by one, and its scale from one
    joint does not carry on into the main map, which holds the frames after it). With two or more
    such frames the Sim(3) is fitted to all of them, the scale from the span between the two farthest
    apart (``_two_anchor_sim3``; frames that disagree refuse the join). A map with one such frame
    whose run has main-map frames on both sides (``_between_main_frames``) is left to
    ``gap_closure``, which places it by both ends and checks that they meet (``defer_two_ended``:
    one frame's pose cannot be checked: the 1 fps survey seed 1's map 17 followed a frame registered
    1.5 m off, 12 deg turned, and its other frames landed 0.9 m off). Each remaining
    frame of the map is then searched in the main map around the pose the Sim(3) gives it; one
    that is located elsewhere (``bridge_max_rotation_deg``, ``bridge_max_offset`` x its scene
    depth) refuses the join. Returns what each join used (run.json); ``refused`` gets, per small map
    not joined, why (the last reason)."""
    refused = {} if refused is None else refused
    if target is None:
        return []
    m, fe, sc = slam.map, slam.fe, cfg["small_maps"]
    bc = slam.cfg["relocalization"]["bridge"]
    recs = slam.records
    poses = record_poses(slam)
    out: list[dict[str, Any]] = []
    tgt_pts = np.flatnonzero(m.alive[: m.n_points] & (m.segment[: m.n_points] == target))
    min_inl = int(sc["min_inliers"])
    win = int(slam.cfg["wide_baseline"]["window"])
    defer = bool(sc["defer_two_ended"]) and bool(cfg["gap_closure"]["enabled"])
    for L in sorted({s for i, s in small.items() if poses[i] is not None and poses[i][1] == s}):
        members = sorted(i for i, s in small.items() if s == L)
        rest = [i for i in members if poses[i] is not None and poses[i][1] == L]
        kfs_L = sorted(k for k, x in m.keyframes.items() if x.segment == L)
        if not rest or not kfs_L:
            refused[int(L)] = "no frames left"
            continue
        # anchors: (record, pose in the main map, pose in L)
        anchors = [(i, poses[i][0], reg.own[i][0]) for i in members
                   if poses[i] is not None and poses[i][1] == target and i in reg.own]
        anchors += [(j, poses[j][0], tw[L]) for j, tw in reg.twin.items()
                    if L in tw and j not in small and poses[j] is not None and poses[j][1] == target]
        anchors.sort(key=lambda a: (-float(recs[a[0]].inliers or 0), a[0]))
        own_poses = [(i, reg.own[i][0]) for i in members if i in reg.own]
        pts_L = np.flatnonzero(m.alive[: m.n_points] & (m.segment[: m.n_points] == L))
        two = _two_anchor_sim3(anchors, float(sc["bridge_max_rotation_deg"]), float(sc["bridge_max_offset"]))
        if two is False:
            refused[int(L)] = "its frames registered there disagree"
            continue                  # its frames registered there disagree on where the map lies
        if not anchors:
            refused[int(L)] = "no frame of it registered in the main map"
            continue
        if two is None and defer and _between_main_frames(members, poses, small, target):
            refused[int(L)] = "one frame registered, main map on both sides: left to gap closure"
            continue
        for a, T_t, T_o in anchors[:1] if two is not None else anchors:
            k_a = poses[a][2]
            lo = m.local_points(local_window(m, k_a, win)) if k_a in m.keyframes else tgt_pts
            lo = lo[m.alive[lo] & (m.segment[lo] == target)]
            lr = depth_log_ratios(T_t, m.xyz[lo], T_o, m.xyz[pts_L], float(bc["radius_px"]) / float(fe.f))
            med, spread, se = log_ratio_stats(lr)
            if two is not None:
                S, s, how = two[0], two[1], f"{len(anchors)} frames registered"
            elif len(lr) >= int(bc["min_pairs"]) and spread <= float(bc["max_spread"]) and \
                    se <= float(bc["max_scale_error"]):
                s, how = float(np.exp(med)), "depths"
            else:
                reach = int(cfg["neighbour_frames"])
                tgt_near = [(j, poses[j][0]) for j in range(max(0, a - reach), min(len(poses), a + reach + 1))
                            if poses[j] is not None and poses[j][1] == target and small.get(j) != L]
                own_steps = sorted({**dict(own_poses), **{j: tw[L] for j, tw in reg.twin.items() if L in tw}}.items())
                v_t, v_o = _speed(recs, tgt_near), _speed(recs, own_steps)
                if v_t is None or v_o is None:
                    refused[int(L)] = "no scale (depths, camera speed)"
                    continue
                s, how = v_t / v_o, "camera speed"
            if two is None:
                S = pose_inverse(T_t) @ np.diag([s, s, s, 1.0]) @ T_o        # X_main = S X_L
            agree = against = 0
            for k in rest:
                if k not in feats:
                    continue
                T_pred = _sim3_pose(poses[k][0], S)
                px, desc, _ = feats[k]
                r = track_wide(m, fe, px, desc, tgt_pts, T_pred, {**reg.wide_cfg, "min_inliers": min_inl},
                               reg.track_cfg, k)
                res = reg._checked((r.est.T_cw, r.kp_idx, r.pids, "guided"), fe.normalize(px), min_inl) \
                    if r is not None and r.est.ok else None
                if res is None or res.segment != target:
                    continue
                dR = res.T_cw[:3, :3] @ T_pred[:3, :3].T
                ang = np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))
                off = float(np.linalg.norm(camera_centre(res.T_cw) - camera_centre(T_pred)))
                depth = float(np.median((m.xyz[res.pids] @ res.T_cw[:3, :3].T + res.T_cw[:3, 3])[:, 2]))
                if ang <= float(sc["bridge_max_rotation_deg"]) and off <= float(sc["bridge_max_offset"]) * depth:
                    agree += 1
                else:
                    against += 1
            if against:
                refused[int(L)] = f"{against} of its frames found elsewhere"
                continue
            info = {"frame": int(recs[a].index), "keyframe": int(kfs_L[0]), "loop_keyframe": int(k_a),
                    "inliers": int(len(lr)), "found": f"registered frame, {how}", "checked_frames": agree}
            slam.atlas.merge(L, target, S, np.zeros((0, 2), np.int64), info)
            slam.atlas.gauge_kfs.setdefault(target, []).append(int(kfs_L[0]))   # no points join the parts
            slam.events.append({"event": "segment_merged", "frame": int(recs[a].index), "keyframe": int(kfs_L[0]),
                                "loop_keyframe": int(k_a), "inliers": int(len(lr)), "at": f"registered frame, {how}"})
            out.append({"map": int(L), "frame": int(recs[a].index), "scale_from": how, "scale": round(s, 4), "anchors": len(anchors),
                        "frames": len(rest), "checked_frames": agree})
            poses = record_poses(slam)
            refused.pop(int(L), None)
            break
    return out


def register_leftovers(slam: Any, frames: Iterable[Any], cfg: dict[str, Any]) -> dict[str, Any]:
    """Register every unposed frame of a finished ``SlamSystem`` in its final map (see the module doc).

    ``frames`` yields the tracked frames again (``.index``, ``.gray`` prepared as tracking's, or
    ``.image``); only frames up to the last unposed one are read. ``cfg`` is the
    ``registration`` section of configs/track.yaml. Records (and, with ``as_keyframes``, the
    map) are updated in place; returns run.json's ``registration`` figures.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    poses = record_poses(slam)
    todo = {r.index: i for i, r in enumerate(slam.records) if poses[i] is None}
    target, small = small_map_frames(slam, poses, cfg["small_maps"])
    enclosed = _enclosed(poses, target, cfg) - set(small.values())
    out: dict[str, Any] = {"enabled": True, "unposed_before": len(todo), "registered": 0,
                           "registered_frames": [],
                           "small_maps": {"maps": len(set(small.values())), "frames": len(small),
                                          "registered": 0, "maps_left": len(set(small.values()))}}
    if not (todo or small or enclosed) or not slam.map.keyframes:
        return {**out, "time_s": round(time.perf_counter() - t0, 3), "cpu_s": round(time.process_time() - c0, 3)}
    max_frames = int(cfg["max_frames"])
    if len(todo) > max_frames:        # bounded memory on a long dive: an even subset
        keep = sorted(todo)[:: int(np.ceil(len(todo) / max_frames))]
        todo = {f: todo[f] for f in keep}
    todo.update({slam.records[i].index: i for i in small})
    last = max(todo, default=-1)         # (none: only enclosed maps, for gap closure)
    feats: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}   # record -> (px, desc, colours)
    sift_on = bool(cfg["sift"]["enabled"])
    # SIFT for ``sift_view``: the frames to register and the records near them (neighbours, and the ones beyond)
    reach = int(cfg["sift"]["records"])
    near = {j for i in todo.values() for j in range(i - reach, i + reach + 1)} if sift_on else set()
    rec_index = {r.index: i for i, r in enumerate(slam.records)}
    sift: dict[int, tuple[Any, np.ndarray]] = {}
    # SIFT for gap closure's joints (``close_gaps``: a two-view step ORB cannot fit): a small map's
    # frames and the records next to them
    gap_on = bool(cfg["gap_closure"]["enabled"])
    gap_recs = set(small) | (set(todo.values()) if gap_on and bool(cfg["gap_closure"]["unposed_frames"]) else set()) \
        | {i for i, p in enumerate(poses) if p is not None and p[1] in enclosed}
    joint_recs = {j for i in gap_recs for j in (i - 1, i, i + 1) if 0 <= j < len(slam.records)} if gap_on else set()
    gap_sift: dict[int, tuple[Any, np.ndarray]] = {}
    last = max(last, max((slam.records[j].index for j in near | joint_recs if 0 <= j < len(slam.records)),
                         default=last))
    for fr in frames:
        i = todo.get(int(fr.index))
        j = rec_index.get(int(fr.index))
        if j in joint_recs:
            from vbm.slam.sift_pair import SiftFeatures
            g = getattr(fr, "gray", None)
            g = slam.fe.preprocess(fr.image) if g is None else g
            sf = SiftFeatures(g, int(cfg["sift"]["n_features"]), slam.fe.mask)
            gap_sift[j] = (sf, slam.fe.normalize(sf.px))
        if i is not None or j in near:
            gray = getattr(fr, "gray", None)
            hazy = getattr(fr, "hazy", None)
            if gray is None:
                gray = slam.fe.preprocess(fr.image)
                hazy = slam.fe.last_hazy
            if j in near:
                from vbm.slam.sift_pair import SiftFeatures
                sf = SiftFeatures(gray, int(cfg["sift"]["n_features"]), slam.fe.mask)
                sift[j] = (sf, slam.fe.normalize(sf.px))
        if i is not None:
            slam.fe.hazy = bool(hazy)          # as tracking saw the frame
            px, desc = slam.fe.detect(gray, wide=True)
            feats[i] = (px, desc, slam.fe.colors(fr.image, px))
        if int(fr.index) >= last:
            break
    reg = _Registrar(slam, cfg)
    reg.sift = sift
    reg.main, reg.small = target, small
    for i, seg in small.items():
        reg.own[i] = (poses[i][0], seg)
        reg.twin.setdefault(i, {})[seg] = poses[i][0]
    rec_of = {r.index: i for i, r in enumerate(slam.records)}
    small_segs = set(small.values())
    for k, kf in slam.map.keyframes.items():     # a small map's keyframe at a frame posed in another map
        j = rec_of.get(kf.frame)
        if kf.segment in small_segs and j is not None and j not in small:
            reg.twin.setdefault(j, {})[kf.segment] = kf.T_cw
    done: list[int] = []
    n_points = n_kf = 0
    pending = set(feats)
    bridged: list[dict[str, Any]] = []
    n_rounds = 1 + (int(cfg["small_maps"]["bridge_rounds"]) if small else 0)
    bridge_refused: dict[int, str] = {}
    for round_ in range(n_rounds + (1 if small else 0)):
        # the small maps a registered frame of theirs places whole (``_bridge_small_maps``), also after
        # the last passes (the frames they registered last are anchors too: the 1 fps survey's first map)
        if round_:
            got = _bridge_small_maps(slam, reg, small, target, feats, cfg, bridge_refused)
            if not got:
                break
            bridged += got
            poses = record_poses(slam)
            moved_now = {i for i in small if poses[i] is not None and poses[i][1] == target}
            for i in moved_now - set(done):
                slam.records[i].segment = target
            pending -= moved_now
            if not pending or round_ == n_rounds:
                break
        n_points, n_kf = _passes(slam, reg, cfg, poses, pending, feats, small, target, done, n_points, n_kf)
    # the runs of small maps left between two frames of the main map: placed by both ends (gap_closure)
    from vbm.slam.gap_closure import close_gaps
    poses = record_poses(slam)
    _, small_now = small_map_frames(slam, poses, cfg["small_maps"])
    gaps, gaps_refused = close_gaps(slam, poses, target, set(small_now.values()) | _enclosed(poses, target, cfg),
                                    cfg, gap_sift)
    if gaps:
        poses = record_poses(slam)
    out["gap_closure"] = {"joined": gaps, "refused": gaps_refused}
    moved = [i for i in done if i in small]
    moved_all = sorted({*moved, *(i for i in small if poses[i] is not None and poses[i][1] == target)})
    done = [i for i in done if i not in small]
    left = {small[i] for i in small if i not in set(moved_all)}
    out["small_maps"].update({"registered": len(moved), "moved_with_their_map": len(moved_all) - len(moved),
                              "maps_left": len(left), "bridged": bridged,
                              "bridge_refused": {str(k): v for k, v in sorted(bridge_refused.items())},
                              "registered_frames": sorted(slam.records[i].index for i in moved_all)[:1000]})
    out.update({"registered": len(done), "registered_frames": sorted(slam.records[i].index for i in done)[:1000],
                "tried": len(feats), "by": dict(reg.stats),
                "velocity_deferred": sorted(slam.records[i].index for i in reg.deferred)[:1000],
                **({"sift_view_refused": dict(reg.sift_refused)} if sift_on else {}),
                "new_keyframes": n_kf, "new_points": n_points,
                "time_s": round(time.perf_counter() - t0, 3), "cpu_s": round(time.process_time() - c0, 3)})
    return out


def _passes(slam: Any, reg: _Registrar, cfg: dict[str, Any], poses: list[tuple[np.ndarray, int, int] | None],
            pending: set[int], feats: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]], small: dict[int, int],
            target: int | None, done: list[int], n_points: int, n_kf: int) -> tuple[int, int]:
    """The registration passes over the ``pending`` records (updated in place, as ``poses`` and
    ``done``); returns the new points and keyframes counted on."""
    as_kf = bool(cfg["as_keyframes"])
    for _ in range(int(cfg["passes"])):
        posed = np.flatnonzero([p is not None for p in poses])
        if not len(posed):
            break
        # a small map's frame: its distance to the map it is registered into
        in_target = np.flatnonzero([p is not None and p[1] == target for p in poses])
        gap = {i: int(np.min(np.abs((in_target if i in small else posed) - i))) for i in pending}
        n_before = len(done)
        for i in sorted(pending, key=lambda i: (gap[i], i)):
            px, desc, col = feats[i]
            res = reg.register(i, px, desc, poses, seed=i, target=target if i in small else None)
            if res is None:
                continue
            r = slam.records[i]
            kf = None
            two_view = res.how in ("two_view", "sift_view")
            if as_kf or two_view:     # a two-view pose rests on its new points: they must join
                min_new = 0 if two_view else int(cfg["keyframe_min_new_points"])
                kf, n_new = _add_keyframe(slam, r, res, px, desc, col,
                                          {**cfg["two_view"], "keyframe_min_new_points": min_new})
                n_points += n_new
            if kf is not None:
                n_kf += 1
                r.ref_kf, r.T_c_ref, r.ref_scale, r.keyframe = kf.id, np.eye(4), 1.0, True
            else:       # (a small map's keyframe stays its map's: the record is now a frame of the other)
                kf = slam.map.keyframes[res.ref_kf]
                r.ref_kf, r.T_c_ref, r.keyframe = res.ref_kf, res.T_cw @ pose_inverse(kf.T_cw), False
                r.ref_scale = slam.atlas.kf_scale.get(res.ref_kf, 1.0)
            r.state, r.inliers, r.segment = "relocalized", float(res.n_inliers), res.segment
            poses[i] = (res.T_cw, res.segment, r.ref_kf)
            done.append(i)
            slam.events.append({"event": "registered", "frame": r.index, "how": res.how, "keyframe": res.ref_kf,
                                "inliers": res.n_inliers, "rms_px": round(res.rms_px, 3),
                                **({"scale_from": res.scale_from} if res.scale_from else {}),
                                **({"from_map": small[i]} if i in small else {})})
        pending -= set(done)
        if len(done) == n_before or not pending:
            break
    return n_points, n_kf
