"""Monocular feature SLAM (ORB-SLAM2's split): ``track_video`` runs it on a video and writes the run folder.

Modules: ``run`` (``track_video``: source, mask, the run folder), ``frontend`` (enhancement,
mask, bucketed ORB, undistortion), ``initializer`` (two-view H/E), ``map`` (keyframes, points,
covisibility), ``tracking`` (prediction, KLT by projection, PnP, keyframe decision),
``local_mapping`` (triangulation, guided search, local BA, culling), ``wide_baseline`` (ORB
descriptor tracking when KLT cannot follow), ``optimizer`` (pycolmap BA),
``bow`` / ``relocalizer`` / ``loop_closing`` (place recognition, relocalisation, loop
correction), ``atlas`` (map segments, their merges, keyframe poses through removals),
``system`` (the loop over frames).

The names below come from ``run`` on first use, not on ``import vbm.slam``: the local-BA child
process (``optimizer.BAWorker``) imports ``vbm.slam.optimizer`` alone, and the tracker's modules
(the camera models' numba kernels among them) cost it ~0.25 s of CPU at every run's start.
"""
from typing import Any

__all__ = ["track_video", "TrackResult", "default_config", "peak_rss_mb"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from vbm.slam import run
        return getattr(run, name)
    raise AttributeError(f"module 'vbm.slam' has no attribute {name!r}")
