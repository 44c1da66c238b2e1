"""Stereo RT-3DP: Projection-based Matching with a genetic algorithm at video rate (seed 000).

``track_stereo(left, right, rig, config, out_dir, ...)`` runs it on a stereo video pair and
writes the run folder; the parts are ``search_model``, ``fitness`` (numba), ``ga``, ``tracker``
(pose chain, eq. 4–5) and ``maps`` (eq. 6–7).
"""
from vbm.stereo.tracker import RT3DPTracker, StereoResult, chain_poses, rig_to_left, track_stereo

__all__ = ["track_stereo", "StereoResult", "RT3DPTracker", "chain_poses", "rig_to_left"]
