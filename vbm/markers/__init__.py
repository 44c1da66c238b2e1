"""Fiducial-marker ground truth: camera poses per frame from ArUco / AprilTag / ChArUco targets.

Entry point: :func:`estimate_marker_poses` (what ``vbm markers`` calls) returns the markers.csv
table; :mod:`.layout` reads ``markers_layout.yaml``, :mod:`.detection` finds the fiducials,
:mod:`.pose` turns their corners into a camera pose through any camera model.
"""
from vbm.markers.core import estimate_marker_poses

__all__ = ["estimate_marker_poses"]
