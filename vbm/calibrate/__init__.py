"""Camera and stereo-rig calibration from board images, in air or under water.

Entry point::

    calibrate(inputs, board, model="auto", *, fix_aspect_ratio=False, in_air=None, water=None,
              glass=None, glass_thickness=None, right=None, in_air_right=None, output=None,
              report_dir=None, config=None, progress=None) -> CalibrationResult

- ``inputs``: image files, folders, globs or videos (see ``frames.expand_inputs``).
- ``board``: a ``Board`` (``board.make_board("9x6", "25mm")``), a board dict or a board.yaml path.
- ``model``: ``auto`` (chosen by leave-images-out held-out error, ``model_choice``), ``pinhole``,
  ``opencv``, ``rational``, ``fisheye`` or ``flatport``.
- ``in_air``: images of the same lens out of the water; with ``flatport`` they fix the lens
  intrinsics and only the housing (and board poses) is fitted from ``inputs``.
- ``water``/``glass``: a preset name (``fresh``/``sea``, ``acrylic``/``glass``) or an index;
  ``glass_thickness`` in metres. Any of these, or ``in_air``, marks the images as under water,
  so ``auto`` also tries ``flatport``.
- ``right``: the right camera's inputs, paired with ``inputs`` by position (or video frame);
  the result then holds a ``StereoRig`` and ``output`` is written as rig.yaml; ``in_air_right``
  are the right camera's in-air images (required with ``right`` and ``in_air``).
- ``output``: camera.yaml (or rig.yaml) written atomically with a ``calibration:`` block;
  ``report_dir``: the report folder (``report.write_report``).
- ``config``: overrides merged over ``configs/calibrate.yaml``.
- ``progress(message)``: optional callback for long steps.

Raises ``InputError`` (unreadable inputs), ``DataError`` (no board found, too few views) and
``ConfigError`` (a wrong option value).
"""
from __future__ import annotations

from typing import Any

# The names are loaded on first use (PEP 562): the board-search worker processes import
# vbm.calibrate.detection, which runs this file, and need none of the fitting, report (pandas,
# matplotlib) or camera (numba) modules: importing them cost each worker ~3 s CPU.
_WHERE = {"calibrate": "pipeline", "CalibrationResult": "result", "Fitter": "pipeline", "MODELS": "pipeline",
          "Board": "board", "make_board": "board", "board_from_dict": "board", "expand_inputs": "frames"}

__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib
        return getattr(importlib.import_module(f"vbm.calibrate.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'vbm.calibrate' has no attribute '{name}'")
