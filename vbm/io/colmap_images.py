"""colmap/images/: the keyframes of a run, undistorted to the PINHOLE camera of colmap/cameras.txt.

Both trackers export a COLMAP text model whose images.txt names ``frame_%06d.png``; COLMAP,
OpenMVS or ``vbm map`` can densify that export as it is only if the images are there, warped to
the camera the model says. The writer takes a second pass over the input (a file or a
re-iterable list), so no image is held in memory while tracking.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

KeyframeImageWriter = Callable[[Path, np.ndarray], list[str]]


def keyframe_image_writer(frames: Callable[[], Iterable[tuple[int, np.ndarray]]], cam: Any) -> KeyframeImageWriter:
    """A writer ``(folder, keyframe indices) -> file names`` for ``RunData.colmap_images``.

    ``frames()`` yields (frame index, image) from the start of the input each time it is called;
    ``cam`` is the central lens model at the input's size whose ``fx fy cx cy`` colmap/cameras.txt
    writes and whose ``distort`` maps normalised rays to the lens's (distorted) pixels.
    """
    import cv2

    def write(folder: Path, kf_frames: np.ndarray) -> list[str]:
        wanted = set(int(f) for f in np.asarray(kf_frames).tolist())
        u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
        xn = np.column_stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy])
        # pinhole pixel -> normalised ray -> the lens's (distorted) pixel, sampled by remap
        src = np.asarray(cam.distort(xn), np.float32).reshape(cam.height, cam.width, 2)
        folder.mkdir(parents=True, exist_ok=True)
        names = []
        for index, image in frames():
            if int(index) not in wanted:
                continue
            img = cv2.remap(np.asarray(image), src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            name = f"frame_{int(index):06d}.png"
            if not cv2.imwrite(str(folder / name), img):
                raise OSError(f"cannot write {folder / name}")
            names.append(name)
            wanted.discard(int(index))
            if not wanted:
                break
        return names

    return write
