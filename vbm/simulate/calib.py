"""Calibration images: the scenario's checkerboard seen from varied poses, under water and in air.

The board stands in the water (or air) in front of a pool-tile wall; the camera is placed so
that the board centre lies on the ray of a random pixel at a log-uniform distance, with a
random tilt and roll, and kept only if every corner of the pattern is inside the image.
Under water the camera is the scenario's flat-port camera; in air it is the bare lens.
The world frame of these images is the board frame (OpenCV: x along a row, y down, z into it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from vbm.camera.base import CameraModel
from vbm.errors import ConfigError
from vbm.simulate import scene as S
from vbm.simulate import textures as TX
from vbm.simulate.render import Renderer
from vbm.simulate.trajectory import rot_x, rot_y, rot_z
from vbm.simulate.water import Medium, Sensor


@dataclass
class CalibBoard:
    squares: tuple[int, int]
    square: float

    @property
    def inner(self) -> tuple[int, int]:
        return self.squares[0] - 1, self.squares[1] - 1

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame (origin at the first inner corner), row-major, [n,3]."""
        c, r = self.inner
        ij = np.mgrid[0:c, 0:r].T.reshape(-1, 2).astype(float) * self.square
        return np.column_stack([ij, np.zeros(len(ij))])

    def outline(self) -> np.ndarray:
        """The four outer corners of the square pattern in the board frame."""
        c, r = self.squares
        s = self.square
        return np.array([[-s, -s, 0], [(c - 1) * s, -s, 0], [(c - 1) * s, (r - 1) * s, 0], [-s, (r - 1) * s, 0]])

    def centre(self) -> np.ndarray:
        c, r = self.squares
        return np.array([(c / 2 - 1) * self.square, (r / 2 - 1) * self.square, 0.0])


def board_scene(board: CalibBoard, cfg: dict[str, Any], rng: np.random.Generator, background_m: float,
                square_px: int, scene: dict[str, Any] | None = None) -> S.Scene:
    """The board (at the board frame's origin) on a backing plate, and a tiled wall ``background_m`` behind it.

    ``scene`` is the ``calib_scene:`` block of defaults.yaml (plate and wall settings).
    """
    sc_cfg = scene or {}
    sc = S.Scene()
    t = TX.checkerboard_texture(board.squares, square_px, 0.5, board.square, float(cfg.get("board_black", 0.03)),
                                float(cfg.get("board_white", 0.82)))
    m = sc.add_texture(t)
    s = board.square
    c, r = board.squares
    o = np.array([-1.5 * s, -1.5 * s, 0.0])          # the print: pattern plus a half-square margin
    sc.add(S.quad(o, np.array([(c + 1) * s, 0, 0]), np.array([0, (r + 1) * s, 0]), m, name="board"))
    pm = float(sc_cfg.get("plate_margin_m", 0.02))
    plate = sc.add_texture(TX.make_texture({"kind": "plastic", "texel_m": 0.002,
                                            "colour": sc_cfg.get("plate_colour", [0.25, 0.25, 0.27])},
                                           (0.4, 0.4), rng, wrap=True))
    sc.add(S.quad(o - [pm, pm, -float(sc_cfg.get("plate_offset_m", 0.004))],
                  np.array([(c + 1) * s + 2 * pm, 0, 0]), np.array([0, (r + 1) * s + 2 * pm, 0]), plate, (2.0, 2.0),
                  name="plate"))
    tile = float(sc_cfg.get("wall_tile_m", 0.1))
    wall = sc.add_texture(TX.make_texture({"kind": "pool_tiles", "texel_m": 0.002, "tile_m": tile},
                                          (20 * tile, 20 * tile), rng, wrap=True))
    size = float(sc_cfg.get("wall_size_m", 12.0))
    sc.add(S.quad(np.array([-size / 2, -size / 2, background_m]), np.array([size, 0, 0]), np.array([0, size, 0]),
                  wall, (size / (20 * tile), size / (20 * tile)), name="wall"))
    return sc


def sample_poses(camera: CameraModel, board: CalibBoard, n: int, rng: np.random.Generator,
                 distance: tuple[float, float], max_tilt_deg: float, max_roll_deg: float,
                 margin_px: float, field: str, second: CameraModel | None = None,
                 T_first_second: np.ndarray | None = None, min_square_px: float = 0.0,
                 target_band: tuple[float, float] = (0.05, 0.95)) -> np.ndarray:
    """``n`` camera poses T_wc (world = board frame) with the whole pattern inside the image.

    Squares must look at least ``min_square_px`` wide (smaller boards are not detected, so a
    user would not keep such a view). With ``second`` (a stereo partner at ``T_first_second``),
    the board must be inside both images.
    """
    w, h = camera.width, camera.height
    out = []
    tries = 0
    outline = board.outline()
    pts = np.concatenate([outline, board.object_points()])
    while len(out) < n:
        tries += 1
        if tries > 400 * n:
            raise ConfigError(f"could not place the board fully in view {n} times; widen the distance range "
                              f"{distance} m or lower max_tilt_deg", field=field)
        d = math.exp(rng.uniform(math.log(distance[0]), math.log(distance[1])))
        lo, hi = target_band
        px = rng.uniform([lo * w, lo * h], [hi * w, hi * h])[None]
        o, dirs = camera.unproject(px)
        if not np.all(np.isfinite(dirs)):
            continue
        Pc = o[0] + dirs[0] * d
        tilt = math.radians(max_tilt_deg) * math.sqrt(rng.random())
        az = rng.uniform(0, 2 * math.pi)
        R_cb = (rot_z(math.radians(rng.uniform(-max_roll_deg, max_roll_deg)))
                @ rot_x(tilt * math.cos(az)) @ rot_y(tilt * math.sin(az)))
        t_cb = Pc - R_cb @ board.centre()
        P = pts @ R_cb.T + t_cb
        uv, ok = camera.project(P)
        if not np.all(ok) or not np.all(camera.in_image(uv, margin_px)):
            continue
        if min_square_px > 0 and _min_square(uv[len(outline):], board) < min_square_px:
            continue
        if second is not None:
            T_sf = np.linalg.inv(T_first_second)
            uv2, ok2 = second.project(P @ T_sf[:3, :3].T + T_sf[:3, 3])
            if not np.all(ok2) or not np.all(second.in_image(uv2, margin_px)):
                continue
        T_cb = np.eye(4)
        T_cb[:3, :3], T_cb[:3, 3] = R_cb, t_cb
        out.append(np.linalg.inv(T_cb))
    return np.asarray(out)


def _min_square(corners_px: np.ndarray, board: CalibBoard) -> float:
    """Smallest image distance between neighbouring inner corners (px)."""
    c, r = board.inner
    g = corners_px.reshape(r, c, 2)
    dx = np.linalg.norm(np.diff(g, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(g, axis=0), axis=2)
    return float(min(dx.min(), dy.min()))


def render_set(camera: CameraModel, medium: Medium, sensor: Sensor, sc: S.Scene, poses: np.ndarray,
               key: int, on_image: Callable[[int, np.ndarray], None]) -> None:
    """Render each pose and hand (index, BGR image) to ``on_image``; exposure is auto per image (as a camera does)."""
    r = Renderer(sc, camera, medium, sensor)
    for i, T in enumerate(poses):
        r.exposure, r.white_balance = sensor.exposure, None
        on_image(i, r.render(T[None], noise_key=key * 1_000_003 + i))
