"""Synthetic board views: board corners projected through a known camera plus pixel noise.

Used by the tests and ``bench/`` to check that a fit recovers a known camera, without images.
"""
from __future__ import annotations

import numpy as np

from vbm.calibrate.board import Board
from vbm.calibrate.detection import View
from vbm.camera.base import CameraModel
from vbm.geometry.lie import so3_exp


def random_board_poses(camera: CameraModel, board: Board, n: int, distances: tuple[float, float],
                       max_tilt_deg: float, rng: np.random.Generator, margin_px: float = 5.0,
                       max_tries: int = 20000) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` board poses (rvec, tvec: board → camera) whose corners all project inside the image.

    The board centre lies on the ray of a uniformly drawn pixel at a depth drawn log-uniformly in
    ``distances`` (m); the board is tilted by up to ``max_tilt_deg`` about a random axis in its plane.
    """
    obj = board.object_points()
    centre = obj.mean(axis=0)
    w, h = camera.image_size
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(max_tries):
        if len(poses) == n:
            break
        px = rng.uniform([0.1 * w, 0.1 * h], [0.9 * w, 0.9 * h])[None]
        o, d = camera.unproject(px)
        if not np.all(np.isfinite(d)):
            continue
        z = float(np.exp(rng.uniform(np.log(distances[0]), np.log(distances[1]))))
        lam = (z - o[0, 2]) / d[0, 2]
        C = o[0] + lam * d[0]
        ang = np.radians(rng.uniform(0, max_tilt_deg))
        phi = rng.uniform(0, 2 * np.pi)
        spin = rng.uniform(-0.3, 0.3)
        R = so3_exp(np.array([ang * np.cos(phi), ang * np.sin(phi), 0.0])) @ so3_exp(np.array([0, 0, spin]))
        t = C - R @ centre
        P = obj @ R.T + t
        q, valid = camera.project(P)
        if valid.all() and camera.in_image(q, margin_px).all():
            rv = cv_rodrigues(R)
            poses.append((rv, t))
    if len(poses) < n:
        raise RuntimeError(f"only {len(poses)} of {n} board poses fit in the image")
    return poses


def cv_rodrigues(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (OpenCV's Rodrigues)."""
    import cv2
    return cv2.Rodrigues(np.asarray(R, float))[0].ravel()


def synthetic_views(camera: CameraModel, board: Board, poses: list[tuple[np.ndarray, np.ndarray]],
                    noise_px: float, rng: np.random.Generator, prefix: str = "synthetic") -> list[View]:
    """Views of ``board`` at ``poses`` through ``camera`` with Gaussian pixel noise (σ per axis, px)."""
    obj = board.object_points()
    views = []
    for i, (rv, t) in enumerate(poses):
        P = obj @ so3_exp(np.asarray(rv, float)).T + np.asarray(t, float)
        q, valid = camera.project(P)
        q = q + rng.normal(0.0, noise_px, q.shape)
        views.append(View(f"{prefix}{i:03d}", q[valid], np.flatnonzero(valid), camera.image_size, 1.0))
    return views
