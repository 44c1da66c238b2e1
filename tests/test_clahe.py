"""vbm.slam.clahe gives OpenCV's CLAHE to the bit: tiles that divide the image and that do not
(the padding OpenCV adds on both sides), clip limits from none to the haze boost, real frames."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vbm.slam.clahe import Clahe

REPO = Path(__file__).resolve().parent.parent
VIDEO = REPO / "sample_data" / "video.mp4"


def _frames(n: int = 3) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(VIDEO))
    out = []
    for _ in range(n):
        ok, im = cap.read()
        assert ok
        out.append(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY))
    cap.release()
    return out


@pytest.mark.parametrize("width", [640, 480, 333, 97])
def test_matches_opencv_on_real_frames_at_sizes_the_tiles_do_and_do_not_divide(width):
    for g in _frames():
        if width != g.shape[1]:
            g = cv2.resize(g, (width, int(round(g.shape[0] * width / g.shape[1]))), interpolation=cv2.INTER_AREA)
        for clip in (0.0, 2.0, 7.3, 12.0):
            for tiles in (8, 5):
                ours = Clahe(clip, tiles).apply(g)
                ref = cv2.createCLAHE(clip, (tiles, tiles)).apply(g)
                assert ours.dtype == np.uint8 and ours.shape == g.shape
                assert np.array_equal(ours, ref), (g.shape, clip, tiles, int(np.abs(ours.astype(int) - ref).max()))


def test_matches_opencv_on_low_contrast_noise_and_saturated_images():
    rng = np.random.default_rng(0)
    hazy = np.clip(150 + rng.normal(0, 1.5, (203, 310)), 0, 255).astype(np.uint8)   # few grey levels: heavy clipping
    half = np.zeros((96, 128), np.uint8)
    half[:, 64:] = 255
    c = Clahe(2.0, 8)
    for img in (hazy, half, np.full((64, 64), 7, np.uint8)):
        for clip in (2.0, 12.0):
            c.setClipLimit(clip)
            assert np.array_equal(c.apply(img), cv2.createCLAHE(clip, (8, 8)).apply(img))
