"""vbm — underwater vision-based mapping.

A library: calibrate (refraction-aware), track (monocular feature SLAM, stereo RT-3DP),
markers (fiducial ground truth), evaluate (Sim(3) alignment, APE/RPE, map accuracy),
simulate (physically based underwater datasets). The command line lives in ``cli/``.
"""
import warnings as _warnings

__version__ = "0.1.0"

# numba probes its TBB threading layer first and warns when the installed TBB is too old,
# then falls back to OpenMP/workqueue by itself: the warning is noise to a vbm user.
_warnings.filterwarnings("ignore", message=r".*TBB threading layer.*")
