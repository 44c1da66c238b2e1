"""Calibration images: the scenario's checkerboard seen from varied poses, under water and in air.

The board stands in the water (or air) in front of a pool-tile wall; the camera is placed so
that the board centre lies on the ray of a random pixel at a log-uniform distance, with a
random tilt and roll, and kept only if every corner of the pattern is inside the image.
Under water the camera is the scenario's flat-port camera; in air it is the bare lens.
The world frame of these images is the board frame (OpenCV: x along a row, y down, z into it).

Hard cases as real footage has them (each off unless the scenario's ``calib:`` block asks):
``tape`` strips holding the print on its (dark) plate, across the print's margin; a ``hand``
holding the board, its palm and fingers a few cm in front of it over part of the pattern; and
``outside``: a fraction of the views where the board runs out of the image.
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
    for part in tape_parts(board, cfg.get("tape"), sc):
        sc.add(part)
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
                 target_band: tuple[float, float] = (0.05, 0.95),
                 outside: dict[str, Any] | None = None) -> np.ndarray:
    """``n`` camera poses T_wc (world = board frame) with the whole pattern inside the image.

    Squares must look at least ``min_square_px`` wide (smaller boards are not detected, so a
    user would not keep such a view). With ``second`` (a stereo partner at ``T_first_second``),
    the board must be inside both images. With ``outside`` (``fraction``, ``min_visible``,
    ``band``), the first ``fraction`` of the views are aimed nearer the border and keep between
    ``min_visible`` and all but one of the inner corners inside the image (mono only).
    """
    out_frac = float((outside or {}).get("fraction", 0.0)) if second is None else 0.0
    min_vis = float((outside or {}).get("min_visible", 0.5))
    out_band = tuple((outside or {}).get("band", (-0.1, 1.1)))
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
        want_out = out_frac > 0 and len(out) < round(out_frac * n)   # the first views run out of the image
        d = math.exp(rng.uniform(math.log(distance[0]), math.log(distance[1])))
        lo, hi = out_band if want_out else target_band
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
        if want_out:
            inside = ok[len(outline):] & camera.in_image(uv[len(outline):], margin_px)
            if not (min_vis * len(inside) <= inside.sum() < len(inside)):
                continue
        elif not np.all(ok) or not np.all(camera.in_image(uv, margin_px)):
            continue
        if min_square_px > 0 and ok.all() and _min_square(uv[len(outline):], board) < min_square_px:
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


def tape_parts(board: CalibBoard, cfg: dict[str, Any] | None, sc: S.Scene) -> list[S.Part]:
    """Strips of tape holding the print on its plate: ``count`` strips of ``width_m`` × ``length_m``
    across the print's edges (spread evenly around it), ``over_m`` of each on the print, just in
    front of it; ``colour`` a linear albedo (grey duct tape, beige masking tape)."""
    if not cfg:
        return []
    s = board.square
    c, r = board.squares
    x0, y0 = -1.5 * s, -1.5 * s
    W, H = (c + 1) * s, (r + 1) * s
    n = int(cfg.get("count", 6))
    wd, ln = float(cfg.get("width_m", 0.025)), float(cfg.get("length_m", 0.06))
    over = float(cfg.get("over_m", 0.012))
    z = -float(cfg.get("thickness_m", 0.0005))
    mat = sc.add_texture(TX.make_texture({"kind": "plastic", "texel_m": 0.001,
                                          "colour": cfg.get("colour", [0.55, 0.55, 0.52])},
                                         (0.2, 0.2), np.random.default_rng(int(cfg.get("seed", 0))), wrap=True))
    parts = []
    per = 2 * (W + H) / max(n, 1)
    for k in range(n):
        p = (k + 0.5) * per                  # position along the print's perimeter
        if p < W:                            # top edge: the strip runs up off the print
            o, rt, dn = [x0 + p - wd / 2, y0 - (ln - over), z], [wd, 0, 0], [0, ln, 0]
        elif p < W + H:                      # right edge
            o, rt, dn = [x0 + W - over, y0 + p - W - wd / 2, z], [ln, 0, 0], [0, wd, 0]
        elif p < 2 * W + H:                  # bottom edge
            o, rt, dn = [x0 + W - (p - W - H) - wd / 2, y0 + H - over, z], [wd, 0, 0], [0, ln, 0]
        else:                                # left edge
            o, rt, dn = [x0 - (ln - over), y0 + H - (p - 2 * W - H) - wd / 2, z], [ln, 0, 0], [0, wd, 0]
        parts.append(S.quad(np.array(o, float), np.array(rt, float), np.array(dn, float), mat, (1.0, 1.0),
                            name="tape"))
    return parts


def hand_rects(board: CalibBoard, cfg: dict[str, Any], rng: np.random.Generator) -> list[tuple[np.ndarray, ...]]:
    """A hand holding the board at a random point of its left, right or bottom edge: a palm off the
    print and four fingers reaching ``reach_m`` onto it, ``height_m`` in front of the board.
    Rectangles (origin, right, down) in the board frame."""
    s = board.square
    c, r = board.squares
    x0, y0 = -1.5 * s, -1.5 * s
    W, H = (c + 1) * s, (r + 1) * s
    z = -float(cfg.get("height_m", 0.02))
    reach = float(rng.uniform(*cfg.get("reach_m", [0.04, 0.09])))
    fw, gap = float(cfg.get("finger_width_m", 0.018)), float(cfg.get("finger_gap_m", 0.004))
    palm = float(cfg.get("palm_m", 0.09))
    side = ["left", "right", "bottom"][int(rng.integers(0, 3))]
    span = 4 * fw + 3 * gap
    rects = []
    if side in ("left", "right"):
        yc = float(rng.uniform(y0 + span / 2, y0 + H - span / 2))
        sgn = 1.0 if side == "left" else -1.0
        edge = x0 if side == "left" else x0 + W
        # palm beyond the edge, fingers reaching in (lengths vary as real fingers do)
        rects.append((np.array([edge - sgn * palm if sgn > 0 else edge, yc - span / 2, z]),
                      np.array([palm, 0.0, 0.0]), np.array([0.0, span, 0.0])))
        for k, f in enumerate((0.8, 1.0, 0.95, 0.75)):
            L = reach * f
            yk = yc - span / 2 + k * (fw + gap)
            ox = edge if sgn > 0 else edge - L
            rects.append((np.array([ox, yk, z]), np.array([L, 0.0, 0.0]), np.array([0.0, fw, 0.0])))
    else:
        xc = float(rng.uniform(x0 + span / 2, x0 + W - span / 2))
        edge = y0 + H
        rects.append((np.array([xc - span / 2, edge, z]), np.array([span, 0.0, 0.0]), np.array([0.0, palm, 0.0])))
        for k, f in enumerate((0.8, 1.0, 0.95, 0.75)):
            L = reach * f
            xk = xc - span / 2 + k * (fw + gap)
            rects.append((np.array([xk, edge - L, z]), np.array([fw, 0.0, 0.0]), np.array([0.0, L, 0.0])))
    return rects


def hidden_by(rects: list[tuple[np.ndarray, ...]], centre: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Which board points [n,3] the rectangles hide from a camera centre (board frame): the segment
    centre→point crosses a rectangle's plane inside it."""
    hid = np.zeros(len(pts), bool)
    for o, rt, dn in rects:
        z = o[2]
        denom = pts[:, 2] - centre[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z - centre[2]) / denom
        q = centre + t[:, None] * (pts - centre)
        a = (q - o) @ rt / (rt @ rt)
        b = (q - o) @ dn / (dn @ dn)
        hid |= (t > 0) & (t < 1) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
    return hid


