"""Physically based synthetic underwater datasets with exact ground truth (``vbm simulate``).

``generate_dataset(scenario, out_dir, seed=0, frames=None)`` renders a scenario of
``configs/simulate/`` (basin, seafloor, survey) into a dataset folder: video(s), exact
camera poses, the true camera/rig, calibration images, the marker layout and the true mesh.
"""
from vbm.simulate.dataset import generate_dataset, load_scenario

__all__ = ["generate_dataset", "load_scenario"]
