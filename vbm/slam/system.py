"""The tracking loop over frames: initialise, track, make keyframes, map, relocalise, finish.

One ``SlamSystem`` per run. ``process`` handles one frame and records its state; ``finish``
runs the final global BA and re-expresses every frame's pose relative to its reference
keyframe, so the trajectory carries the bundle-adjusted (and loop-corrected) poses.
Map segments: when relocalisation fails for too long a new map is initialised; a segment
that later meets an earlier one is merged into it by a Sim(3). ``atlas`` keeps the segments and
decides how they join (shared frames, loops, the final pass over every pair); this module
calls it and follows a merge that moved the map it is tracking (``_follow``).
"""
from __future__ import annotations

import time
from collections import defaultdict
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from vbm.geometry.lie import pose_inverse, rotation_angle
from vbm.slam.bow import Vocabulary
from vbm.slam.chain import chain_from_keyframe
from vbm.slam.frontend import Frontend
from vbm.slam.initializer import initialize
from vbm.slam.atlas import Atlas, Joined
from vbm.slam.loop_closing import detect_candidates, verify
from vbm.slam.local_mapping import (add_candidates, cull_keyframes, local_ba_problem, local_bundle_adjustment,
                                    search_local_map, triangulate_candidates)
from vbm.slam.map import KeyFrame, Map
from vbm.slam.optimizer import BAWorker, apply_solution, bundle_adjust
from vbm.slam.relocalizer import Relocalization, match_descriptors, relocalize
from vbm.slam.tracking import (KLT, Tracks, estimate_pose, need_keyframe, predict_pose, project, refine_exact,
                               refit_pose, pose_with_rotation_prior)
from vbm.slam.wide_baseline import local_window, match_epipolar, search_by_projection, track_wide


@dataclass
class FrameRecord:
    """What tracking decided for one frame; the pose is relative to a reference keyframe."""

    index: int
    timestamp: float
    state: str
    ref_kf: int = -1
    T_c_ref: np.ndarray | None = None
    inliers: float = float("nan")
    keyframe: bool = False
    segment: int = -1
    ref_scale: float = 1.0       # the reference keyframe's accumulated Sim(3) scale when recorded


