"""CLAHE on 8-bit grey images: OpenCV's algorithm, compiled by numba, without the GIL.

Contrast-limited adaptive histogram equalisation (Zuiderveld, Graphics Gems IV, 1994) as
``cv2.createCLAHE(clip, (tiles, tiles)).apply`` computes it, to the bit (checked on survey,
AQUALOC, Sparus and sample_data frames at 321-1920 px and clip limits 0-12, ``tests/test_clahe.py``):
per-tile histograms clipped at ``max(1, int(clip * tile area / 256))`` with the excess spread
evenly and its remainder at a stride, cumulative LUTs scaled by 255 / tile area in float32 and
rounded to nearest-even; each pixel blends the LUTs of its four nearest tile centres
bilinearly in float32, in OpenCV's order of operations. An image whose size the tiles do not
divide is padded on the bottom and right (reflect-101, ``tiles - size % tiles`` on both sides, as
OpenCV does, even when one side divides) for the histograms only.

Why not OpenCV's: its interpolation looks up the four LUTs by a per-pixel computed offset
(2.8 ms at 960×540, one thread); here the column runs that share a pair of tiles are walked
with the four LUT rows fixed (1.1 ms), and the histograms take 0.5 ms. The decode-ahead
thread prepares every frame with it, so its CPU is the tracking loop's (1080p survey at 960 px:
CLAHE was 3.8 of the thread's 4.9 ms per frame).
"""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath=False)
def _tile_luts(ext: np.ndarray, tiles_x: int, tiles_y: int, tw: int, th: int, clip: int) -> np.ndarray:
    """[tiles_y * tiles_x, 256] uint8: each tile's clipped, equalised LUT (``ext`` covers the tiles exactly)."""
    luts = np.empty((tiles_y * tiles_x, 256), np.uint8)
    scale = np.float32(255.0) / np.float32(tw * th)
    hist = np.empty(256, np.int64)
    for ty in range(tiles_y):
        for tx in range(tiles_x):
            hist[:] = 0
            for y in range(ty * th, ty * th + th):
                row = ext[y]
                for x in range(tx * tw, tx * tw + tw):
                    hist[row[x]] += 1
            if clip > 0:
                clipped = 0
                for i in range(256):
                    if hist[i] > clip:
                        clipped += hist[i] - clip
                        hist[i] = clip
                batch = clipped // 256
                residual = clipped - batch * 256
                for i in range(256):
                    hist[i] += batch
                if residual != 0:   # the remainder, one each at a stride of 256 // residual
                    step = max(256 // residual, 1)
                    i = 0
                    while i < 256 and residual > 0:
                        hist[i] += 1
                        i += step
                        residual -= 1
            s = 0
            t = ty * tiles_x + tx
            for i in range(256):
                s += hist[i]
                r = np.rint(np.float32(s) * scale)   # saturate_cast<uchar>(float): nearest, ties to even
                luts[t, i] = np.uint8(min(max(r, np.float32(0.0)), np.float32(255.0)))
    return luts


@njit(cache=True, nogil=True, fastmath=False)
def _interpolate(src: np.ndarray, luts: np.ndarray, tiles_x: int, tiles_y: int, tw: int, th: int) -> np.ndarray:
    """Each pixel through the bilinear blend of its four nearest tiles' LUTs (float32, OpenCV's order)."""
    h, w = src.shape
    dst = np.empty((h, w), np.uint8)
    lf = luts.astype(np.float32)
    inv_tw = np.float32(1.0) / np.float32(tw)
    inv_th = np.float32(1.0) / np.float32(th)
    ind1 = np.empty(w, np.int64)
    ind2 = np.empty(w, np.int64)
    xa = np.empty(w, np.float32)
    xa1 = np.empty(w, np.float32)
    for x in range(w):
        txf = np.float32(x) * inv_tw - np.float32(0.5)
        tx1 = int(np.floor(txf))
        xa[x] = txf - np.float32(tx1)
        xa1[x] = np.float32(1.0) - xa[x]
        ind1[x] = max(tx1, 0)
        ind2[x] = min(tx1 + 1, tiles_x - 1)
    # runs of columns between the same two tile centres: their four LUT rows are fixed per row
    start = np.empty(w + 1, np.int64)
    n = 0
    start[0] = 0
    for x in range(1, w):
        if ind1[x] != ind1[x - 1] or ind2[x] != ind2[x - 1]:
            n += 1
            start[n] = x
    n += 1
    start[n] = w
    for y in range(h):
        tyf = np.float32(y) * inv_th - np.float32(0.5)
        ty1 = int(np.floor(tyf))
        ya = tyf - np.float32(ty1)
        ya1 = np.float32(1.0) - ya
        r2 = min(ty1 + 1, tiles_y - 1) * tiles_x
        r1 = max(ty1, 0) * tiles_x
        srow = src[y]
        drow = dst[y]
        for s in range(n):
            x0, x1 = start[s], start[s + 1]
            l11, l12 = lf[r1 + ind1[x0]], lf[r1 + ind2[x0]]
            l21, l22 = lf[r2 + ind1[x0]], lf[r2 + ind2[x0]]
            for x in range(x0, x1):
                v = srow[x]
                a = l11[v] * xa1[x] + l12[v] * xa[x]
                b = l21[v] * xa1[x] + l22[v] * xa[x]
                r = np.rint(a * ya1 + b * ya)
                drow[x] = np.uint8(min(max(r, np.float32(0.0)), np.float32(255.0)))
    return dst


class Clahe:
    """``cv2.CLAHE``'s ``apply`` / ``setClipLimit`` for 8-bit grey images (other types: OpenCV's own)."""

    def __init__(self, clip_limit: float, tiles: int):
        if int(tiles) < 1:
            raise ValueError(f"expected tiles >= 1, got {tiles!r}")
        self.clip_limit = float(clip_limit)
        self.tiles = int(tiles)

    def setClipLimit(self, clip_limit: float) -> None:   # noqa: N802  (cv2.CLAHE's name)
        self.clip_limit = float(clip_limit)

    def apply(self, gray: np.ndarray) -> np.ndarray:
        """The equalised image (uint8, same size)."""
        g = np.asarray(gray)
        n = self.tiles
        if g.dtype != np.uint8 or g.ndim != 2:
            return cv2.createCLAHE(self.clip_limit, (n, n)).apply(g)
        h, w = g.shape
        ext = g if (w % n == 0 and h % n == 0) else cv2.copyMakeBorder(g, 0, n - h % n, 0, n - w % n,
                                                                        cv2.BORDER_REFLECT_101)
        th, tw = ext.shape[0] // n, ext.shape[1] // n
        clip = max(int(self.clip_limit * tw * th / 256), 1) if self.clip_limit > 0 else 0
        g = np.ascontiguousarray(g)
        return _interpolate(g, _tile_luts(np.ascontiguousarray(ext), n, n, tw, th, clip), n, n, tw, th)

    def warm_up(self) -> None:
        """Load the compiled kernels (numba's on-disk cache) now rather than on the first frame."""
        self.apply(np.zeros((2 * self.tiles, 2 * self.tiles), np.uint8))
