"""Stills mode: low-rate input that frame-to-frame tracking poses too little of, registered by SfM.

Photo-mode stills 0.5-2 s apart over a tiled pool floor under moving caustics are the case this
is for: the light nets change completely between stills, so ORB corners (mostly the light's) match
at chance and KLT cannot follow; tracking leaves such a sequence in 2-7-frame maps (README,
2026-12-18 (pool)). SIFT on the illumination-normalised image (``Frontend.normalise_illumination``:
the grey image over its local mean) matches the floor itself (81-99 % right on the pool proxy).
Each still is matched to the ``neighbours`` stills after it in time (a diver's stills overlap
with several of their successors), every pair geometrically verified
(``pycolmap.estimate_calibrated_two_view_geometry``: essential / homography RANSAC with the
camera known), and the stills are registered by COLMAP's incremental mapper (pycolmap: PnP of each
next image against the model's tracks, triangulation, local and global BA, retriangulation) with
the tracking camera's intrinsics fixed. Each reconstruction becomes a segment of the run, the
largest segment 0 (as the atlas's maps).

Three checks keep wrong geometry out, because a wrong map is worse than a frame without a pose: a
pair counts only in a configuration the known camera explains (``verify_pair``: chance matches of
repetitive tiles fit only a fundamental matrix); the stills where a model's scale collapsed (closer
to the floor and nearer each other by the same large factor) are cut out of it, or the model is
refused where that is most of it (``repair_collapse``); and of two models that contradict each
other on stills both registered, the one explaining fewer of their verified matches is refused
(``refuse_conflicting_models``). Models that verified matches link are then joined
(``merge_all``: a Sim(3) from their 3D-3D matches, then COLMAP's track merging and global BA),
where the joint model still agrees with both parts.

It runs only after tracking, on recorded input whose frame rate is at most ``max_rate_hz`` and of
which tracking's main map posed less than ``min_main_fraction`` (``wanted``), and its result is
kept only if it poses more frames than tracking over all maps and its largest model is no smaller
than tracking's main map (``choose``): on video, and on a low-rate sequence tracking handles (the
1 fps reef survey: every frame posed, in one map or several), nothing changes. run.json's ``stills`` says whether it ran, why, and what it gave.

Where the user gave the scale (``--altitude``, ``--scale-markers``) the models kept are made
metric as tracking's maps are (``scale``), and run.json's ``scale`` says how.

The package, one job a module: ``features`` (each still's SIFT, kept compactly for the whole dive;
the bag of words of the loop candidates), ``matching`` (which pairs, their matches and
verification, the COLMAP database), ``mapping`` (pycolmap's incremental mapper), ``checks`` (scale
collapse, conflicting models), ``merge`` (joining models), ``scale`` (metres), and ``mode`` (whether the stills mode runs, whether its
result is kept, and the run folder's data from it).
"""
