"""A DEM (dem.tif of ``vbm map``) against the true surface height (orthophoto_height.tif of ``vbm simulate``).

The true height is resampled onto the DEM's grid through the two rasters' georeferencing and
compared where both exist: the height error statistics, and the rugosity of both surfaces on
the DEM's own footprint at the same resolution (so the two indices measure the same area).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vbm.dense.rugosity import rugosity
from vbm.errors import DataError


def compare_dem(dem: str | Path, reference_height: str | Path, rugosity_resolution: float | None = None
                ) -> dict[str, float]:
    """Height error (estimate − truth, m) and rugosity of both, on the DEM's mapped pixels."""
    from vbm.io.raster import read_geotiff

    z, g = read_geotiff(dem)
    t, gt = read_geotiff(reference_height)
    xs, ys = g.centres()
    X, Y = np.meshgrid(xs, ys)
    c, r = gt.pixel_of(X, Y)
    tz = cv2.remap(t.astype(np.float32), c.astype(np.float32), r.astype(np.float32), cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    ok = np.isfinite(z) & np.isfinite(tz)
    if not ok.any():
        raise DataError("the DEM and the reference height do not overlap", path=dem)
    e = (z - tz)[ok]
    res = float(rugosity_resolution) if rugosity_resolution else 4.0 * g.gsd
    zm, tm = np.where(ok, z, np.nan), np.where(ok, tz, np.nan)
    r_est = rugosity(zm, g.gsd, res)[0]
    r_true = rugosity(tm, g.gsd, res)[0]
    return {"pixels": int(ok.sum()), "height_rmse_m": float(np.sqrt(np.mean(e ** 2))),
            "height_mean_m": float(np.mean(e)), "height_median_abs_m": float(np.median(np.abs(e))),
            "height_p95_abs_m": float(np.percentile(np.abs(e), 95)), "rugosity_estimate": r_est,
            "rugosity_true": r_true, "rugosity_error_pct": 100.0 * (r_est / r_true - 1.0),
            "rugosity_resolution_m": res}
