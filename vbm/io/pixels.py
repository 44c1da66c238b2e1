"""Pixel-format conversion shared by the frame readers (video, image folders, ROS bags)."""
from __future__ import annotations

import cv2
import numpy as np


def to_bgr8(img: np.ndarray) -> np.ndarray:
    """Any decoded image (grey, BGRA, 16-bit, float) as 3-channel 8-bit BGR, the trackers' input."""
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:  # float images (EXR/HDR): clip to [0, 1]
            img = np.clip(np.nan_to_num(img.astype(np.float32)) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    return img
