"""vbm — underwater vision-based mapping.

A library: calibrate (refraction-aware), track (monocular feature SLAM, stereo RT-3DP),
markers (fiducial ground truth), evaluate (Sim(3) alignment, APE/RPE, map accuracy),
simulate (physically based underwater datasets). The command line lives in ``cli/``.
"""
__version__ = "0.1.0"