def render_targets(camera: CameraModel, medium: Medium, sensor: Sensor, board: CalibBoard, cc: dict[str, Any],
                   base: S.Scene, poses: np.ndarray, key: int, hand_key: int,
                   on_image: Callable[[int, np.ndarray], None]) -> np.ndarray:
    """Render the calibration views of scene ``base`` (``board_scene``) as ``render_set`` does, with
    a hand over the board in a ``hand.fraction`` of them (``hand.placements`` grips, each its own
    scene, drawn from ``hand_key``: the same for both cameras of a rig); returns per view the number
    of inner corners inside the image and not hidden by the hand."""
    hand = cc.get("hand") or {}
    frac = float(hand.get("fraction", 0.0))
    n = len(poses)
    obj = board.object_points()
    with_hand = np.zeros(n, bool)
    if frac > 0:
        hrng = np.random.default_rng([int(hand_key) & 0xFFFFFFFF, 0x4A4D])   # not the dataset's rng: other views unchanged
        with_hand[hrng.permutation(n)[:int(round(frac * n))]] = True
        groups = np.array_split(np.flatnonzero(with_hand), max(1, int(hand.get("placements", 3))))
    else:
        groups = []
    visible = np.zeros(n, int)
    plain = np.flatnonzero(~with_hand)
    jobs = [(base, plain, [])]
    for g in groups:
        if len(g) == 0:
            continue
        rects = hand_rects(board, hand, hrng)
        sc = base_copy_with(base, rects, hand)      # the same print, plate and wall, plus the hand
        jobs.append((sc, g, rects))
    for sc, idx, rects in jobs:
        if len(idx) == 0:
            continue
        r = Renderer(sc, camera, medium, sensor)
        for i in idx:
            T = poses[i]
            r.exposure, r.white_balance = sensor.exposure, None
            P_c = obj @ np.linalg.inv(T)[:3, :3].T + np.linalg.inv(T)[:3, 3]
            uv, ok = camera.project(P_c)
            inside = ok & camera.in_image(uv, 0.0)
            if rects:
                inside &= ~hidden_by(rects, T[:3, 3], obj)
            visible[i] = int(inside.sum())
            on_image(int(i), r.render(T[None], noise_key=key * 1_000_003 + int(i)))
    return visible


def base_copy_with(base: S.Scene, rects: list[tuple[np.ndarray, ...]], hand: dict[str, Any]) -> S.Scene:
    """A copy of scene ``base`` (same textures and parts) with the hand's rectangles added."""
    sc = S.Scene(parts=list(base.parts), textures=list(base.textures))
    mat = sc.add_texture(TX.make_texture({"kind": "plastic", "texel_m": 0.002,
                                          "colour": hand.get("colour", [0.45, 0.30, 0.24])},
                                         (0.2, 0.2), np.random.default_rng(3), wrap=True))
    for o, rt, dn in rects:
        sc.add(S.quad(o, rt, dn, mat, (1.0, 1.0), name="hand"))
    return sc
