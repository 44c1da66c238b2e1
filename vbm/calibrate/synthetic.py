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


def taped_board_canvas(board: Board, px_per_square: int = 40, margin_squares: float = 0.3,
                       plate_squares: float = 1.5, tape_every: int = 2, paper: int = 235, ink: int = 25,
                       plate: int = 30, tape: int = 170) -> tuple[np.ndarray, np.ndarray]:
    """A chessboard print (white margin of ``margin_squares``) taped to a dark plate that reaches
    ``plate_squares`` beyond the pattern: pale tape strips one square wide, on every
    ``tape_every``-th square column/row, cross the margin onto the plate. Light strips on a dark plate
    in step with the squares look like one more row of squares to a detector that may grow its grid.

    Returns the greyscale canvas and the canvas pixel of board point (0, 0) (the first inner corner).
    """
    s = px_per_square
    cols, rows = board.cols + 1, board.rows + 1                 # squares
    pad = int(round(plate_squares * s))
    H, W = rows * s + 2 * pad, cols * s + 2 * pad
    img = np.full((H, W), plate, np.uint8)
    m = int(round(margin_squares * s))
    img[pad - m:pad + rows * s + m, pad - m:pad + cols * s + m] = paper
    yy, xx = np.mgrid[0:rows * s, 0:cols * s]
    img[pad:pad + rows * s, pad:pad + cols * s] = np.where(((xx // s) + (yy // s)) % 2 == 0, ink, paper)
    for j in range(0, cols, tape_every):                         # strips over the top and bottom edges
        x0 = pad + j * s
        img[0:pad - m // 2, x0:x0 + s] = tape
        img[pad + rows * s + m // 2:, x0:x0 + s] = tape
    for i in range(0, rows, tape_every):                         # and the left and right edges
        y0 = pad + i * s
        img[y0:y0 + s, 0:pad - m // 2] = tape
        img[y0:y0 + s, pad + cols * s + m // 2:] = tape
    return img, np.array([pad + s, pad + s], float)


def render_canvas(camera: CameraModel, canvas: np.ndarray, origin_px: np.ndarray, px_per_m: float,
                  rvec: np.ndarray, tvec: np.ndarray, background: int = 90, supersample: int = 2,
                  blur_px: float = 0.6, noise: float = 2.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Greyscale image of a planar ``canvas`` (the board plane z = 0; canvas pixel ``origin_px`` is
    board (0, 0), ``px_per_m`` canvas pixels per metre) at pose (rvec, tvec: board → camera) seen
    through ``camera`` (any model: rays by ``camera.unproject``), with ``supersample``² rays per pixel,
    a Gaussian optical blur and sensor noise."""
    import cv2
    w, h = camera.image_size
    k = int(supersample)
    off = (np.arange(k) + 0.5) / k - 0.5
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    acc = np.zeros((h, w), np.float64)
    R = so3_exp(np.asarray(rvec, float))
    t = np.asarray(tvec, float)
    for dy in off:
        for dx in off:
            px = np.column_stack([(u + dx).ravel(), (v + dy).ravel()])
            o, d = camera.unproject(px)
            # rays into the board frame: X = Rᵀ(o − t) + λ Rᵀ d, on z = 0
            ob, db = (o - t) @ R, d @ R
            lam = -ob[:, 2] / np.where(np.abs(db[:, 2]) > 1e-12, db[:, 2], np.nan)
            X = ob + lam[:, None] * db
            mx = (X[:, 0] * px_per_m + origin_px[0]).reshape(h, w).astype(np.float32)
            my = (X[:, 1] * px_per_m + origin_px[1]).reshape(h, w).astype(np.float32)
            bad = ~np.isfinite(mx) | ~np.isfinite(my) | (lam.reshape(h, w) <= 0)
            mx[bad], my[bad] = -1e6, -1e6
            acc += cv2.remap(canvas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=int(background)).astype(np.float64)
    img = acc / (k * k)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise > 0:
        img = img + (rng or np.random.default_rng(0)).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
