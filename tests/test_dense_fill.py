"""Closing the DEM / orthomosaic holes: enclosed holes only, heights from the rim, colours from the images."""
from __future__ import annotations

import numpy as np

from vbm.dense.fill import enclosed_holes, fill_holes
from vbm.dense.ground import markers_ground
from vbm.io.raster import RasterGrid


def _texture(x, y):
    """A seabed colour pattern (RGB 0..255) at ground coordinates (m)."""
    r = 128 + 90 * np.sin(x * 40.0)
    g = 128 + 90 * np.cos(y * 55.0)
    b = 128 + 60 * np.sin((x + y) * 25.0)
    return np.stack([r, g, b], axis=-1)


def _camera_view(centre, f=300.0, size=(320, 240)):
    """A camera straight down over the plane z = 0.01 x (x right, y down in the image: a half turn about x)."""
    w, h = size
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    R = np.diag([1.0, -1.0, -1.0])          # camera -> map: camera z looks down
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = np.stack([(uu - K[0, 2]) / f, (vv - K[1, 2]) / f, np.ones_like(uu)], axis=-1) @ R.T
    # intersect the rays with the tilted ground z = 0.01 x
    t = (0.01 * centre[0] - centre[2]) / (d[..., 2] - 0.01 * d[..., 0])
    X = centre + t[..., None] * d
    bgr = _texture(X[..., 0], X[..., 1])[..., ::-1].round().clip(0, 255).astype(np.uint8)
    return bgr, K, T, np.ones((h, w), bool)


def test_enclosed_holes_skip_the_border_and_too_large_ones():
    gsd = 0.001
    height = np.zeros((40, 60), np.float32)
    height[2:12, 48:55] = 0.02        # a 20 mm block (the seabed at 0 beyond column 55) ...
    height[4:8, 53:57] = np.nan       # ... and a hole across its edge: a step in the rim
    height[10:15, 10:15] = np.nan     # enclosed, 25 px, flat rim
    height[20:38, 30:45] = np.nan     # enclosed, 270 px (> 10 % of the mapped area)
    height[0:5, 40:45] = np.nan       # touches the border: outside
    holes, counts = enclosed_holes(height, gsd, max_fraction=0.1, max_rim_slope=0.25)
    assert counts == {"holes": 3, "holes_too_large": 1, "holes_not_smooth": 1}
    assert holes.sum() == 25 and holes[10:15, 10:15].all()
    assert not holes[0:5, 40:45].any() and not holes[20:38, 30:45].any() and not holes[4:8, 53:57].any()
    # without the slope test the stepped hole is filled
    assert enclosed_holes(height, gsd, 0.1, max_rim_slope=100.0)[1]["holes_not_smooth"] == 0


def test_fill_holes_interpolates_the_surface_and_takes_colours_from_the_images():
    gsd = 0.002
    grid = RasterGrid(-0.1, 0.08, gsd, 100, 80)
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys)
    true_h = (0.01 * X).astype(np.float32)
    height = true_h.copy()
    rgb = _texture(X, Y).round().clip(0, 255).astype(np.uint8)
    hole = (np.hypot(X - 0.0, Y - 0.0) < 0.02)      # an enclosed disc, ~310 px
    gap = np.zeros_like(hole)
    gap[:, :6] = True                               # the map's edge: stays unmapped
    height[hole | gap] = np.nan
    rgb[hole | gap] = 0
    views = [_camera_view(np.array([0.02, 0.0, 0.35])), _camera_view(np.array([-0.03, 0.01, 0.3]))]
    calls = []

    def factory():
        calls.append(1)
        return iter(views)

    out = fill_holes(height, rgb, grid, markers_ground(), factory, max_hole_fraction=0.25, max_rim_slope=0.25)
    assert calls == [1]
    assert out.counts["holes"] == 1 and out.filled.sum() == hole.sum()
    assert np.isfinite(out.height[hole]).all() and np.isnan(out.height[gap]).all()
    assert np.abs(out.height[hole] - true_h[hole]).max() < 2e-4          # 0.1 GSD on a tilted plane
    err = np.abs(out.rgb[hole].astype(float) - _texture(X[hole], Y[hole]))
    assert np.median(err) < 3 and np.percentile(err, 95) < 10            # the images' texture, not a smear
    assert (out.rgb[~(hole | gap)] == rgb[~(hole | gap)]).all()          # mapped pixels untouched
    s = out.summary()
    assert s["filled_pixels"] == int(hole.sum()) and 0 < s["filled_fraction"] < 0.1


def test_nothing_to_fill_decodes_nothing():
    grid = RasterGrid(0.0, 0.02, 0.001, 20, 20)
    height = np.zeros((20, 20), np.float32)
    height[:, :3] = np.nan
    out = fill_holes(height, np.zeros((20, 20, 3), np.uint8), grid, markers_ground(),
                     lambda: (_ for _ in ()).throw(AssertionError("decoded")), 0.25, 0.25)
    assert out.filled.sum() == 0 and out.counts["holes"] == 0
