"""Stereo RT-3DP: Projection-based Matching with a genetic algorithm at video rate (seed 000).

``track_stereo(left, right, rig, config, out_dir, ...)`` runs it on a stereo video pair and
writes the run folder. Parts: ``rig_frame`` (the paper's rig-centre frame Σ_H), ``search_model``
(the evaluation-point grid, eq. 6), ``fitness`` (eq. 1–3 in numba, whole population per call;
the per-point stereo depth sweep), ``ga`` (the real-coded 1-step GA), ``tracker`` (the loop,
model updates and the pose chain of eq. 4–5), ``maps`` (eq. 6–7 mosaic, dense mosaic, 3D map),
``outputs`` (the run folder), ``synthetic`` (exact plane renderings for tests and benchmarks).

Frames: the GA and rig_trajectory.csv use Σ_H (origin between the projection centres, z along
the bisector of the optical axes); trajectory.csv/.tum and map.ply use the left camera with
world = the first left-camera frame: T_wc = T_LH · ᵂT_H · T_HL.
"""
from vbm.stereo.tracker import RT3DPTracker, StereoResult, chain_poses, rig_to_left, track_stereo

__all__ = ["track_stereo", "StereoResult", "RT3DPTracker", "chain_poses", "rig_to_left"]
