"""Georeferenced rasters: GeoTIFF-style TIFFs (tifffile) and world files, written atomically.

A raster's pixel (col, row) has its centre at ``(x0 + (col + ½)·gsd, y0 − (row + ½)·gsd)``:
``(x0, y0)`` is the outer top-left corner and rows run towards −y (north-up images).
The TIFF carries the GeoTIFF tags ModelPixelScale (33550), ModelTiepoint (33922) and a
GeoKeyDirectory (34735) declaring a *user-defined* projected frame in metres (the map's
local frame — the markers' frame or the run's, as ``map.json`` says): GIS tools place the
raster at the right size and position without a CRS of the Earth. The world file (.tfw for
TIFF, .pgw for PNG; ESRI's six lines) says the same for any image.
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vbm.io.atomic import atomic_write_bytes, atomic_write_text


@dataclass
class RasterGrid:
    """The pixel grid of an ortho / DEM in ground coordinates (m)."""

    x0: float       # left edge
    y0: float       # top edge
    gsd: float      # pixel size
    width: int
    height: int

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x of each column's centre [W], y of each row's centre [H]."""
        return (self.x0 + (np.arange(self.width) + 0.5) * self.gsd,
                self.y0 - (np.arange(self.height) + 0.5) * self.gsd)

    def pixel_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (col, row) of ground points (pixel centres are integers)."""
        return (np.asarray(x) - self.x0) / self.gsd - 0.5, (self.y0 - np.asarray(y)) / self.gsd - 0.5

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "gsd": self.gsd, "width": self.width, "height": self.height}


def world_file_text(grid: RasterGrid) -> str:
    """ESRI world file: pixel size x, rotations, −pixel size y, centre of the top-left pixel."""
    g = grid
    return (f"{g.gsd!r}\n0.0\n0.0\n{-g.gsd!r}\n{g.x0 + 0.5 * g.gsd!r}\n{g.y0 - 0.5 * g.gsd!r}\n")


def _geotiff_tags(grid: RasterGrid, description: str, nodata: float | None) -> list[tuple]:
    # GeoKeyDirectory: version 1.1.0; GTModelType = projected (1), GTRasterType = PixelIsArea (1),
    # ProjectedCSType = user-defined (32767), ProjLinearUnits = metre (9001), GTCitation -> ascii params.
    cit = description + "|"
    keys = [1, 1, 0, 5,
            1024, 0, 1, 1,
            1025, 0, 1, 1,
            1026, 34737, len(cit), 0,
            3072, 0, 1, 32767,
            3076, 0, 1, 9001]
    tags = [(33550, "d", 3, (grid.gsd, grid.gsd, 0.0), False),
            (33922, "d", 6, (0.0, 0.0, 0.0, grid.x0, grid.y0, 0.0), False),
            (34735, "H", len(keys), tuple(keys), False),
            (34737, "s", 0, cit, False)]
    if nodata is not None:
        tags.append((42113, "s", 0, repr(float(nodata)) if np.isfinite(nodata) else "nan", False))  # GDAL_NODATA
    return tags


def write_geotiff(path: str | Path, data: np.ndarray, grid: RasterGrid, description: str,
                  nodata: float | None = None) -> Path:
    """Write ``data`` ([H,W] float / [H,W,3|4] uint8) as a GeoTIFF-style TIFF plus a .tfw world file."""
    import tifffile

    path = Path(path)
    buf = io.BytesIO()
    photometric = "rgb" if data.ndim == 3 else "minisblack"
    extras = ["unassalpha"] if data.ndim == 3 and data.shape[2] == 4 else None
    tifffile.imwrite(buf, data, photometric=photometric, extrasamples=extras, compression="zlib",
                     description=description, software="vbm", metadata=None,
                     extratags=_geotiff_tags(grid, description, nodata))
    atomic_write_bytes(path, buf.getvalue())
    atomic_write_text(path.with_suffix(".tfw"), world_file_text(grid))
    return path


def read_geotiff(path: str | Path) -> tuple[np.ndarray, RasterGrid]:
    """Read a TIFF written by :func:`write_geotiff` (data and grid from its GeoTIFF tags)."""
    import tifffile

    with tifffile.TiffFile(str(path)) as tf:
        page = tf.pages[0]
        data = page.asarray()
        scale = page.tags["ModelPixelScaleTag"].value
        tie = page.tags["ModelTiepointTag"].value
    h, w = data.shape[:2]
    return data, RasterGrid(float(tie[3]), float(tie[4]), float(scale[0]), int(w), int(h))