class Timer:
    """Accumulated wall time per named stage."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)
        self.count: dict[str, int] = defaultdict(int)

    def __call__(self, name: str) -> "_Span":
        return _Span(self, name)


class _Span:
    def __init__(self, timer: Timer, name: str):
        self.timer, self.name = timer, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: Any) -> None:
        self.timer.total[self.name] += time.perf_counter() - self.t0
        self.timer.count[self.name] += 1


class SlamSystem:
    """Monocular feature SLAM over a stream of frames (see module docstring)."""

    def __init__(self, frontend: Frontend, cfg: dict[str, Any], ba_worker: BAWorker | None = None):
        self.fe = frontend
        self.ba_worker = ba_worker
        self.cfg = cfg
        self._pose_cfg = cfg["tracking"]        # the frame's pose settings (process: the gate follows haze)
        # --scale-markers: a vbm.markers MarkerDetector of the layout (fiducial sizes fix the scale
        # at initialisation, vbm.slam.marker_scale); set by track_video, None otherwise
        self.scale_detector: Any = None
        self.scale_events: list[dict[str, Any]] = []
        self._scale_wait_from: int | None = None
        self.kf_fiducials: dict[int, Any] = {}    # keyframe id -> its fiducial Observations (--scale-markers)
        self.twins: list[Any] = []                # twin keyframes fused after the last frame (TwinFusion)
        self.klt = KLT(cfg["klt"])
        self.events: list[dict[str, Any]] = []
        self.wide_stats: dict[str, int] = defaultdict(int)   # wide-baseline (descriptor) tracking counts
        self.atlas = Atlas(Map(), cfg, self.events, self.wide_stats)
        self.voc = Vocabulary(cfg["place_recognition"])
        self._unindexed: list[int] = []
        self.records: list[FrameRecord] = []
        self.timer = Timer()
        self.mode = "init"
        self.segment = 0
        self.last_loop_kf = -10**9
        self.tracks = Tracks()
        self.prev_gray: np.ndarray | None = None
        self.anchor_images: dict[int, np.ndarray] = {}   # recent keyframes' images, for ``KLT.refine``
        self.T_cw: np.ndarray | None = None
        self.velocity: np.ndarray | None = None
        self.velocity_dt = 0.0                   # time (s) over which ``velocity`` was measured
        # the camera's last two speeds (map units / s, newest first; None unknown): a new map begun
        # at a loss may take its scale from them (``Atlas._speed_scale``)
        self._speeds: tuple[float | None, float | None] = (None, None)
        self.last_timestamp: float | None = None
        self.last_kf: KeyFrame | None = None
        self.frames_since_kf = 0
        self.n_ref = 0
        self.lost_since = -1
        self.lost_since_t = 0.0
        self._posed_prev: tuple[FrameRecord, np.ndarray, np.ndarray] | None = None   # last frame, when posed
        self._lost_prev: tuple[FrameRecord, np.ndarray, np.ndarray] | None = None    # last frame, when lost
        self.n_lost_frames = 0
        self.lost_frames = 0
        self.init_attempts = 0
        self.init_failures: dict[str, int] = defaultdict(int)
        self._init: dict[str, Any] | None = None
        self._bridging = False     # lost at video rate, a new map being initialised (``_bridge_new_map``)
        self.ba_stats = {"local": 0, "local_outliers": 0, "global": 0}
        self._frame_features: tuple[int, np.ndarray, np.ndarray, bool] | None = None   # this frame's ORB (dense?), if extracted
        self._wide_est: Any = None
        self._orb_pool: ThreadPoolExecutor | None = None   # keyframe ORB beside the rest of local mapping
        self._orb_pending: tuple[int, Future, bool] | None = None   # (frame, its extraction, the denser set?)
        self._orb_matcher: Any = None                      # the ORB thread's own matcher (Vocabulary.quantize)
        self._orb_words: tuple[int, np.ndarray | None] | None = None   # (frame, its words) from the ORB thread

    # ------------------------------------------------------------------------------------
    def process(self, index: int, timestamp: float, bgr: np.ndarray, gray: np.ndarray | None = None,
                hazy: bool | None = None) -> FrameRecord:
        """Track one frame and return its record (``gray``: its ``fe.preprocess``, when done already,
        ``hazy`` what that measured: ``Frontend.last_hazy``)."""
        if gray is None:
            with self.timer("preprocess"):
                gray = self.fe.preprocess(bgr)
                hazy = self.fe.last_hazy
        # a hazy frame (little texture contrast): the wider KLT window, no keypoints on specks, and
        # the outlier gate follows the residuals' noise (tracking.outlier_gate); on other frames it
        # stays at outlier_px: opened there by noise (reef_lens, sensor noise sigma 3 grey levels) it
        # let in mismatches, 1.33 -> 1.69 mm ATE
        self.klt.hazy = self.fe.hazy = bool(hazy)
        tc = self.cfg["tracking"]
        self._pose_cfg = tc if hazy else {**tc, "max_outlier_px": tc["outlier_px"]}
        if self.mode == "tracking":
            self._orb_if_keyframe_likely(index, float(timestamp), gray)
        elif self._orb_pending is not None and self._orb_pending[0] != index:
            # an earlier frame's ORB started on a guess (_orb_if_keyframe_likely) may still run: it
            # ends before this frame detects anything outside _orb (one extraction at a time)
            futures_wait([self._orb_pending[1]])
        rec = FrameRecord(index, float(timestamp), "initializing", segment=self.segment)
        placed = False
        if self.mode == "init" and self._bridging:
            # lost, with a new map begun at the loss (``_bridge_new_map``): the old maps are
            # still searched; the frame stays lost until one of the two places it
            rec.state = "lost"
            self.n_lost_frames += 1
            self.lost_frames += 1
            with self.timer("relocalize"):
                placed = self._try_relocalize(rec, gray, bgr, self.lost_frames)
        if placed:
            pass
        elif self.mode == "init":
            with self.timer("initialize"):
                self._init_step(rec, gray, bgr)
        elif self.mode == "tracking":
            self._track_step(rec, gray, bgr, relocalized=False)
        else:
            with self.timer("relocalize"):
                self._lost_step(rec, gray, bgr)
        # a merge during this frame (loop, shared frame) relabelled its map: the frame is in the joined one
        rec.segment = self.atlas.root(rec.segment)
        self.records.append(rec)
        self._posed_prev = (rec, gray, bgr) if rec.state in ("tracked", "relocalized") else None
        self._lost_prev = (rec, gray, bgr) if rec.state == "lost" else None
        self.prev_gray = gray
        self.last_timestamp = rec.timestamp
        return rec

    def _time_ratio(self, timestamp: float) -> float:
        """Δt to this frame over the Δt the velocity was measured on (1 when unknown), clipped."""
        if self.last_timestamp is None or not self.velocity_dt > 0:
            return 1.0
        r = (timestamp - self.last_timestamp) / self.velocity_dt
        if not np.isfinite(r):
            return 1.0
        # rounded to 1e-6: containers store times to the ns (a bag's header stamps, an mp4's time
        # base), and that rounding must not make the same frames track differently
        return float(np.clip(round(r, 6), 0.0, float(self.cfg["tracking"]["max_velocity_time_ratio"])))

    @property
    def map(self) -> Map:
        return self.atlas.map

    @map.setter
    def map(self, m: Map) -> None:
        self.atlas.map = m

    @property
    def n_map_points(self) -> int:
        return self.map.n_alive

    # -- initialisation ------------------------------------------------------------------
    def _start_reference(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray, n_rec: int | None = None) -> None:
        """A new initialisation reference at this frame (record number ``n_rec``, default: the next one).

        KLT follows its ``initializer.n_features`` keypoints; with wide-baseline tracking on, the
        denser descriptor set (``orb.n_features_wide``) is kept beside them for descriptor
        initialisation (its keypoints after the KLT ones, so KLT's ids stay valid).
        """
        wide = bool(self.cfg["wide_baseline"]["enabled"])
        if wide:   # the denser set in the ORB thread, beside this one (the same keypoints as in place)
            self._orb_ahead(rec.index, gray, wide=True)
        px, desc = self.fe.detect(gray, int(self.cfg["initializer"]["n_features"]))
        n_klt = len(px)
        if wide:
            wpx, wdesc = self._orb(rec.index, gray, wide=True)
            if len(px) and len(wpx):
                d, _ = cKDTree(px).query(wpx, k=1)
                extra = d > float(self.cfg["keyframes"]["min_feature_distance_px"]) / 4
            else:
                extra = np.ones(len(wpx), bool)
            px, desc = np.r_[px.reshape(-1, 2), wpx[extra]], np.r_[desc.reshape(-1, 32), wdesc[extra]]
        self._init = {"rec": len(self.records) if n_rec is None else n_rec, "index": rec.index,
                      "timestamp": rec.timestamp, "px0": px, "xn0": self.fe.normalize(px), "desc0": desc,
                      "rgb0": self.fe.colors(bgr, px), "n_klt": n_klt,
                      "ids": np.arange(n_klt), "px": px[:n_klt].astype(np.float32), "history": []}
        if self.scale_detector is not None:
            self._init["markers0"] = self.scale_detector.detect(gray)
            if self._scale_wait_from is None:
                self._scale_wait_from = rec.index    # this map's wait for a marker pair starts

    def _init_step(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray) -> None:
        icfg = self.cfg["initializer"]
        st = self._init
        if st is None or self.prev_gray is None:
            self._start_reference(rec, gray, bgr)
            return
        px, ok = self.klt.track(self.prev_gray, gray, st["px"])
        ok &= self.fe.in_image(px, 1.0)
        st["px"], st["ids"] = px[ok], st["ids"][ok]
        st["history"].append((len(self.records), st["ids"].copy(), st["px"].copy()))
        st["age"] = st.get("age", 0) + 1
        klt_thin = len(st["ids"]) < float(icfg["min_track_fraction"]) * st["n_klt"] or \
            len(st["ids"]) < int(icfg["min_matches"])
        wc = self.cfg["wide_baseline"]
        if klt_thin and bool(wc["enabled"]):
            # KLT cannot follow (stills, low frame rate): match the reference's ORB descriptors
            if self._init_by_descriptors(rec, gray, bgr):
                return
            if st.get("desc_matches", 0) >= int(icfg["min_matches"]) and st["age"] <= int(wc["init_max_frames"]):
                return       # the reference still overlaps this frame: keep it, the baseline may grow
        age = rec.index - st["index"]
        if klt_thin or age > int(icfg["max_frames"]):
            self.init_failures["reference reset"] += 1
            self._start_reference(rec, gray, bgr)
            return
        ids = st["ids"]
        self.init_attempts += 1
        res = initialize(st["xn0"][ids], self.fe.normalize(st["px"]), self.fe.f, icfg)
        if not res.ok:
            self.init_failures[res.reason.split(" ")[0].rstrip(":")] += 1
            return
        # this frame becomes the map's second keyframe: its ORB runs beside the two-view BA and
        # the map's set-up (~50 ms at 968x608) instead of after them
        self._orb_ahead(rec.index, gray)
        self._create_initial_map(rec, gray, bgr, res)

    def _init_by_descriptors(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray) -> bool:
        """Initialise from ORB matches between the reference and this frame (any baseline)."""
        icfg, wc, st = self.cfg["initializer"], self.cfg["wide_baseline"], self._init
        px, desc = self._orb(rec.index, gray, wide=True)
        qi, ti = match_descriptors(st["desc0"], desc, float(wc["init_ratio"]), int(wc["max_hamming"]))
        st["desc_matches"] = len(qi)
        if len(qi) < int(icfg["min_matches"]):
            self.init_failures["descriptor matches"] += 1
            return False
        self.init_attempts += 1
        if st.get("restart"):
            # a map begun at a loss from the last frame (``_restart_from``), to be joined to the
            # old one by it: at low frame rates the pair sees a strip of seabed at a wide angle
            # (a 1 fps survey at ~1 m altitude: ~150 matches, 60-80 of them triangulate); see
            # configs/track.yaml for what a lower bound than a first map's gains and costs
            icfg = {**icfg, "min_triangulated": int(wc["restart_min_triangulated"])}
        res = initialize(st["xn0"][qi], self.fe.normalize(px[ti]), self.fe.f, icfg)
        if not res.ok:
            self.init_failures[res.reason.split(" ")[0].rstrip(":")] += 1
            return False
        # the matched reference features become the "tracked" ones; KLT history (earlier
        # frames) keeps its reference ids and is posed as usual
        st["ids"], st["px"] = qi, px[ti].astype(np.float32)
        self.wide_stats["init_by_descriptors"] += 1
        self._create_initial_map(rec, gray, bgr, res)
        return True

    def _scale_from_markers(self, rec: FrameRecord, gray: np.ndarray, res: Any) -> bool:
        """With --scale-markers: find the metric scale of this initialisation from the fiducials seen
        in both views (kept in the init state); False = refuse the pair and keep looking, which
        stops after ``scale.markers_max_wait_frames`` (the map is then made without it)."""
        st, sc = self._init, self.cfg["scale"]
        if self.scale_detector is None:
            return True
        from vbm.slam.marker_scale import marker_scale

        st["markers1"] = self.scale_detector.detect(gray)
        found = marker_scale(st["markers0"], st["markers1"], self.fe.normalize, res.T_cw,
                             float(sc["markers_min_angle_deg"]))
        if found is not None:
            st["marker_scale"] = found
            self._scale_wait_from = None
            return True
        if rec.index - (self._scale_wait_from or rec.index) < int(sc["markers_max_wait_frames"]):
            self.init_failures["no scale marker in both views"] += 1
            if len(st["markers1"].groups) > len(st["markers0"].groups):
                st["restart_here"] = True   # this view sees more fiducials: make it the reference
            return False
        if not any(e.get("without_markers") for e in self.scale_events if e["segment"] == self.segment):
            self.scale_events.append({"segment": self.segment, "frame": rec.index, "without_markers": True,
                                      "note": f"no fiducial of the layout in both initialisation views within "
                                              f"{int(sc['markers_max_wait_frames'])} frames: this map is not metric"
                                              + ("; exact refraction turned off (it needs metres)"
                                                 if self.fe.refraction is not None else "")})
            self.fe.refraction = None   # exact rays in arbitrary units would bend the map
        self._scale_wait_from = None
        return True

    def _create_initial_map(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray, res: Any) -> None:
        if not self._scale_from_markers(rec, gray, res):
            if self._init.get("restart_here"):
                self._start_reference(rec, gray, bgr)
            return
        self._collect_ba()
        st = self._init
        m = self.map
        ids = st["ids"]
        good = res.good
        kf0 = m.new_keyframe(st["index"], st["timestamp"], np.eye(4), self.segment)
        kf1 = m.new_keyframe(rec.index, rec.timestamp, res.T_cw, self.segment)
        if "markers0" in st:
            self.kf_fiducials[kf0.id] = st["markers0"]   # kf1's are detected in its keyframe tasks
        self.atlas.segment_first_kf[self.segment] = kf0.id
        gi = ids[good]
        pids = m.add_points(res.X[good], st["desc0"][gi], st["rgb0"][gi], self.segment)
        xn1 = self.fe.normalize(st["px"][good])
        m.add_observations(kf0, pids, st["xn0"][gi])
        m.add_observations(kf1, pids, xn1)
        # KF0's features for relocalisation: its ORB keypoints, with the points they became
        kp_pid = np.full(len(st["px0"]), -1, np.int64)
        kp_pid[gi] = pids
        kf0.kp_xn, kf0.desc, kf0.kp_pid = st["xn0"].astype(np.float32), st["desc0"], kp_pid
        self._index_keyframe(kf0, st["desc0"])
        cam = self.fe.camera
        # BA of the two views; the second camera's distance is the gauge (TWO_CAMS fixing)
        with self.timer("local_ba"):
            bundle_adjust(m, [kf0.id, kf1.id], cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                          huber_px=float(self.cfg["mapping"]["huber_px"]),
                          max_iterations=int(self.cfg["initializer"]["ba_iterations"]),
                          outlier_px=float(self.cfg["mapping"]["ba_outlier_px"]), fixed_kfs=[kf0.id], min_fixed=1)
        # re-impose median depth 1 after BA (ORB-SLAM §IV step 5); a known altitude makes it
        # metric, and so do fiducials of known size seen in both views (--scale-markers)
        alive = pids[m.alive[pids]]
        _, z = project(np.eye(4), m.xyz[alive])
        alt = self.cfg["scale"]["altitude_m"]
        # the altitude is the lens'; behind a flat port the tracker's centre (the central model's)
        # lies |c| further back, so the points' depths from it are altitude − c (tube: +1.1 cm,
        # 1.9 % at 0.6 m; deep glass +2.3 cm)
        s = (float(alt) - self.fe.axial_offset_m if alt is not None else 1.0) / float(np.median(z))
        if st.get("marker_scale") is not None:
            from vbm.slam.marker_scale import marker_scale
            # again on the bundle-adjusted second view (the pair was accepted on the first estimate)
            found = marker_scale(st["markers0"], st["markers1"], self.fe.normalize, kf1.T_cw,
                                 float(self.cfg["scale"]["markers_min_angle_deg"])) or st["marker_scale"]
            s = found.metres_per_unit
            self.scale_events.append({"segment": self.segment, "frame": rec.index, "reference_frame": st["index"],
                                      **found.to_dict()})
        m.xyz[alive] *= s
        kf1.T_cw[:3, 3] *= s
        if self.fe.refraction is not None:      # metric now: the pair again on exact flat-port residuals
            from vbm.slam.refraction import exact_initial_ba
            with self.timer("local_ba"):
                exact_initial_ba(m, kf0, kf1, pids, cam, self.fe.refraction,
                                 int(self.cfg["tracking"]["refraction_passes"]),
                                 float(self.cfg["mapping"]["huber_px"]), int(self.cfg["initializer"]["ba_iterations"]),
                                 float(self.cfg["mapping"]["ba_outlier_px"]))
        self.tracks = Tracks()
        keep = m.alive[pids]
        self.tracks.append(st["px"][good][keep], pids[keep], kf0.id, st["xn0"][gi][keep], st["desc0"][gi][keep],
                           st["rgb0"][gi][keep])
        # frames between the two views: locate them with PnP on their KLT positions
        pid_of = dict(zip(gi.tolist(), pids.tolist()))
        ref_rec = self.records[st["rec"]] if st["rec"] < len(self.records) else None
        if ref_rec is not None and ref_rec.state in ("tracked", "relocalized") and ref_rec.segment != self.segment:
            ref_rec = None          # a new map started from the last posed frame: that frame keeps its old pose
        if ref_rec is not None:
            ref_rec.state, ref_rec.ref_kf, ref_rec.T_c_ref, ref_rec.keyframe = "tracked", kf0.id, np.eye(4), True
            ref_rec.segment = self.segment
            ref_rec.inliers = float(len(pids))
        T_prev = np.eye(4)
        for ri, hid, hpx in st["history"][:-1]:
            sel = np.array([i in pid_of for i in hid.tolist()], bool)
            if sel.sum() < 6:
                continue
            pp = np.array([pid_of[i] for i in hid[sel].tolist()], np.int64)
            alive = m.alive[pp]
            Xh, xh = m.xyz[pp[alive]], self.fe.normalize(hpx[sel][alive])
            est = refine_exact(estimate_pose(Xh, xh, T_prev, self.fe.f, self._pose_cfg), Xh, xh,
                               self._pose_cfg, self.fe.refraction)
            if est.ok:
                r = self.records[ri]
                r.state, r.ref_kf, r.T_c_ref, r.inliers = "tracked", kf0.id, est.T_cw, float(est.n_inliers)
                T_prev = est.T_cw
        self.events.append({"event": "initialized", "frame": rec.index, "reference_frame": st["index"],
                            "model": res.model, "ratio_h": res.ratio_h, "points": int(keep.sum()),
                            "median_parallax_deg": res.median_parallax_deg, "segment": self.segment})
        b = st.get("bridge")
        if b is not None:     # a map begun from a frame the previous map posed: merged by it (or later)
            self._follow(self.atlas.start_bridge(b, kf0.id, self.fe.f))
        self._bridging = False
        self._init = None
        self.mode = "tracking"
        self.T_cw = kf1.T_cw.copy()
        # the two views' motion is the first velocity (over their time gap): at low frame rates
        # the next frame is as far again, beyond any search window around the last pose
        self.velocity = kf1.T_cw @ pose_inverse(kf0.T_cw)
        self.velocity_dt = rec.timestamp - st["timestamp"]
        self._note_speed(prev_known=False)
        self.last_kf = kf0
        rec.state = "tracked"
        rec.inliers = float(keep.sum())
        self._keyframe_tasks(rec, gray, bgr, kf1)

    # -- tracking ------------------------------------------------------------------------
    def _track_step(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray, relocalized: bool) -> None:
        m, fe = self.map, self.fe
        tracks_before = replace(self.tracks)
        T_pred = predict_pose(self.T_cw, self.velocity, self._time_ratio(rec.timestamp))
        wc = self.cfg["wide_baseline"]
        # KLT seeded by the predicted pose over klt.guided_levels pyramid levels (the prediction is
        # within ~1 px at video rate, and each level fewer saves a fifth of KLT's cost); a frame
        # whose pose then fails or is thin (a jerk the prediction missed) is tracked again over
        # all klt.levels before anything else is tried
        for levels in dict.fromkeys((self.klt.guided_levels, self.klt.levels)):
            self.tracks = tr = replace(tracks_before)
            est, mapped, xn = self._klt_pose(gray, tr, T_pred, levels)
            if est.ok and est.n_inliers >= max(int(wc["klt_min_inliers"]),
                                               float(wc["klt_thin_fraction"]) * self.n_ref):
                break
        wide = False
        if bool(wc["enabled"]) and (not est.ok or est.n_inliers < max(int(wc["klt_min_inliers"]),
                                                                      float(wc["klt_thin_fraction"]) * self.n_ref)):
            # KLT alone is thin or failed: descriptors against the local map (wide baseline)
            with self.timer("wide"):
                wide = est.ok and self._klt_plus_local_map(rec, gray, est, tracks_before)
                if not wide:
                    wide = self._wide_step(rec, gray, tracks_before, est.T_cw if est.ok else T_pred,
                                           est.n_inliers if est.ok else 0)
                if not wide and not est.ok:
                    wide = self._chain_step(rec, gray, bgr, tracks_before)
            if wide:
                est, tr = self._wide_est, self.tracks
            elif est.ok:
                est = self._turn_prior(est, T_pred, xn[mapped], self.map.xyz[tr.pid[mapped]])
        if not est.ok:
            if bool(wc["enabled"]) and self._restart_from(self._posed_prev, rec, gray, bgr,
                                                          self._bridge_info(self._posed_prev)):
                return
            prev = self._posed_prev
            self._become_lost(rec)
            self._bridge_new_map(prev, rec, gray, bgr)
            return
        if not wide:
            inl = np.ones(len(tr), bool)
            inl[np.flatnonzero(mapped)[~est.inliers]] = False
            tr.keep(inl)
            self._count_found(tracks_before.pid, tr.pid)
        self.velocity = est.T_cw @ pose_inverse(self.T_cw)
        self.velocity_dt = rec.timestamp - self.last_timestamp if self.last_timestamp is not None else 0.0
        self._note_speed(prev_known=not relocalized)
        self.T_cw = est.T_cw
        self.frames_since_kf += 1
        rec.state = "relocalized" if relocalized else "tracked"
        rec.inliers = float(est.n_inliers)
        rec.ref_kf = self.last_kf.id
        rec.T_c_ref = self.T_cw @ pose_inverse(self.last_kf.T_cw)
        rec.ref_scale = self.atlas.kf_scale.get(self.last_kf.id, 1.0)
        kcfg = self.cfg["keyframes"]
        # a wide-baseline frame sees new ground, and at low frame rates (stills, --stride) one
        # frame is a long way: either may be a keyframe right after the last one
        if wide or rec.timestamp - self.last_kf.timestamp >= float(kcfg["min_gap_s"]):
            kcfg = {**kcfg, "min_gap": int(wc["keyframe_min_gap"])}
        if need_keyframe(est.n_inliers, self.n_ref, self.frames_since_kf, kcfg):
            kf = self.map.new_keyframe(rec.index, rec.timestamp, self.T_cw, self.segment)
            self._keyframe_tasks(rec, gray, bgr, kf)

    def _note_speed(self, prev_known: bool) -> None:
        """Push the speed of ``velocity`` onto ``_speeds`` (the older one dropped when it is not
        of the same map and motion: a new map's first step, a relocalisation)."""
        v = float(np.linalg.norm(self.velocity[:3, 3])) / self.velocity_dt if self.velocity_dt > 0 else None
        self._speeds = (v, self._speeds[0] if prev_known else None)

    def _klt_pose(self, gray: np.ndarray, tr: Tracks, T_pred: np.ndarray, levels: int
                  ) -> tuple[Any, np.ndarray, np.ndarray]:
        """KLT of the tracks ``tr`` (in place) seeded by ``T_pred`` over ``levels`` pyramid levels,
        then the pose from the mapped ones: (PoseEstimate, mapped mask, normalised coordinates)."""
        m, fe = self.map, self.fe
        with self.timer("klt"):
            guess = tr.px.copy()
            mapped = tr.pid >= 0
            if mapped.any():
                xn, z = project(T_pred, m.xyz[tr.pid[mapped]])
                gp = fe.to_pixels(np.where((z > 0)[:, None], xn, 0.0))
                okp = (z > 0) & np.all(np.isfinite(gp), 1)
                gm = guess[mapped]
                gm[okp] = gp[okp]
                shift = np.median(gm - tr.px[mapped], axis=0) if okp.any() else np.zeros(2)
                guess[mapped] = gm
                guess[~mapped] += shift.astype(np.float32)
            px, ok = self.klt.track(self.prev_gray, gray, tr.px, guess, levels)
            ok &= fe.in_image(px, 1.0) & ((tr.pid < 0) | m.alive[np.maximum(tr.pid, 0)])
            tr.px = px
            tr.keep(ok)
        with self.timer("pose"):
            mapped = tr.pid >= 0
            xn = fe.normalize(tr.px)
            X = m.xyz[tr.pid[mapped]]
            est = refine_exact(estimate_pose(X, xn[mapped], T_pred, fe.f, self._pose_cfg), X, xn[mapped],
                               self._pose_cfg, fe.refraction)
        return est, mapped, xn

    def _orb_if_keyframe_likely(self, index: int, timestamp: float, gray: np.ndarray) -> None:
        """Start this frame's ORB extraction (``_orb_ahead``) before it is tracked when it will
        likely be a keyframe (``keyframes.orb_ahead``).

        A keyframe's ORB (~26 ms at 968×608) runs beside its local mapping on the other core, but
        that starts only once the frame is tracked and found to need a keyframe, and the tracking
        thread then waits for it (AQUALOC clip: ~175 ms in its 80 frames on an idle machine, as
        estimated from the threads' CPU times; ~95 ms so started). The keyframe test (``need_keyframe``) is predicted from the last two
        frames: the tracked points fall by about as much as they fell last frame. Started on the
        guess, the extraction runs while the frame's KLT and pose are computed; when the frame is
        no keyframe its result is dropped (the cost: one extraction on the other core). The
        keypoints and descriptors are the same either way (the same function on the same image),
        so no trajectory changes; only when they are computed does.
        """
        kc = self.cfg["keyframes"]
        if not bool(kc["orb_ahead"]) or self.last_kf is None or len(self.records) < 2:
            return
        last, before = self.records[-1], self.records[-2]
        posed = ("tracked", "relocalized")
        if last.state not in posed or last.keyframe or not np.isfinite(last.inliers):
            return
        drop = max(0.0, before.inliers - last.inliers) \
            if before.state in posed and not before.keyframe and np.isfinite(before.inliers) else 0.0
        min_gap = int(kc["min_gap"])
        if timestamp - self.last_kf.timestamp >= float(kc["min_gap_s"]):
            min_gap = int(self.cfg["wide_baseline"]["keyframe_min_gap"])
        if need_keyframe(int(last.inliers - drop), self.n_ref, self.frames_since_kf + 1, {**kc, "min_gap": min_gap}):
            self._orb_ahead(index, gray)

    def _orb(self, index: int, gray: np.ndarray, wide: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """This frame's ORB keypoints and descriptors, extracted once per frame (or collected from ``_orb_ahead``).

        ``wide``: the denser set for descriptor tracking; once extracted, it also serves the
        frame's keyframe (its map points are then as dense as the matching needed).
        """
        ff = self._frame_features
        if ff is None or ff[0] != index or (wide and not ff[3]):
            p = self._orb_pending
            self._orb_words = None
            if p is not None and p[0] == index and (p[2] or not wide):
                with self.timer("orb_wait"):
                    (px, desc), words, dt = p[1].result()
                self.timer.total["orb"] += dt    # the extraction's own time (and its words'), in its thread
                self.timer.count["orb"] += 1
                ff = (index, px, desc, p[2])
                self._orb_words = (index, words)
            else:
                if p is not None and p[0] != index:
                    futures_wait([p[1]])   # an earlier frame's guessed extraction: one at a time
                with self.timer("orb"):
                    ff = (index, *self.fe.detect(gray, wide=wide), wide)
            self._orb_pending = None
            self._frame_features = ff
        return ff[1], ff[2]

    def _orb_ahead(self, index: int, gray: np.ndarray, wide: bool = False) -> None:
        """Start this frame's ORB extraction in a background thread; ``_orb`` collects it.

        OpenCV releases the GIL while it detects and describes, so at a keyframe the
        extraction (the largest part of a keyframe's cost: ~40 ms at 968×608) runs beside the
        keyframe's KLT refinement, triangulation and the local-BA collection on a second core.
        Once the vocabulary is ready the descriptors' words (``Vocabulary.quantize``, a brute-force
        Hamming match against its 1000 words: 4-6 ms, also without the GIL) are found there too,
        with the thread's own matcher. Same keypoints and words as in place: only when they are
        computed changes. ``wide``: the denser set (``_orb(wide=True)``; no words: it is a new map's
        reference frame, extracted beside the KLT set).
        """
        ff = self._frame_features
        if (ff is not None and ff[0] == index and (ff[3] or not wide)) or \
                (self._orb_pending is not None and self._orb_pending[0] == index and (self._orb_pending[2] or not wide)):
            return
        if self._orb_pool is None:
            self._orb_pool = ThreadPoolExecutor(1, thread_name_prefix="vbm-orb")
            self._orb_matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        voc = self.voc if self.voc.ready else None   # ready stays ready; its words no longer change
        if self._orb_pending is not None:
            self._orb_pending[1].cancel()    # an earlier frame's guessed extraction not started yet is dropped

        def work() -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray | None, float]:
            t0 = time.perf_counter()
            out = self.fe.detect(gray, wide=wide)
            words = voc.quantize(out[1], self._orb_matcher) if voc is not None and not wide else None
            return out, words, time.perf_counter() - t0

        self._orb_pending = (index, self._orb_pool.submit(work), wide)

    def _turn_prior(self, est: Any, T_pred: np.ndarray, xn: np.ndarray, X: np.ndarray) -> Any:
        """A thin KLT pose that neither the local-map search nor descriptors confirmed, turned more
        than ``wide_baseline.max_turn_deg`` from the motion model's prediction: solved again with
        the prediction's rotation as a prior (``pose_with_rotation_prior``, sigma
        ``turn_prior_deg``). At low frame rates such a frame sees the map only in a strip at one
        edge, whose points fix the rotation about the strip barely at all; a survey, a diver or a
        vehicle turns smoothly from one second to the next, so the motion so far is the better guess
        in that one direction. At video rate the prediction is within a fraction of a degree and
        the rule does not act. ``est`` when the prior solve keeps fewer than half its inliers (the
        points then say the turn is real)."""
        wc = self.cfg["wide_baseline"]
        if np.degrees(rotation_angle(est.T_cw[:3, :3] @ T_pred[:3, :3].T)) <= float(wc["max_turn_deg"]):
            return est
        est2 = pose_with_rotation_prior(X, xn, est.T_cw, T_pred, self.fe.f, float(wc["turn_prior_deg"]),
                                        self._pose_cfg)
        if not est2.ok or est2.n_inliers < 0.5 * est.n_inliers:
            return est
        self.wide_stats["turn_prior"] += 1
        return est2

    def _klt_plus_local_map(self, rec: FrameRecord, gray: np.ndarray, est: Any, tracks_before: Tracks) -> bool:
        """TrackLocalMap on top of a thin KLT pose: the local points KLT does not follow, searched by
        descriptor around their projection, join the KLT inliers in one pose refinement.

        On success the KLT inliers stay tracks and the re-found points are added as tracks;
        ``self._wide_est`` holds the pose. False (nothing changed) when it adds no support.
        """
        m, fe, wc, tr = self.map, self.fe, self.cfg["wide_baseline"], self.tracks
        if self.last_kf is None or self.last_kf.id not in m.keyframes:
            return False
        mapped = np.flatnonzero(tr.pid >= 0)
        inl = mapped[est.inliers]                      # KLT inliers (rows of tr)
        kp_px, kp_desc = self._orb(rec.index, gray)
        lp = m.local_points(local_window(m, self.last_kf.id, int(wc["window"])))
        lp = np.setdiff1d(lp, tr.pid[mapped])
        kj, pj, vis = search_by_projection(m, fe, est.T_cw, lp, kp_px, kp_desc, float(wc["refine_radius_px"]),
                                           int(wc["max_hamming"]), float(wc["refine_ratio"]))
        if len(kj) < int(wc["min_added"]):
            return False
        kp_xn = fe.normalize(kp_px[kj])
        X = np.r_[m.xyz[tr.pid[inl]], m.xyz[pj]]
        x = np.r_[fe.normalize(tr.px[inl]), kp_xn]
        est2 = estimate_pose(X, x, est.T_cw, fe.f, self._pose_cfg)
        if not est2.ok or est2.n_inliers <= est.n_inliers:
            return False
        keep = tr.pid < 0                              # candidates stay
        keep[inl[est2.inliers[:len(inl)]]] = True
        tr.keep(keep)
        new = est2.inliers[len(inl):]
        tr.append(kp_px[kj[new]], pj[new], self.last_kf.id, kp_xn[new], kp_desc[kj[new]], m.color[pj[new]])
        self._count_found(tracks_before.pid, tr.pid)
        np.add.at(m.n_visible, vis, 1)
        self._wide_est = est2
        self.wide_stats["klt_plus_local_map"] += 1
        return True

    def _wide_step(self, rec: FrameRecord, gray: np.ndarray, tracks_before: Tracks, T_guess: np.ndarray,
                   n_klt: int) -> bool:
        """Locate the frame by ORB descriptors against the local map (``vbm.slam.wide_baseline``).

        On success the tracks are rebuilt from the matches: mapped tracks at the matched
        keypoints, candidate tracks re-found along their epipolar lines; ``self._wide_est``
        holds the pose. False (and nothing changed) when it finds no more support than KLT.
        """
        m, fe, wc = self.map, self.fe, self.cfg["wide_baseline"]
        if self.last_kf is None or self.last_kf.id not in m.keyframes:
            return False
        kp_px, kp_desc = self._orb(rec.index, gray, wide=True)
        ref = self.last_kf.id
        lp = m.local_points(local_window(m, ref, int(wc["window"])))
        tb = tracks_before
        lp = np.union1d(lp, tb.pid[tb.pid >= 0])
        lp = lp[m.alive[lp]]
        r = track_wide(m, fe, kp_px, kp_desc, lp, T_guess, wc, self.cfg["tracking"],
                       seed=int(self.cfg["seed"]) + rec.index)
        if r is None or r.est.n_inliers <= n_klt:
            return False
        np.add.at(m.n_visible, r.visible_pids, 1)
        np.add.at(m.n_found, r.pids, 1)
        kp_xn = fe.normalize(kp_px)
        tr = Tracks()
        tr.append(kp_px[r.kp_idx], r.pids, ref, kp_xn[r.kp_idx], kp_desc[r.kp_idx], m.color[r.pids])
        free = np.ones(len(kp_px), bool)
        free[r.kp_idx] = False
        self._adopt_wide_pose(tr, tb, np.flatnonzero(tb.pid < 0), r.est, kp_px, kp_xn, kp_desc, free)
        self.wide_stats["frames"] += 1
        self.wide_stats[r.method] += 1
        return True

    def _adopt_wide_pose(self, tr: Tracks, tb: Tracks, cand: np.ndarray, est, kp_px: np.ndarray,
                         kp_xn: np.ndarray, kp_desc: np.ndarray, free: np.ndarray) -> None:
        """Finish the tracks ``tr`` of a frame posed by descriptors (``est``): the candidate tracks
        ``cand`` of ``tb`` re-found along their epipolar lines among the ``free`` keypoints are
        appended, and ``tr`` / ``est`` become the frame's tracks and pose (``self._wide_est``)."""
        ti, kj = match_epipolar(tb, cand, self.map, est.T_cw, kp_xn, kp_desc, free, self.fe.f,
                                self.cfg["wide_baseline"])
        if len(ti):
            tr.append(kp_px[kj], np.full(len(ti), -1), tb.birth_kf[ti], tb.birth_xn[ti], tb.birth_desc[ti],
                      tb.birth_rgb[ti], tb.birth_kp[ti])
        self.tracks = tr
        self._wide_est = est

    def _chain_step(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray, tracks_before: Tracks) -> bool:
        """Pose a frame of low-rate input that the local map cannot locate by its relative motion to
        the last keyframe, scaled by the map's depths where both views see the seabed (``vbm.slam.chain``).

        Only for frames at least ``keyframes.min_gap_s`` after the last one (stills, low frame
        rates, ``--stride``): at video rate a lost frame is not one that moved too far. On
        success the tracks are rebuilt as in ``_wide_step`` (the shared points, then candidate
        tracks re-found along their epipolar lines, triangulated when the frame becomes a
        keyframe); ``self._wide_est`` holds the pose. False, nothing changed, when any check fails.
        """
        m, fe, wc = self.map, self.fe, self.cfg["wide_baseline"]
        if not bool(wc["chain"]["enabled"]) or self.last_kf is None or self.last_kf.id not in m.keyframes \
                or self.last_timestamp is None \
                or rec.timestamp - self.last_timestamp < float(self.cfg["keyframes"]["min_gap_s"]):
            return False
        kf = self.last_kf
        kp_px, kp_desc = self._orb(rec.index, gray, wide=True)
        lp = m.local_points(local_window(m, kf.id, int(wc["window"])))
        lp = lp[m.alive[lp]]
        r = chain_from_keyframe(m, fe, kf, kp_px, kp_desc, lp, wc, self.cfg["tracking"], self.cfg["initializer"],
                                seed=int(self.cfg["seed"]) + rec.index)
        if isinstance(r, str):
            self.wide_stats[f"chain_failed_{r.replace(' ', '_')}"] += 1
            return False
        np.add.at(m.n_visible, r.visible_pids, 1)
        np.add.at(m.n_found, r.pids, 1)
        kp_xn = fe.normalize(kp_px)
        tr = Tracks()
        tr.append(kp_px[r.kp_idx], r.pids, kf.id, kp_xn[r.kp_idx], kp_desc[r.kp_idx], m.color[r.pids])
        free = np.ones(len(kp_px), bool)
        free[r.kp_idx] = False
        # the two-view matches that are no map point yet: candidates born in the keyframe (dense
        # where the map is thin: they become points when this frame becomes a keyframe)
        new = free[r.new_kp]
        nk, nb = r.new_kp[new], r.new_kf_kp[new]
        if len(nk):
            tr.append(kp_px[nk], np.full(len(nk), -1), kf.id, kf.kp_xn[nb].astype(float), kf.desc[nb],
                      fe.colors(bgr, kp_px[nk]), nb)
            free[nk] = False
        tb = tracks_before
        cand = np.flatnonzero((tb.pid < 0) & ~((tb.birth_kf == kf.id) & np.isin(tb.birth_kp, nb)))
        self._adopt_wide_pose(tr, tb, cand, r.est, kp_px, kp_xn, kp_desc, free)
        self.wide_stats["chained"] += 1
        self.events.append({"event": "chained", "frame": rec.index, "keyframe": kf.id, "depth_pairs": r.n_shared,
                            "points": int(r.est.n_inliers), "scale_error": round(r.scale_error, 4)})
        return True

    def _count_found(self, before: np.ndarray, after: np.ndarray) -> None:
        """Found/visible counters of a KLT frame: the points tracked into it were visible, the survivors found."""
        m = self.map
        b = before[before >= 0]
        np.add.at(m.n_visible, b[m.alive[b]], 1)
        np.add.at(m.n_found, after[after >= 0], 1)

    def _cull_unfound_points(self) -> None:
        """Kill points found in too few of the frames they should have been seen in (ORB-SLAM's found ratio)."""
        wc, m = self.cfg["wide_baseline"], self.map
        n = m.n_points
        vis, found = m.n_visible[:n], m.n_found[:n]
        bad = m.alive[:n] & (vis >= int(wc["cull_min_visible"])) & (found < float(wc["cull_found_ratio"]) * vis)
        if bad.any():
            m.kill_points(np.flatnonzero(bad))
            self.wide_stats["culled_points"] += int(bad.sum())

    def _keyframe_tasks(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray, kf: KeyFrame) -> None:
        """Local mapping for a new keyframe (the ORB features are extracted here only)."""
        m, tr, fe, mc = self.map, self.tracks, self.fe, self.cfg["mapping"]
        self._orb_ahead(rec.index, gray)
        if self.scale_detector is not None:   # the final metric scale (vbm.slam.marker_scale.map_scale)
            self.kf_fiducials[kf.id] = self.scale_detector.detect(gray)
        if self.ba_worker is not None and self.ba_worker.pending is not None:
            # the previous keyframe's local BA lands now; this keyframe keeps its pose relative to it
            last = self.last_kf if self.last_kf is not None and self.last_kf.id in m.keyframes else None
            T_last_old = last.T_cw.copy() if last is not None else None
            self._collect_ba()
            if last is not None and last.id != kf.id:
                kf.T_cw = kf.T_cw @ pose_inverse(T_last_old) @ last.T_cw
                kf.T_cw = self._refit_to_map(kf.T_cw)
        kc = self.cfg["klt"]
        if kc["keyframe_refine"] and len(tr):
            with self.timer("klt"):
                for k in np.unique(tr.anchor_kf).tolist():
                    a = np.flatnonzero(tr.anchor_kf == k)
                    if k in self.anchor_images:
                        tr.px[a] = self.klt.refine(self.anchor_images[k], gray, tr.anchor_px[a], tr.px[a],
                                                   float(kc["keyframe_refine_max_px"]))
        with self.timer("mapping"):
            xn = fe.normalize(tr.px)
            mapped = tr.pid >= 0
            have = set(kf.pids.tolist())
            add = mapped & ~np.isin(tr.pid, list(have))
            m.add_observations(kf, tr.pid[add], xn[add])
            triangulate_candidates(m, tr, kf, fe.normalize(tr.px), fe.f, mc, fe.refraction)
        kp_px, kp_desc = self._orb(rec.index, gray)
        with self.timer("mapping"):
            self._cull_unfound_points()
            tr.keep((tr.pid < 0) | m.alive[np.maximum(tr.pid, 0)])
            kj, mpids = search_local_map(m, tr, kf, fe, kp_px, kp_desc, mc)
            used = np.zeros(len(kp_px), bool)
            used[kj] = True
            add_candidates(tr, kf, fe, bgr, kp_px, kp_desc, used, {**mc, **self.cfg["keyframes"]})
            # features for relocalisation / place recognition: the ORB keypoints, each with the
            # map point it shows where known (a guided match, or a tracked point within 2 px)
            kp_pid = np.full(len(kp_px), -1, np.int64)
            kp_pid[kj] = mpids
            tm = np.flatnonzero(tr.pid >= 0)
            if len(tm) and len(kp_px):
                d, j = cKDTree(tr.px[tm]).query(kp_px, k=1, distance_upper_bound=float(mc["attach_px"]))
                near = np.isfinite(d) & (kp_pid < 0)
                kp_pid[near] = tr.pid[tm[j[near]]]
            kf.kp_xn = fe.normalize(kp_px).astype(np.float32)   # for relocalisation / loops: float32 is ample
            kf.desc = kp_desc
            kf.kp_pid = kp_pid
            ow = self._orb_words
            self._index_keyframe(kf, kp_desc, ow[1] if ow is not None and ow[0] == rec.index else None)
        with self.timer("mapping"):
            protected = {self.atlas.segment_first_kf.get(kf.segment, -1), kf.id}
            if self.last_kf is not None:
                protected.add(self.last_kf.id)
            for k, parent, T_k_parent in cull_keyframes(m, kf, protected, mc):
                self.atlas.keyframe_removed(k, parent, T_k_parent)
                self.voc.remove(k)
        for j in self.atlas.retry_bridges(self.fe.f):
            self._follow(j)
        self._close_loops(kf)
        if self.ba_worker is not None:
            with self.timer("local_ba"):
                pb = local_ba_problem(m, kf, fe, mc)
                if pb is not None:
                    self.ba_worker.submit(pb)
        else:
            with self.timer("local_ba"):
                r = local_bundle_adjustment(m, kf, fe, mc)
                if r is not None:
                    self.ba_stats["local"] += 1
                    self.ba_stats["local_outliers"] += r.n_outliers
            # tracks of points that BA rejected (dead, or no longer observed here) are dropped
            seen = np.isin(tr.pid, kf.pids)
            tr.keep((tr.pid < 0) | (m.alive[np.maximum(tr.pid, 0)] & seen))
        self.T_cw = kf.T_cw.copy()
        self.last_kf = kf
        # anchors: "last" re-anchors every track here; "first" keeps a track's first keyframe while
        # its image is among the ``keyframe_refine_images`` most recent ones
        self.anchor_images[kf.id] = gray
        while len(self.anchor_images) > int(kc["keyframe_refine_images"]):
            self.anchor_images.pop(next(iter(self.anchor_images)))
        if kc["keyframe_refine_from"] == "last":
            reanchor = np.ones(len(tr), bool)
        else:
            reanchor = ~np.isin(tr.anchor_kf, list(self.anchor_images))   # new tracks (−1) included
        tr.anchor_px[reanchor] = tr.px[reanchor]
        tr.anchor_kf[reanchor] = kf.id
        self.frames_since_kf = 0
        self.n_ref = int((tr.pid >= 0).sum())
        rec.keyframe = True
        rec.ref_kf = kf.id
        rec.T_c_ref = np.eye(4)
        rec.ref_scale = self.atlas.kf_scale.get(kf.id, 1.0)

    def _refit_to_map(self, T_cw: np.ndarray) -> np.ndarray:
        """This keyframe's pose against the map points its tracks see, once a local BA landed
        (``refit_pose``)."""
        tr, m = self.tracks, self.map
        mapped = (tr.pid >= 0) & m.alive[np.maximum(tr.pid, 0)]
        return refit_pose(T_cw, m.xyz[tr.pid[mapped]], self.fe.normalize(tr.px[mapped]), self.fe.f,
                          self.cfg["tracking"], self.fe.refraction)

    def _collect_ba(self) -> None:
        """Apply the pending local BA from the worker (always at a keyframe: deterministic)."""
        if self.ba_worker is None or self.ba_worker.pending is None:
            return
        with self.timer("local_ba_wait"):
            try:
                got = self.ba_worker.collect()
            except (RuntimeError, OSError, EOFError) as err:
                # the worker is gone (killed, out of memory): carry on with BA in this process
                self.events.append({"event": "ba_worker_failed", "error": str(err)})
                self.ba_worker = None
                return
        if got is None:
            return
        with self.timer("local_ba"):
            r = apply_solution(self.map, got[0], got[1], float(self.cfg["mapping"]["ba_outlier_px"]),
                               self.fe.refraction)
        self.ba_stats["local"] += 1
        self.ba_stats["local_outliers"] += r.n_outliers
        tr = self.tracks
        tr.keep((tr.pid < 0) | self.map.alive[np.maximum(tr.pid, 0)])

    # -- loops and merges ----------------------------------------------------------------
    def _close_loops(self, kf: KeyFrame) -> None:
        """Detect a loop (or an older segment) at this keyframe; correct, fuse and run global BA."""
        lc = self.cfg["loop_closing"]
        m = self.map
        if not lc["enabled"] or not self.voc.ready or kf.id not in self.voc.vectors or kf.id not in m.keyframes:
            return
        if kf.id - self.last_loop_kf < int(lc["min_keyframes_between_loops"]):
            return
        with self.timer("loop_closing"):
            for c in detect_candidates(m, self.voc, kf, lc):
                cand = m.keyframes[c]
                self.atlas.count("tracking", "candidates" if cand.segment == kf.segment else "other-map candidates")
                loop = verify(m, kf, cand, self.fe.f, lc, seed=int(self.cfg["seed"]) + kf.id,
                              why=self.atlas.checks["tracking"])
                if loop is None:
                    continue
                merged = cand.segment != kf.segment
                remap, now_in = self.atlas.close_loop(kf, c, loop, lc)
                if now_in is not None:
                    self.segment = now_in
                # tracks follow fused points
                tr = self.tracks
                if len(tr):
                    tr.pid = np.array([remap.get(p, p) for p in tr.pid.tolist()], np.int64)
                    tr.keep((tr.pid < 0) | m.alive[np.maximum(tr.pid, 0)])
                self.global_ba(kf.segment, int(lc["ba_iterations"]), around=[kf.id, c])
                self.T_cw = kf.T_cw.copy()
                self.velocity = None
                self.last_loop_kf = kf.id
                self.events.append({"event": "segment_merged" if merged else "loop_closed", "frame": kf.frame,
                                    "keyframe": kf.id, "loop_keyframe": c, "inliers": loop.n_inliers,
                                    "scale": float(np.cbrt(np.linalg.det(loop.S[:3, :3]))),
                                    "translation": float(np.linalg.norm(loop.S[:3, 3]))})
                break

    def global_ba(self, segment: int, iterations: int, around: list[int] | None = None) -> None:
        """BA of a segment's keyframes, fixing its first; large maps in windows of bounded size.

        A map with more than ``global_ba.max_keyframes`` keyframes is adjusted in windows of that
        many (keyframes outside a window that see its points enter as constants), so the memory
        and time of one solve stay bounded however long the dive: after a loop, the keyframes
        nearest in time to the loop's two ends (``around``); at the end, overlapping windows
        over the whole segment.
        """
        cam = self.fe.camera
        gcfg = self.cfg["global_ba"]
        kfs = sorted(k for k, x in self.map.keyframes.items() if x.segment == segment)
        first = self.atlas.segment_first_kf.get(segment, min(kfs))
        if first not in self.map.keyframes:
            first = min(kfs)
        n_max = max(2, int(gcfg["max_keyframes"]))
        if len(kfs) <= n_max:
            windows = [kfs]
        elif around:
            per = n_max // len(around)
            arr = np.array(kfs)
            sel: set[int] = set()
            for a in around:
                c = int(np.searchsorted(arr, a))
                lo = max(0, min(c - per // 2, len(arr) - per))
                sel.update(arr[lo:lo + per].tolist())
            windows = [sorted(sel)]
        else:
            # overlapping windows, swept forth and back (block coordinate descent: each sweep
            # lets a correction travel past the constants at a window's edges)
            step = max(1, n_max // 2)
            sweep = [kfs[i:i + n_max] for i in range(0, max(1, len(kfs) - n_max + step), step)]
            windows = []
            for k in range(max(1, int(gcfg["window_sweeps"]))):
                windows += sweep if k % 2 == 0 else sweep[::-1]
        gauges = self.atlas.gauges(segment, first, int(gcfg["connect_min_shared"]))
        with self.timer("global_ba"):
            for win in windows:
                r = bundle_adjust(self.map, win, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                                  huber_px=float(gcfg["huber_px"]), max_iterations=iterations,
                                  outlier_px=float(gcfg["outlier_px"]),
                                  fixed_kfs=[first] + [k for k in gauges[1:] if k in win],
                                  min_fixed=1,
                                  refraction=self.fe.refraction)
                if r is not None:
                    self.ba_stats["global"] += 1

    def _index_keyframe(self, kf: KeyFrame, desc: np.ndarray, words: np.ndarray | None = None) -> None:
        """Add the keyframe to place recognition (``words``: its descriptors' ``Vocabulary.quantize``, if known);
        the first keyframes' descriptors train the vocabulary until it is full."""
        if not self.voc.ready:
            self.voc.train(desc)
            self._unindexed.append(kf.id)
            if not self.voc.ready:
                return
            for k in self._unindexed:
                if k in self.map.keyframes:
                    self.voc.add(k, self.map.keyframes[k].desc)
            self._unindexed = []
            return
        self.voc.add(kf.id, desc, words)

    # -- lost / relocalisation -----------------------------------------------------------
    def _become_lost(self, rec: FrameRecord) -> None:
        rec.state = "lost"
        self.mode = "lost"
        self.lost_since = rec.index
        self.lost_since_t = rec.timestamp
        self.lost_frames = 0
        self.tracks = Tracks()
        self.velocity = None
        self.events.append({"event": "lost", "frame": rec.index, "segment": self.segment})

    def _lost_step(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray) -> None:
        rc = self.cfg["relocalization"]
        rec.state = "lost"
        self.n_lost_frames += 1
        # counted in frames processed, not video frames: with --stride or stills each one counts
        self.lost_frames += 1
        since = self.lost_frames
        if self._try_relocalize(rec, gray, bgr, since):
            return
        if self._lost_prev is not None and bool(self.cfg["wide_baseline"]["enabled"]) and \
                rec.timestamp - self._lost_prev[0].timestamp >= float(self.cfg["keyframes"]["min_gap_s"]):
            # low-rate input (frames far apart in time): waiting for relocalisation loses a frame a
            # second; the previous lost frame and this one may start a new map at once
            if self._restart_from(self._lost_prev, rec, gray, bgr):
                return
        if since >= int(rc["new_map_after_frames"]) or rec.timestamp - self.lost_since_t >= float(rc["new_map_after_s"]):
            # relocalisation keeps failing: start a new map segment from here
            self.segment = self.atlas.new_segment()
            self.mode = "init"
            self._init = None
            self.tracks = Tracks()
            self.events.append({"event": "new_segment", "frame": rec.index, "segment": self.segment})
            self._start_reference(rec, gray, bgr)
            rec.state = "initializing"
            rec.segment = self.segment

    def _try_relocalize(self, rec: FrameRecord, gray: np.ndarray, bgr: np.ndarray, since: int) -> bool:
        """Relocalise a lost frame (every ``relocalization.every_n_frames``-th): True when it was placed."""
        rc = self.cfg["relocalization"]
        r = None
        if (since - 1) % max(1, int(rc["every_n_frames"])) == 0:    # from the first lost frame on
            kp_px, kp_desc = self._orb(rec.index, gray, wide=bool(self.cfg["wide_baseline"]["enabled"]))
            r = self._relocalize_wide(rec, kp_px, kp_desc)
            if r is None:
                # every map of the atlas is searched: the place may be one an older map has seen
                r = relocalize(self.map, self.voc, self.fe, kp_px, kp_desc, rc, self.cfg["tracking"])
            if r is not None:
                if self._bridging:       # the new map begun at the loss is not needed: back to the old one
                    self.atlas.release_segment(self.segment)
                    self._init, self._bridging = None, False
                self.segment = self.map.keyframes[r.kf_id].segment
                self.T_cw = r.T_cw
                self.velocity = None
                self.tracks = Tracks()
                xk = self.fe.normalize(kp_px[r.kp_idx])
                self.tracks.append(kp_px[r.kp_idx], r.pids, r.kf_id, xk, kp_desc[r.kp_idx],
                                   self.map.color[r.pids])
                self.mode = "tracking"
                rec.state = "relocalized"
                rec.inliers = float(r.n_inliers)
                self.events.append({"event": "relocalized", "frame": rec.index, "keyframe": r.kf_id,
                                    "inliers": r.n_inliers, "lost_frames": since, "segment": self.segment})
                kf = self.map.new_keyframe(rec.index, rec.timestamp, self.T_cw, self.segment)
                self._keyframe_tasks(rec, gray, bgr, kf)
                return True
        return False

    def _restart_from(self, prev: tuple[FrameRecord, np.ndarray, np.ndarray] | None, rec: FrameRecord,
                      gray: np.ndarray, bgr: np.ndarray, bridge: dict[str, Any] | None = None) -> bool:
        """A new map from the previous frame ``prev`` (record, grey, colour) and this one.

        Tried when descriptor tracking failed on this frame (``prev`` the last posed frame), and
        on lost frames of low-rate input (``prev`` the last lost frame, see ``_lost_step``).

        At low frame rates (stills, ``--stride``) a frame can share no points with the map seen
        two frames before it (a 1 fps survey at 1.2 m altitude moves half the view per frame), so
        no pose is possible in the current map; the pair (last frame, this frame) still has the
        overlap for two-view initialisation. The new map is a segment of the atlas of its own,
        merged later when place recognition finds the overlap, or at once by the shared frame
        when ``prev`` was posed in the old map (``bridge``, see ``_bridge_new_map``). False, and
        nothing changed, when the pair does not initialise.
        """
        if prev is None or prev[0].index == rec.index:
            return False
        keep = (self.segment, self.mode, self._init, self.tracks)
        self.segment = self.atlas.new_segment()
        self._start_reference(prev[0], prev[1], prev[2], n_rec=len(self.records) - 1)
        self.mode = "init"
        self._init["age"] = 1
        self._init["restart"] = True
        if bridge is not None:
            self._init["bridge"] = bridge
        rec.segment = self.segment
        with self.timer("initialize"):
            ok = self._init_by_descriptors(rec, gray, bgr)
        if not ok:
            self.atlas.release_segment(self.segment)
            self.segment, self.mode, self._init, self.tracks = keep
            rec.segment = self.segment
            return False
        self.events.append({"event": "new_segment", "frame": rec.index, "segment": self.segment,
                            "from_frame": prev[0].index, "reason": "lost at a wide baseline"})
        return True

    def _bridge_info(self, prev: tuple[FrameRecord, np.ndarray, np.ndarray] | None) -> dict[str, Any] | None:
        """What a new map begun at the last posed frame ``prev`` needs to be merged by it later
        (``Atlas.start_bridge``): the old map, its keyframe and the frame's pose relative to it;
        None when ``prev`` is not the last frame posed in the map being tracked."""
        m = self.map
        if not bool(self.cfg["relocalization"]["bridge"]["enabled"]) or prev is None or self.last_kf is None \
                or self.last_kf.id not in m.keyframes or self.T_cw is None or prev[0].segment != self.segment:
            return None
        return {"segment": self.segment, "frame": prev[0].index, "kf": self.last_kf.id,
                "T_c_kf": self.T_cw @ pose_inverse(self.last_kf.T_cw),
                "kf_scale": self.atlas.kf_scale.get(self.last_kf.id, 1.0),
                "speed": self._speeds}

    def _bridge_new_map(self, prev: tuple[FrameRecord, np.ndarray, np.ndarray] | None, rec: FrameRecord,
                        gray: np.ndarray, bgr: np.ndarray) -> None:
        """Lost at video rate: a new map starts at once, its reference the last posed frame ``prev``.

        In poor water (turbidity, haze) tracking fails when too few points are followed, not
        because the camera left the map; waiting ``relocalization.new_map_after_frames`` for a
        relocalisation that descriptors cannot give there throws those frames away. ORB-SLAM3
        (monocular) also starts a new map as soon as relocalisation fails. Because the new map's
        first keyframe is a frame the old map posed, the two maps share a camera: once the new
        map initialises it is merged by that frame's pose and the depth ratio of the two maps'
        points seen in it (``_merge_bridge``), with no descriptor matching between the maps.
        Low-rate input keeps its own path (``_lost_step``): there a frame is far from the last.
        """
        bridge = self._bridge_info(prev)
        if bridge is None or rec.timestamp - prev[0].timestamp >= float(self.cfg["keyframes"]["min_gap_s"]):
            return
        self.segment = self.atlas.new_segment()
        self.mode = "init"
        self.tracks = Tracks()
        self.events.append({"event": "new_segment", "frame": rec.index, "segment": self.segment,
                            "from_frame": prev[0].index, "reason": "lost: a new map from the last posed frame"})
        self._start_reference(prev[0], prev[1], prev[2], n_rec=len(self.records) - 1)
        self._init["bridge"] = bridge
        self._init["age"] = 0
        self._bridging = True
        rec.segment = self.segment
        with self.timer("initialize"):
            self._init_step(rec, gray, bgr)

    def _follow(self, j: Joined | None) -> None:
        """A merge moved the map being tracked (``j.moved``) into another's frame: track in that one,
        the velocity rescaled with the moved map and the pose the last keyframe's (moved with it)."""
        if j is None or self.segment != j.moved:
            return
        self.segment = j.into
        if self.velocity is not None:   # the tracked map was rescaled
            self.velocity = self.velocity.copy()
            self.velocity[:3, 3] *= j.scale
        self._speeds = tuple(None if v is None else v * j.scale for v in self._speeds)
        if self.T_cw is not None and self.last_kf is not None and self.last_kf.id in self.map.keyframes:
            self.T_cw = self.last_kf.T_cw.copy()

    def _relocalize_wide(self, rec: FrameRecord, kp_px: np.ndarray, kp_desc: np.ndarray) -> Relocalization | None:
        """Relocalisation against the local map where tracking was lost (all its points, not one keyframe's)."""
        wc, rc, m = self.cfg["wide_baseline"], self.cfg["relocalization"], self.map
        if not bool(wc["enabled"]) or self.last_kf is None or self.last_kf.id not in m.keyframes or self.T_cw is None:
            return None
        lp = m.local_points(local_window(m, self.last_kf.id, int(wc["window"])))
        r = track_wide(m, self.fe, kp_px, kp_desc, lp, self.T_cw, {**wc, "min_inliers": int(rc["min_inliers"])},
                       self.cfg["tracking"], seed=int(self.cfg["seed"]) + rec.index)
        if r is None:
            return None
        self.wide_stats["relocalized"] += 1
        return Relocalization(r.est.T_cw, r.kp_idx, r.pids, self.last_kf.id, r.est.n_inliers)

    # -- the end -------------------------------------------------------------------------
    def finish(self, global_ba: bool = True) -> None:
        """Merge the maps that overlap, then a final global BA per map, fixing each one's first keyframe."""
        self._collect_ba()
        if self._orb_pool is not None:
            self._orb_pool.shutdown(wait=True)
            self._orb_pool, self._orb_pending = None, None
        self.klt.close()
        for j in self.atlas.retry_bridges(self.fe.f, final=True):
            self._follow(j)
        lc = self.cfg["loop_closing"]
        if lc["enabled"] and bool(lc["final_merge"]):
            def adjust(segment: int, around: list[int]) -> None:
                self.global_ba(segment, int(lc["ba_iterations"]), around=around)

            with self.timer("final_merge"):
                while self.atlas.merge_one_pair(self.voc, self.fe.f, adjust):
                    pass
        self._fuse_twins()
        if not global_ba:
            return
        for seg in self.atlas.segments():
            self.global_ba(seg, int(self.cfg["global_ba"]["iterations"]))

    def _fuse_twins(self) -> None:
        """One keyframe per frame: the twins a shared-frame merge left (``vbm.slam.twin_keyframes``)
        are fused; the dropped one follows the kept one like a culled keyframe. A dropped twin that
        was a joined part's gauge in global BA hands it to its most covisible keyframe (of its own
        part); ``Atlas.gauges`` releases it once points connect the parts (the fused ones, and the
        kept twin now seeing both parts' points)."""
        from vbm.slam.twin_keyframes import find_twins, fuse_twin

        tc = self.cfg["twin_keyframes"]
        if not bool(tc["enabled"]):
            return
        m = self.map
        firsts = {self.atlas.segment_first_kf.get(s) for s in self.atlas.segments()}
        for a, b in find_twins(m):
            if a not in m.keyframes or b not in m.keyframes:
                continue
            keep, drop = (b, a) if a not in firsts and b in firsts else (a, b)
            seg = m.keyframes[keep].segment
            neighbours = [k for k in m.covisible(drop) if k != keep]
            r = fuse_twin(m, m.keyframes[keep], m.keyframes[drop], self.fe.f, tc)
            gauges = self.atlas.gauge_kfs.get(seg, [])
            if drop in gauges:      # its part's gauge passes to that part's keyframe nearest to it
                gauges[gauges.index(drop)] = neighbours[0] if neighbours else keep
            T_drop_keep = m.keyframes[drop].T_cw @ np.linalg.inv(m.keyframes[keep].T_cw)
            if drop in self.kf_fiducials and keep not in self.kf_fiducials:
                self.kf_fiducials[keep] = self.kf_fiducials[drop]
            self.kf_fiducials.pop(drop, None)
            m.remove_keyframe(drop)
            self.atlas.keyframe_removed(drop, keep, T_drop_keep)
            self.voc.remove(drop)
            self.twins.append(r)

    def set_final_marker_scale(self) -> list[dict[str, Any]]:
        """--scale-markers, after tracking: each metric map's scale set again from every keyframe
        that saw a fiducial (many views, long baselines; the initialisation pair had a short
        one); returns what was done, for run.json."""
        from vbm.slam.marker_scale import map_scale

        m, out = self.map, []
        metric = {e["segment"] for e in self.scale_events if not e.get("without_markers")}
        for seg in sorted({kf.segment for kf in m.keyframes.values()}):
            views = [(m.keyframes[k].T_cw, o) for k, o in self.kf_fiducials.items()
                     if k in m.keyframes and m.keyframes[k].segment == seg and len(o.groups)]
            found = map_scale(views, self.fe.normalize) if (seg in metric or self.merged_metric(seg, metric)) else None
            if found is None:
                continue
            self.atlas.rescale(seg, found.metres_per_unit)
            out.append({"map": int(seg), "keyframes_with_fiducials": len(views),
                        "correction": found.metres_per_unit, **{k: v for k, v in found.to_dict().items()
                                                               if k != "metres_per_unit"}})
        return out

    def merged_metric(self, seg: int, metric: set[int]) -> bool:
        """Whether a metric map was merged into map ``seg`` (so ``seg`` holds metric keyframes)."""
        return any(self.atlas.merged.get(s) == seg for s in metric)

    def keyframe_pose(self, k: int) -> tuple[np.ndarray, int, float] | None:
        """(world→camera pose, segment, accumulated scale) of keyframe ``k`` (see ``Atlas.keyframe_pose``)."""
        return self.atlas.keyframe_pose(k)
