"""Monocular feature SLAM (ORB-SLAM2's split): ``track_video`` runs it on a video and writes the run folder.

Modules: ``run`` (``track_video``: source, mask, the run folder), ``frontend`` (enhancement,
mask, bucketed ORB, undistortion), ``initializer`` (two-view H/E), ``map`` (keyframes, points,
covisibility), ``tracking`` (prediction, KLT by projection, PnP, keyframe decision),
``local_mapping`` (triangulation, guided search, local BA, culling), ``wide_baseline`` (ORB
descriptor tracking when KLT cannot follow), ``optimizer`` (pycolmap BA),
``bow`` / ``relocalizer`` / ``loop_closing`` (place recognition, relocalisation, loop
correction), ``atlas`` (map segments, their merges, keyframe poses through removals),
``system`` (the loop over frames).
"""
from vbm.slam.run import TrackResult, default_config, peak_rss_mb, track_video

__all__ = ["track_video", "TrackResult", "default_config", "peak_rss_mb"]
