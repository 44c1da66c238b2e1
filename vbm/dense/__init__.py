"""Dense mapping (``vbm map``): keyframe depth, TSDF fusion, mesh, orthomosaic, DEM, rugosity."""
from vbm.dense.build import MapResult, build_map

__all__ = ["MapResult", "build_map"]
