"""Partial boards (issue 13 item 3): a hand over the board or the image border leave a board no
detector returns whole; vbm grows it from a verified grid along its lattice, and every corner it
uses must be a true corner, numbered consistently with the board (one lattice map per view)."""
from __future__ import annotations

import numpy as np
import pytest

from vbm.calibrate import make_board
from vbm.calibrate.search import detector_for
from vbm.calibrate.synthetic import render_canvas, taped_board_canvas
from vbm.camera import camera_from_dict
from vbm.config import load_config
from vbm.geometry.lie import so3_exp

TRUE = {"model": "opencv", "width": 720, "height": 540, "fx": 560.0, "fy": 560.0, "cx": 361.0, "cy": 268.0,
        "k1": -0.35, "k2": 0.12, "p1": 0.0, "p2": 0.0, "k3": -0.015}


def _check_numbering(view, truth: np.ndarray, board) -> None:
    """Every corner within 1 px of a true corner, and board ids → true lattice one of the 8
    symmetries of the lattice plus an integer shift (a consistent numbering)."""
    d = np.linalg.norm(view.corners[:, None] - truth[None], axis=2)
    k = d.argmin(axis=1)
    assert d[np.arange(len(k)), k].max() < 1.0
    got = np.column_stack([view.ids // board.cols, view.ids % board.cols]).astype(float)
    true = np.column_stack([k // board.cols, k % board.cols]).astype(float)
    A = np.column_stack([got, np.ones(len(got))])
    M, *_ = np.linalg.lstsq(A, true, rcond=None)
    assert np.abs(A @ M - true).max() < 1e-6
    L = M[:2]
    assert np.allclose(np.abs(L), np.round(np.abs(L))) and abs(abs(np.linalg.det(L)) - 1) < 1e-9


@pytest.mark.parametrize("case", ["hand", "border"])
def test_partial_board_grown_and_numbered(case: str) -> None:
    cam = camera_from_dict(TRUE)
    board = make_board("8x6", "30mm")
    # a print with a half-square white margin on a dark plate (tape strips in step with the squares
    # mimic more rows: growth then refuses the view, tests/test_calibrate_hard.py)
    canvas, origin = taped_board_canvas(board, margin_squares=0.5, tape=30)
    s = 40                                            # canvas px per square
    if case == "hand":                                # fingers over the lower right squares
        x0, y0 = int(origin[0] + 4.6 * s), int(origin[1] + 3.4 * s)
        for f in range(4):
            canvas[y0 + f * 14:y0 + f * 14 + 10, x0:] = 120
    R = so3_exp(np.array([0.35, -0.25, 0.0])) @ so3_exp(np.array([0.0, 0.0, 0.4]))
    centre = board.object_points().mean(axis=0)
    t = np.array([0.0, 0.02, 0.5]) - R @ centre
    if case == "border":
        t = t + np.array([-0.3, 0.0, 0.0])            # the right part of the board leaves the image
    from vbm.calibrate.synthetic import cv_rodrigues
    img = render_canvas(cam, canvas, origin, s / 0.03, cv_rodrigues(R), t, rng=np.random.default_rng(2))
    q, ok = cam.project(board.object_points() @ R.T + t)
    inside = ok & cam.in_image(q, 3.0)
    det = detector_for(board, load_config("calibrate"), True)
    out = det.search(img, case)
    assert out.status == "found", out.tried
    _check_numbering(out.view, q, board)
    visible = int(inside.sum()) if case == "border" else 48 - 8
    assert len(out.view.ids) >= visible - 6, (len(out.view.ids), visible, out.tried)
