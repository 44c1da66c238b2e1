"""Hard real-footage cases of `vbm calibrate`: a board taped to a dark plate, where SB with
CALIB_CB_LARGER grows hallucinated rows along the tape strips and the plate's edge."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vbm.calibrate import calibrate, make_board
from vbm.calibrate.synthetic import random_board_poses, render_canvas, taped_board_canvas
from vbm.camera import camera_from_dict

TRUE = {"model": "opencv", "width": 720, "height": 540, "fx": 560.0, "fy": 560.0, "cx": 361.0, "cy": 268.0,
        "k1": -0.35, "k2": 0.12, "p1": 0.0, "p2": 0.0, "k3": -0.015}


@pytest.fixture(scope="module")
def taped(tmp_path_factory) -> Path:
    """8 views of an 8×6 board taped to a dark plate through a strongly distorting lens."""
    out = tmp_path_factory.mktemp("taped")
    cam = camera_from_dict(TRUE)
    board = make_board("8x6", "30mm")
    canvas, origin = taped_board_canvas(board)
    rng = np.random.default_rng(1)
    for i, (rv, t) in enumerate(random_board_poses(cam, board, 8, (0.35, 0.7), 40, rng, margin_px=40)):
        cv2.imwrite(str(out / f"v{i:02d}.png"), render_canvas(cam, canvas, origin, 40 / 0.03, rv, t, rng=rng))
    return out


def test_taped_board_hallucinated_rows_are_not_a_larger_board(taped: Path) -> None:
    """SB with CALIB_CB_LARGER returns a larger grid in most views; vbm accepts the asked 8x6,
    uses every view and recovers the camera."""
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_LARGER
    larger = 0
    for f in sorted(taped.glob("*.png")):
        ok, c = cv2.findChessboardCornersSB(cv2.imread(str(f), 0), (8, 6), flags=flags)
        larger += bool(ok and len(c) > 48)
    assert larger >= 5                                   # the failure mode is really there
    res = calibrate([str(taped / "*.png")], make_board("8x6", "30mm"), "opencv")
    assert len(res.fit.view_names) == 8 and not res.detections.larger
    assert all(len(v.ids) == 48 for v in res.views)
    cam = res.fit.camera
    assert res.rms < 0.15
    for k in ("fx", "fy"):
        assert cam[k] == pytest.approx(TRUE[k], rel=3e-3)
    assert abs(cam["cx"] - TRUE["cx"]) < 2 and abs(cam["cy"] - TRUE["cy"]) < 2
    assert set(res.detections.detectors) <= {"sb+larger", "sb", "classic"}


@pytest.mark.slow
def test_wrong_board_size_only_from_verified_grids(taped: Path) -> None:
    """Asked 7x5 of the 8x6 board: verified 8x6 grids in every view, 7x5 in none -> wrong size, naming 8x6."""
    from vbm.errors import DataError
    with pytest.raises(DataError, match="wrong board size.*8x6"):
        calibrate([str(taped / "*.png")], make_board("7x5", "30mm"), "opencv",
                  config={"detection": {"partial": False}})


def test_robust_fit_keeps_regular_outlier_views_drops_misdetections() -> None:
    """screen_views: a view stretched along x by 8 % (a rolling-shutter frame panned sideways: a
    homography explains it, no rigid pose does) is an RMS outlier but a regular grid, and is kept;
    a view with two corners latched 3 px off is dropped."""
    from vbm.calibrate.fit_central import screen_views
    from vbm.calibrate.synthetic import synthetic_views
    from vbm.calibrate.verify import geometry_check
    cam = camera_from_dict(TRUE)
    board = make_board("8x6", "30mm")
    rng = np.random.default_rng(4)
    views = synthetic_views(cam, board, random_board_poses(cam, board, 12, (0.4, 0.8), 35, rng, margin_px=30),
                            noise_px=0.05, rng=rng)
    sheared = views[3].corners.copy()
    sheared[:, 0] += 0.08 * (sheared[:, 0] - sheared[:, 0].mean())
    views[3].corners = sheared
    bad = views[7].corners.copy()
    bad[[10, 21]] += [3.0, -2.0]
    views[7].corners = bad
    for v in views:
        g = v.corners.reshape(board.rows, board.cols, 2)
        v.lattice_rms = geometry_check(g, cam.image_size, {})[1]
    spared: list = []
    kept, rejected = screen_views(views, board, cam.image_size, 3.0, 0.3, lattice_factor=2.0, kept_notes=spared)
    assert [n for n, _ in rejected] == [views[7].name]
    assert [n for n, _, _ in spared] == [views[3].name]
    _, rejected_all = screen_views(views, board, cam.image_size, 3.0, 0.3, lattice_factor=None)
    assert {n for n, _ in rejected_all} == {views[3].name, views[7].name}
