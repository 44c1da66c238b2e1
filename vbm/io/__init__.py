"""File formats of vbm: atomic writes, camera files, trajectories, PLY point clouds, video frames.

Import the sub-modules directly (``from vbm.io.trajectory import read_tum``); this package
keeps its ``__init__`` empty so that importing one format does not pull in Open3D or cv2.
"""
