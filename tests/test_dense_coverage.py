"""map.json `coverage`: the share of the seabed the keyframes saw well lit that the map has a height for."""
from __future__ import annotations

import numpy as np
import pytest

from vbm.dense.coverage import footprint_coverage
from vbm.dense.ground import GroundFrame
from vbm.io.raster import RasterGrid

# a 1 m × 1 m raster at 1 cm, ground = map frame, seabed at z = 0
GRID = RasterGrid(x0=0.0, y0=1.0, gsd=0.01, width=100, height=100)
GROUND = GroundFrame(np.eye(3), np.zeros(3), "test")


def _view(f: float, lit_left_only: bool = False, size: int = 100, centre=(0.5, 0.5), height: float = 1.0):
    """A camera ``height`` above ``centre`` looking straight down, its image (uniform grey) and mask."""
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])        # camera x = world x, y = -world y, looking down -z
    T[:3, 3] = [centre[0], centre[1], height]
    img = np.full((size, size, 3), 200, np.uint8)
    if lit_left_only:
        img[:, size // 2:] = 0
    return img, K, T, np.ones((size, size), bool)


def _heights(left_half: bool) -> np.ndarray:
    h = np.zeros((GRID.height, GRID.width), np.float32)
    if left_half:
        h[:, GRID.width // 2:] = np.nan
    return h


def test_half_the_filmed_seabed_mapped_is_half_covered() -> None:
    # a view of exactly the raster (f 100 px, 100 px wide, 1 m up: 1 m across), seen twice
    c = footprint_coverage(_heights(True), _heights(True), GRID, GROUND, [_view(100.0)] * 2)
    assert c.footprint_cells > 0.9 * 100 * 100 / c.step ** 2
    assert c.measured_fraction == pytest.approx(0.5, abs=0.03)
    assert c.mapped_fraction == pytest.approx(c.measured_fraction)


def test_dark_parts_of_the_views_are_not_expected_in_the_map() -> None:
    # the right half of every image is dark: only the left half is the footprint, and it is all mapped
    views = [_view(100.0, lit_left_only=True)] * 2
    c = footprint_coverage(_heights(True), _heights(True), GRID, GROUND, views)
    assert c.measured_fraction >= 0.95
    assert c.outside_cells <= 0.06 * c.footprint_cells   # the blurred edge of the lit half only


def test_seabed_filmed_beyond_the_map_counts_against_it() -> None:
    # f 50 px: each view sees 2 m × 2 m, four times the mapped 1 m²
    c = footprint_coverage(_heights(False), _heights(False), GRID, GROUND, [_view(50.0)] * 2)
    assert c.mapped_fraction == pytest.approx(0.25, abs=0.03)
    # a raster pixel, one 0.4 m beyond the raster's top edge (in view), one 0.6 m beyond it (not)
    assert c.at(np.array([50, -40, -60]), np.array([50, 50, 50])).tolist() == [True, True, False]


def test_seabed_one_keyframe_saw_is_not_expected_and_filling_counts_separately() -> None:
    one = footprint_coverage(_heights(False), _heights(False), GRID, GROUND, [_view(100.0)])
    assert one.footprint_cells == 0 and one.mapped_fraction == 0.0
    # two views side by side overlap on the middle half: that is the footprint
    views = [_view(100.0, centre=(0.25, 0.5)), _view(100.0, centre=(0.75, 0.5))]
    c = footprint_coverage(_heights(True), _heights(False), GRID, GROUND, views, min_views=2)
    assert c.measured_fraction == pytest.approx(0.5, abs=0.05)   # the left half of the middle band measured
    assert c.mapped_fraction == pytest.approx(1.0, abs=0.02)     # all of it after filling
