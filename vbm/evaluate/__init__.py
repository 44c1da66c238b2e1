"""Trajectory and map evaluation against ground truth: association, Sim(3) alignment, APE/RPE, map error, report.

Entry point: :func:`evaluate` (what ``vbm evaluate`` calls). The building blocks work on
arrays and are exact to evo's definitions: :mod:`.association`, :mod:`.alignment`, :mod:`.metrics`.
"""
from vbm.evaluate.core import EvaluationResult, evaluate

__all__ = ["evaluate", "EvaluationResult"]
