"""The scenarios of ``configs/simulate/``: build the scene, the camera(s) and the motion from a config.

``build(cfg, rng)`` dispatches on ``cfg['scenario']`` and returns a ``Built``: the scene, the
true camera (or rig), the medium, the continuous motion, and the fiducials (markers, boards)
with their world corners. All positions are metres in the scenario's world frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbm.camera import OpenCVCamera, camera_from_dict
from vbm.camera.base import CameraModel
from vbm.camera.rig import StereoRig
from vbm.errors import ConfigError
from vbm.simulate import scene as S
from vbm.simulate import textures as TX
from vbm.simulate.trajectory import (HandheldMotion, LawnmowerMotion, SegmentMotion, make_poses, rot_x, rot_y,
                                     rot_z)
from vbm.simulate.water import Medium


@dataclass
class Marker:
    id: int
    size: float
    T_world_marker: np.ndarray
    corners: np.ndarray        # [4,3] TL, TR, BR, BL (ArUco order)


@dataclass
class Board:
    """A printed board: a checkerboard (``charuco`` is None) or a ChArUco board."""

    kind: str                  # "checkerboard" | "charuco"
    squares: tuple[int, int]
    square: float
    T_world_board: np.ndarray  # OpenCV board frame: x along a row, y down the board, z into it
    corners: np.ndarray        # [n,3] world inner corners, row-major as OpenCV's object points
    marker: float | None = None
    dictionary: str | None = None


@dataclass
class Built:
    scene: S.Scene
    camera: CameraModel                     # the (left) camera
    medium: Medium
    motion: Any                             # .poses(t) -> T_wc of the (left) camera
    duration: float
    rig: StereoRig | None = None
    markers: list[Marker] = field(default_factory=list)
    boards: list[Board] = field(default_factory=list)
    dictionary: str = "DICT_4X4_50"
    info: dict[str, Any] = field(default_factory=dict)   # extra facts for dataset.json
    body_motion: Any = None                 # stereo: the rig-centre frame's motion


# --- config helpers --------------------------------------------------------------------------

def get(d: dict[str, Any], key: str, prefix: str, kind: type | tuple = (int, float), default: Any = ...):
    """d[key] checked for type; ConfigError names ``prefix.key``."""
    if key not in d:
        if default is ...:
            raise ConfigError("missing", field=f"{prefix}.{key}" if prefix else key)
        return default
    v = d[key]
    if kind == (int, float) and (isinstance(v, bool) or not isinstance(v, (int, float))):
        raise ConfigError(f"expected a number, got {v!r}", field=f"{prefix}.{key}" if prefix else key)
    if kind != (int, float) and not isinstance(v, kind):
        name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ConfigError(f"expected a {name}, got {v!r}", field=f"{prefix}.{key}" if prefix else key)
    return v


def make_camera(cam: dict[str, Any], prefix: str = "camera") -> tuple[CameraModel, CameraModel]:
    """(camera in its housing or in air, the bare lens) from a ``camera:`` block.

    ``lens`` takes camera.yaml fields, or ``hfov_deg`` (fx = fy = (w/2)/tan(hfov/2), principal
    point at the image centre), or ``focal_mm`` + ``pixel_um``. ``housing:`` (optional) puts the
    lens behind a flat port.
    """
    if not isinstance(cam, dict) or "lens" not in cam:
        raise ConfigError("expected a mapping with 'lens' (and optionally 'housing')", field=prefix)
    lens_d = dict(cam["lens"])
    w = int(get(lens_d, "width", f"{prefix}.lens"))
    h = int(get(lens_d, "height", f"{prefix}.lens"))
    if "hfov_deg" in lens_d:
        hfov = float(get(lens_d, "hfov_deg", f"{prefix}.lens"))
        if not 0.0 < hfov < 180.0:   # a pinhole sees less than a half-space; wider needs a fisheye lens
            raise ConfigError(f"expected a horizontal field of view in (0, 180) degrees, got {hfov:g}",
                              field=f"{prefix}.lens.hfov_deg")
        f = (w / 2) / math.tan(math.radians(hfov) / 2)
        lens_d.pop("hfov_deg")
        lens_d.setdefault("fx", f)
        lens_d.setdefault("fy", f)
    if "focal_mm" in lens_d:
        f = float(get(lens_d, "focal_mm", f"{prefix}.lens")) / (float(get(lens_d, "pixel_um", f"{prefix}.lens")) * 1e-3)
        lens_d.pop("focal_mm")
        lens_d.pop("pixel_um")
        lens_d.setdefault("fx", f)
        lens_d.setdefault("fy", f)
    lens_d.setdefault("cx", (w - 1) / 2)
    lens_d.setdefault("cy", (h - 1) / 2)
    try:
        lens = camera_from_dict(lens_d)
    except ConfigError as e:
        raise ConfigError(str(e).split(": ", 1)[-1], field=f"{prefix}.lens.{e.field}") from None
    if cam.get("housing") is None:
        return lens, lens
    from vbm.camera.flatport import FlatPortCamera, FlatPortHousing
    try:
        housing = FlatPortHousing.from_dict(dict(cam["housing"]))
    except ConfigError as e:
        raise ConfigError(str(e).split(": ", 1)[-1], field=f"{prefix}.{e.field}") from None
    return FlatPortCamera(lens, housing), lens


def make_medium(cfg: dict[str, Any], presets: dict[str, Any], up: np.ndarray, surface: np.ndarray) -> Medium:
    from vbm.simulate.water import resolve_water
    return Medium.from_config(resolve_water(cfg.get("water", "clear"), presets), cfg.get("light", {}), up, surface)


def tex(spec: dict[str, Any], size_m: tuple[float, float], rng: np.random.Generator, field_name: str,
        wrap: bool = True) -> TX.Texture:
    return TX.make_texture(spec, size_m, rng, field_name=field_name, wrap=wrap)


# --- fiducials -------------------------------------------------------------------------------

def frame_on_surface(centre: np.ndarray, normal: np.ndarray, yaw_deg: float) -> np.ndarray:
    """A marker frame (x right, y up, z = surface normal) at ``centre``, x = world x turned by yaw in the plane."""
    z = np.asarray(normal, float) / np.linalg.norm(normal)
    a = math.radians(yaw_deg)
    x0 = np.array([math.cos(a), math.sin(a), 0.0])
    x = x0 - np.dot(x0, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, centre
    return T


def add_marker(sc: S.Scene, T_wm: np.ndarray, mid: int, mk: dict[str, Any], dictionary: str) -> Marker:
    """An ArUco marker quad (with its white quiet zone) at the marker frame T_wm; returns its world corners."""
    size = float(mk["size"])
    border = int(mk.get("border_modules", 1))
    module_px = int(mk.get("module_px", 24))
    t = TX.aruco_texture(dictionary, mid, module_px, border, size, float(mk.get("black", 0.04)),
                         float(mk.get("white", 0.8)))
    n_mod = TX.aruco_dictionary(dictionary).markerSize + 2
    full = size * (n_mod + 2 * border) / n_mod
    x, y, c = T_wm[:3, 0], T_wm[:3, 1], T_wm[:3, 3]
    m = sc.add_texture(t)
    sc.add(S.quad(c - x * full / 2 + y * full / 2, x * full, -y * full, m, name=f"marker{mid}"))
    h = size / 2
    corners = np.stack([c - x * h + y * h, c + x * h + y * h, c + x * h - y * h, c - x * h - y * h])
    return Marker(mid, size, T_wm, corners)


def add_checkerboard(sc: S.Scene, T_wb: np.ndarray, cb: dict[str, Any], black: float, white: float) -> Board:
    """A printed checkerboard at the OpenCV board frame T_wb (origin at the first inner corner)."""
    cols, rows = (int(v) for v in cb["squares"])
    sq = float(cb["square"])
    margin = float(cb.get("margin_squares", 0.5))
    t = TX.checkerboard_texture((cols, rows), int(cb.get("square_px", 48)), margin, sq, black, white)
    m = sc.add_texture(t)
    x, y = T_wb[:3, 0], T_wb[:3, 1]
    o = T_wb[:3, 3] + (x + y) * (-sq - margin * sq)
    W, H = (cols + 2 * margin) * sq, (rows + 2 * margin) * sq
    sc.add(S.quad(o, x * W, y * H, m, name="checkerboard"))
    ij = np.mgrid[0:cols - 1, 0:rows - 1].T.reshape(-1, 2).astype(float) * sq
    corners = T_wb[:3, 3] + ij[:, :1] * x + ij[:, 1:] * y
    return Board("checkerboard", (cols, rows), sq, T_wb, corners)


def add_charuco(sc: S.Scene, T_wb: np.ndarray, cb: dict[str, Any], dictionary: str) -> Board:
    """A ChArUco board at the OpenCV CharucoBoard frame T_wb (origin at the outer top-left corner)."""
    cols, rows = (int(v) for v in cb["squares"])
    sq, mk = float(cb["square"]), float(cb["marker"])
    margin = float(cb.get("margin_squares", 0.5))
    t, board = TX.charuco_texture((cols, rows), sq, mk, dictionary, int(cb.get("square_px", 48)), margin,
                                  float(cb.get("black", 0.04)), float(cb.get("white", 0.8)))
    m = sc.add_texture(t)
    x, y = T_wb[:3, 0], T_wb[:3, 1]
    o = T_wb[:3, 3] - (x + y) * margin * sq
    sc.add(S.quad(o, x * (cols + 2 * margin) * sq, y * (rows + 2 * margin) * sq, m, name="charuco"))
    obj = np.asarray(board.getChessboardCorners(), float).reshape(-1, 3)
    corners = T_wb[:3, 3] + obj[:, :1] * x + obj[:, 1:2] * y
    return Board("charuco", (cols, rows), sq, T_wb, corners, marker=mk, dictionary=dictionary)


def board_frame_on_floor(centre: np.ndarray, cols: int, rows: int, sq: float, yaw_deg: float,
                         up: np.ndarray = np.array([0.0, 0.0, 1.0]), origin: str = "inner") -> np.ndarray:
    """OpenCV board frame for a board lying face-up: z into the board (−up), x along yaw, y = z × x.

    ``origin`` "inner": the first inner corner (checkerboard); "outer": the pattern's corner (ChArUco).
    """
    a = math.radians(yaw_deg)
    z = -np.asarray(up, float)
    x = np.array([math.cos(a), math.sin(a), 0.0])
    y = np.cross(z, x)
    half = np.array([cols * sq / 2, rows * sq / 2])
    if origin == "inner":
        half = half - sq
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = np.asarray(centre, float) - x * half[0] - y * half[1]
    return T


# --- basin -----------------------------------------------------------------------------------

def build_basin(cfg: dict[str, Any], rng: np.random.Generator, presets: dict[str, Any],
                rng_motion: np.random.Generator) -> Built:
    """Seed 001's basin: sand floor with a slope, toys, pebbles, ArUco markers and a checkerboard."""
    b = cfg["basin"]
    L, Wd, depth = (float(get(b, k, "basin")) for k in ("length", "width", "water_depth"))
    res = float(get(b, "floor_resolution", "basin"))
    sc = S.Scene()
    up = np.array([0.0, 0.0, 1.0])

    sl = b.get("slope", {})
    x0, x1, sh = float(sl.get("x0", L)), float(sl.get("x1", L)), float(sl.get("height", 0.0))

    def ground(x: np.ndarray) -> np.ndarray:
        return np.clip((x - x0) / max(x1 - x0, 1e-9), 0.0, 1.0) * sh

    nx, ny = int(round(L / res)) + 1, int(round(Wd / res)) + 1
    xs, ys = np.linspace(0, L, nx), np.linspace(0, Wd, ny)
    X, Y = np.meshgrid(xs, ys)
    relief = TX.spectral_noise((ny, nx), rng, beta=2.0, min_wavelength=float(b.get("relief_wavelength_m", 0.03)) / res)
    relief *= float(b.get("relief_m", 0.0015))

    # Plates (markers, board) lie flat: fade the relief out around them.
    mk = cfg.get("markers", {})
    cb = cfg.get("checkerboard")
    clear = float(b.get("plate_clearance_m", 0.012))
    mask = np.ones_like(X)
    n_mod = TX.aruco_dictionary(mk.get("dictionary", "DICT_4X4_50")).markerSize + 2 if mk else 6
    plates = []
    for it in mk.get("items", []):
        full = float(mk["size"]) * (n_mod + 2 * int(mk.get("border_modules", 1))) / n_mod
        plates.append((np.asarray(it["position"], float), full / 2 * math.sqrt(2)))
    if cb:
        cols, rows = cb["squares"]
        half = np.array([cols, rows]) * float(cb["square"]) / 2 + float(cb["square"]) * float(cb.get("margin_squares", 0.5))
        c = np.asarray(cb["position"], float)
        dx = np.maximum(np.abs(X - c[0]) - half[0], 0)
        dy = np.maximum(np.abs(Y - c[1]) - half[1], 0)
        mask = np.minimum(mask, np.clip(np.hypot(dx, dy) / clear, 0, 1))
    for c, r in plates:
        d = np.maximum(np.hypot(X - c[0], Y - c[1]) - r, 0)
        mask = np.minimum(mask, np.clip(d / clear, 0, 1))
    Z = ground(X) + relief * mask ** 2
    floor_tex = tex(b["floor_texture"], (L, Wd), rng, "basin.floor_texture", wrap=False)
    fm = sc.add_texture(floor_tex)
    sc.add(S.heightfield(0.0, 0.0, L / (nx - 1), Wd / (ny - 1), Z, fm, (L, Wd), name="floor"))

    # Walls (inside faces), up past the water surface.
    wall_h = float(b.get("wall_height", depth + 0.04))
    wt = sc.add_texture(tex(b["wall_texture"], (max(L, Wd), wall_h), rng, "basin.wall_texture"))
    ext = max(L, Wd)
    for o, r in (([0, 0, wall_h], [L, 0, 0]), ([L, Wd, wall_h], [-L, 0, 0]),
                 ([L, 0, wall_h], [0, Wd, 0]), ([0, Wd, wall_h], [0, -Wd, 0])):
        rv = np.array(r, float)
        sc.add(S.quad(np.array(o, float), rv, np.array([0, 0, -wall_h - 0.01]), wt,
                      (np.linalg.norm(rv) / ext, (wall_h + 0.01) / wall_h), name="wall"))

    def floor_normal(x: float) -> np.ndarray:
        if x0 < x < x1:
            g = sh / (x1 - x0)
            n = np.array([-g, 0.0, 1.0])
            return n / np.linalg.norm(n)
        return up.copy()

    # Markers.
    dictionary = str(mk.get("dictionary", "DICT_4X4_50"))
    markers = []
    for i, it in enumerate(mk.get("items", [])):
        p = np.asarray(it["position"], float)
        if p.shape != (2,):
            raise ConfigError("expected [x, y] in metres", field=f"markers.items[{i}].position")
        n = floor_normal(p[0])
        c = np.array([p[0], p[1], float(ground(np.array(p[0])))]) + n * float(mk.get("thickness", 0.0008))
        markers.append(add_marker(sc, frame_on_surface(c, n, float(it.get("yaw", 0.0))), int(it["id"]), mk, dictionary))

    boards = []
    if cb:
        cols, rows = (int(v) for v in cb["squares"])
        c = np.array([*np.asarray(cb["position"], float), float(cb.get("thickness", 0.001))])
        T_wb = board_frame_on_floor(c, cols, rows, float(cb["square"]), float(cb.get("yaw", 0.0)))
        boards.append(add_checkerboard(sc, T_wb, cb, float(cb.get("black", 0.03)), float(cb.get("white", 0.82))))

    # Toys.
    toy_disks = []
    for i, ob in enumerate(cfg.get("objects", [])):
        toy_disks.append(add_object(sc, ob, rng, f"objects[{i}]", ground))

    # Pebbles: half-buried squashed spheres, kept off the plates and the toys.
    pb = b.get("pebbles")
    if pb:
        ptex = [sc.add_texture(tex(t, (0.03, 0.03), rng, f"basin.pebbles.textures[{i}]"))
                for i, t in enumerate(pb["textures"])]
        keep = float(pb.get("keep_out_m", 0.01))
        placed = 0
        for _ in range(int(pb["count"]) * 50):
            if placed >= int(pb["count"]):
                break
            r = rng.uniform(*pb["radius_m"])
            p = rng.uniform([r + 0.01, r + 0.01], [x0 - r, Wd - r - 0.01])
            ok = all(np.hypot(*(p - c)) > rr + r + keep for c, rr in plates + toy_disks)
            if cb:
                cc = np.asarray(cb["position"], float)
                ok &= not (abs(p[0] - cc[0]) < half[0] + r + keep and abs(p[1] - cc[1]) < half[1] + r + keep)
            if not ok:
                continue
            squash = rng.uniform(0.35, 0.6)
            sc.add(S.sphere(np.array([p[0], p[1], -0.25 * r * squash]), r, ptex[rng.integers(len(ptex))], 0.03,
                            12, 24, squash, "pebble"))
            toy_disks.append((p, r))
            placed += 1

    camera, lens = make_camera(cfg["camera"])
    medium = make_medium(cfg, presets, up, np.array([0.0, 0.0, depth]))
    m = cfg["motion"]
    duration = float(get(cfg, "duration_s", ""))
    motion = HandheldMotion(np.asarray(m["waypoints"], float), duration, rng_motion, float(m["pos_jitter_m"]),
                            float(m["tilt_deg"]), float(m["yaw_deg"]), tuple(m["band_hz"]),
                            float(m.get("start_yaw_deg", 0.0)))
    return Built(sc, camera, medium, motion, duration, markers=markers, boards=boards, dictionary=dictionary,
                 info={"world_frame": "basin floor corner; x along the 0.68 m side, y along the 0.28 m side, z up",
                       "water_surface_z": depth, "lens": lens.to_dict()})


def add_object(sc: S.Scene, ob: dict[str, Any], rng: np.random.Generator, prefix: str, ground) -> tuple[np.ndarray, float]:
    """A toy (box, sphere, cylinder, cone) standing on the floor; returns its footprint (centre, radius)."""
    kind = ob.get("type")
    p = np.asarray(ob.get("position"), float)
    if p.shape != (2,):
        raise ConfigError("expected [x, y] in metres", field=f"{prefix}.position")
    z0 = float(ground(np.array(p[0])))
    m = sc.add_texture(tex(ob.get("texture", {"kind": "plastic"}), (0.05, 0.05), rng, f"{prefix}.texture"))
    T = np.eye(4)
    T[:3, :3] = rot_z(math.radians(float(ob.get("yaw", 0.0))))
    T[:3, 3] = [p[0], p[1], z0]
    if kind == "box":
        s = [float(v) for v in ob["size"]]
        sc.add(S.box(T, tuple(s), m, 0.05, "toy_box"))
        return p, 0.5 * math.hypot(s[0], s[1])
    if kind == "sphere":
        r = float(ob["radius"])
        sq = float(ob.get("squash", 1.0))
        sc.add(S.sphere(np.array([p[0], p[1], z0 + r * sq * 0.9]), r, m, 0.05, 24, 48, sq, "toy_sphere"))
        return p, r
    if kind in ("cylinder", "cone"):
        r = float(ob["radius"])
        top = float(ob.get("top_radius", r)) if kind == "cone" else None
        sc.add(S.cylinder(T, r, float(ob["height"]), m, 0.05, 48, top, f"toy_{kind}"))
        return p, r
    raise ConfigError(f"expected box, sphere, cylinder or cone, got {kind!r}", field=f"{prefix}.type")


# --- seafloor (stereo, seed 000) -------------------------------------------------------------

def transform_scene(sc: S.Scene, T: np.ndarray) -> None:
    """Move every part of the scene by the rigid transform T (4×4), in place."""
    sc.parts = [S.transform_part(p, T) for p in sc.parts]


def rig_from_config(rc: dict[str, Any], camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """(T_body_left, T_body_right): cameras ±baseline/2 along the body x axis, each turned inwards by
    ``toe_in_deg`` about its y axis (y down, so +angle turns the optical axis towards +x)."""
    b = float(get(rc, "baseline", "rig"))
    a = math.radians(float(get(rc, "toe_in_deg", "rig")))
    TL, TR = np.eye(4), np.eye(4)
    TL[:3, :3], TL[:3, 3] = rot_y(a), [-b / 2, 0, 0]
    TR[:3, :3], TR[:3, 3] = rot_y(-a), [b / 2, 0, 0]
    return TL, TR


def build_seafloor(cfg: dict[str, Any], rng: np.random.Generator, presets: dict[str, Any],
                   rng_motion: np.random.Generator) -> Built:
    """Seed 000's experiment: a toed-in stereo rig on a manipulator 0.8 m above a seabed-like cloth.

    The scene is built in a seabed frame (z up, cloth at z = 0) and then expressed in the paper's
    world frame Σ_W: the rig (hand) frame at the start — x right, y down the image, z towards the cloth.
    """
    bg_name = str(cfg.get("background", "A"))
    bgs = cfg.get("backgrounds", {})
    if bg_name not in bgs:
        raise ConfigError(f"expected one of {', '.join(map(str, bgs))}, got {bg_name!r}", field="background")
    bg = bgs[bg_name]
    cl = cfg["cloth"]
    size = [float(v) for v in cl["size_m"]]
    centre = [float(v) for v in cl.get("centre_m", [0.0, 0.0])]
    res = float(cl.get("resolution_m", 0.005))
    sc = S.Scene()
    nx, ny = int(round(size[0] / res)) + 1, int(round(size[1] / res)) + 1
    wr = TX.spectral_noise((ny, nx), rng, beta=2.5, min_wavelength=float(cl.get("wrinkle_wavelength_m", 0.05)) / res)
    Z = wr * float(cl.get("wrinkle_m", 0.002))
    x0, y0 = centre[0] - size[0] / 2, centre[1] - size[1] / 2
    m = sc.add_texture(tex(bg["texture"], tuple(size), rng, f"backgrounds.{bg_name}.texture", wrap=False))
    sc.add(S.heightfield(x0, y0, size[0] / (nx - 1), size[1] / (ny - 1), Z, m, tuple(size), name="cloth"))
    # The tank floor around the cloth, so wide rays hit something.
    fl = sc.add_texture(tex(cfg["tank_floor_texture"], (1.0, 1.0), rng, "tank_floor_texture"))
    big = 8.0
    sc.add(S.quad(np.array([-big / 2, big / 2, -0.01]), np.array([big, 0, 0]), np.array([0, -big, 0]), fl,
                  (big, big), name="tank_floor"))

    def ground(x: np.ndarray) -> np.ndarray:
        return np.zeros_like(np.asarray(x, float))

    for i, ob in enumerate(bg.get("objects", [])):          # the "marine biological models"
        add_object(sc, ob, rng, f"backgrounds.{bg_name}.objects[{i}]", ground)

    height = float(get(cfg["rig"], "height", "rig"))
    T_S_H0 = np.eye(4)
    T_S_H0[:3, :3] = rot_z(math.radians(float(cfg["rig"].get("yaw_deg", 0.0)))) @ np.diag([1.0, -1.0, -1.0])
    T_S_H0[:3, 3] = [0.0, 0.0, height]
    T_W_S = np.linalg.inv(T_S_H0)
    transform_scene(sc, T_W_S)
    up = T_W_S[:3, :3] @ np.array([0.0, 0.0, 1.0])
    surface = T_W_S[:3, :3] @ np.array([0.0, 0.0, float(cfg.get("water_depth", 1.2))]) + T_W_S[:3, 3]

    left, lens = make_camera(cfg["camera"])
    right, _ = make_camera(cfg.get("right_camera", cfg["camera"]), "right_camera")
    TL, TR = rig_from_config(cfg["rig"], left)
    T_R_L = np.linalg.inv(TR) @ TL
    rig = StereoRig(left, right, T_R_L[:3, :3], T_R_L[:3, 3])
    medium = make_medium(cfg, presets, up, surface)
    mo = bg["motion"]
    body = SegmentMotion(np.eye(4), mo["segments"], None, float(mo.get("start_dwell", 1.0)))
    motion = SegmentMotion(np.eye(4), mo["segments"], TL, float(mo.get("start_dwell", 1.0)))
    duration = body.duration + float(mo.get("end_dwell", 1.0))
    return Built(sc, left, medium, motion, duration, rig=rig, body_motion=body,
                 info={"world_frame": "rig (hand) frame at the start (paper's Σ_W): x right, y down, z to the cloth",
                       "background": bg_name, "T_world_seabed": np.round(T_W_S, 12).tolist(),
                       "T_rig_left": TL.tolist(), "T_rig_right": TR.tolist(),
                       "rig_ground_truth": "ground_truth_rig.csv (T_world_rig: the rig centre frame Σ_H)",
                       "lens": lens.to_dict()})


# --- survey (AUV lawn-mower over a reef) -----------------------------------------------------

def reef_heightfield(t: dict[str, Any], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, Y, Z) of a rugged reef: fractal relief (1/f^β), coral heads (domes) and fine roughness."""
    L, W = (float(v) for v in t["size_m"])
    res = float(t["resolution_m"])
    nx, ny = int(round(L / res)) + 1, int(round(W / res)) + 1
    X, Y = np.meshgrid(np.linspace(0, L, nx), np.linspace(0, W, ny))
    Z = TX.spectral_noise((ny, nx), rng, beta=2.4, min_wavelength=float(t["relief_min_wavelength_m"]) / res) \
        * float(t["relief_m"])
    Z += TX.spectral_noise((ny, nx), rng, beta=1.5, min_wavelength=2.0,
                           max_wavelength=float(t["roughness_max_wavelength_m"]) / res) * float(t["roughness_m"])
    heads = t.get("coral_heads", {})
    for _ in range(int(heads.get("count", 0))):
        cx, cy = rng.uniform(0, L), rng.uniform(0, W)
        r = rng.uniform(*heads["radius_m"])
        h = rng.uniform(*heads["height_m"])
        d2 = ((X - cx) ** 2 + (Y - cy) ** 2) / (r * r)
        Z = Z + h * np.exp(-d2 ** 1.5)           # a flat-topped mound grown on the local relief
    return X, Y, Z


def reef_texture(X: np.ndarray, Y: np.ndarray, Z: np.ndarray, tx: dict[str, Any], rng: np.random.Generator,
                 size_m: tuple[float, float]) -> TX.Texture:
    """A texture baked over the whole reef: sand in the hollows, rock and coral on the highs, weed patches."""
    texel = float(tx.get("texel_m", 0.005))
    h, w = int(round(size_m[1] / texel)), int(round(size_m[0] / texel))
    import cv2
    zt = cv2.resize(Z.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    k = max(3, int(float(tx.get("hollow_scale_m", 1.5)) / texel) | 1)
    local = cv2.blur(zt, (k, k), borderType=cv2.BORDER_REFLECT)
    hi = zt - local                                          # > 0 on bumps and ridges
    gy, gx = np.gradient(zt, texel)
    slope = np.hypot(gx, gy)
    sand = TX.sand((h, w), texel, tx.get("sand", {}), rng)
    rock = TX.rock((h, w), texel, {"cracks": "ridged", **tx.get("rock", {})}, rng)
    tile = float(tx.get("weed_tile_m", 2.0))
    th = max(8, int(round(tile / texel)))
    weed = TX.weed((th, th), texel, tx.get("weed", {}), rng)
    weed = np.tile(weed, (h // th + 1, w // th + 1, 1))[:h, :w]
    jitter = TX.spectral_noise((h, w), rng, beta=2.0, min_wavelength=8) * float(tx.get("mask_noise_m", 0.05))
    a_rock = np.clip((hi + jitter - float(tx.get("rock_above_m", 0.02))) / 0.05 + slope * 0.8, 0, 1)
    wm = TX.spectral_noise((h, w), rng, beta=2.5, min_wavelength=0.5 / texel)
    a_weed = np.clip((wm - float(tx.get("weed_threshold", 0.9))) * 2.0, 0, 1) * a_rock
    img = sand * (1 - a_rock)[..., None] + rock * (a_rock - a_weed)[..., None] + weed * a_weed[..., None]
    return TX.Texture.from_linear(img, texel_m=texel, wrap=False, name="reef")


def build_survey(cfg: dict[str, Any], rng: np.random.Generator, presets: dict[str, Any],
                 rng_motion: np.random.Generator) -> Built:
    """An AUV lawn-mower survey over a reef height field, with reference markers and a ChArUco board."""
    t = cfg["terrain"]
    L, W = (float(v) for v in t["size_m"])
    res = float(t["resolution_m"])
    X, Y, Z = reef_heightfield(t, rng)
    # Reference targets lie on flattened patches (divers clear a spot and weigh them down).
    mk = cfg.get("markers", {})
    ch = cfg.get("charuco")
    targets = [(np.asarray(it["position"], float), float(mk["size"]) * 1.0) for it in mk.get("items", [])]
    if ch:
        half = np.array(ch["squares"], float) * float(ch["square"]) / 2
        targets.append((np.asarray(ch["position"], float), float(np.hypot(*half)) + 0.05))
    flat_z = []
    for c, r in targets:
        d = np.hypot(X - c[0], Y - c[1])
        z0 = float(np.median(Z[d < r])) if np.any(d < r) else 0.0
        a = np.clip((d - r) / max(0.3, r), 0, 1) ** 2
        Z = z0 * (1 - a) + Z * a
        flat_z.append(z0)
    sc = S.Scene()
    m = sc.add_texture(reef_texture(X, Y, Z, cfg["texture"], rng, (L, W)))
    sc.add(S.heightfield(0.0, 0.0, L / (X.shape[1] - 1), W / (X.shape[0] - 1), Z, m, (L, W), name="reef"))
    up = np.array([0.0, 0.0, 1.0])
    dictionary = str(mk.get("dictionary", "DICT_4X4_50"))
    markers = []
    for (c, _), z0, it in zip(targets, flat_z, mk.get("items", [])):
        centre = np.array([c[0], c[1], z0 + float(mk.get("thickness", 0.003))])
        markers.append(add_marker(sc, frame_on_surface(centre, up, float(it.get("yaw", 0.0))), int(it["id"]), mk,
                                  dictionary))
    boards = []
    if ch:
        c = np.asarray(ch["position"], float)
        T_wb = board_frame_on_floor(np.array([c[0], c[1], flat_z[-1] + 0.005]), int(ch["squares"][0]),
                                    int(ch["squares"][1]), float(ch["square"]), float(ch.get("yaw", 0.0)),
                                    origin="outer")
        boards.append(add_charuco(sc, T_wb, ch, str(ch.get("dictionary", dictionary))))

    camera, lens = make_camera(cfg["camera"])
    medium = make_medium(cfg, presets, up, np.array([0.0, 0.0, float(cfg["water_depth"])]))
    mo = cfg["motion"]
    lines = mo["lines"]
    y0, dy, n_lines = float(lines["y0"]), float(lines["spacing"]), int(lines["count"])
    xa, xb = (float(v) for v in lines["x_range"])
    wp = []
    for i in range(n_lines):
        y = y0 + i * dy
        wp += [[xa, y], [xb, y]] if i % 2 == 0 else [[xb, y], [xa, y]]
    for p in mo.get("then", []):                  # cross lines back over the pattern
        wp.append([float(v) for v in p])
    from scipy.interpolate import RegularGridInterpolator
    interp = RegularGridInterpolator((Y[:, 0], X[0]), Z, bounds_error=False, fill_value=float(np.median(Z)))

    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return interp(np.column_stack([y, x]))

    motion = LawnmowerMotion(np.asarray(wp), float(mo["speed"]), ground, tuple(mo["altitude_m"]),
                             float(mo["altitude_period_s"]), rng_motion, float(mo["turn_radius_m"]),
                             float(mo["tilt_deg"]), tuple(mo["band_hz"]), float(mo["follow_window_m"]))
    return Built(sc, camera, medium, motion, motion.duration, markers=markers, boards=boards, dictionary=dictionary,
                 info={"world_frame": "reef corner; x along the track lines, y across, z up; mean seabed near z = 0",
                       "water_surface_z": float(cfg["water_depth"]), "path_length_m": float(motion.s[-1]),
                       "lens": lens.to_dict()})


# --- pool (a diver's still camera over a tiled swimming-pool floor) ---------------------------

def build_pool(cfg: dict[str, Any], rng: np.random.Generator, presets: dict[str, Any],
               rng_motion: np.random.Generator) -> Built:
    """A swimming pool: a flat tiled floor with lane lines, tiled walls, and a diver-held camera.

    World frame: a floor corner, x along the pool, y across, z up; the floor is z = 0 and the
    water surface z = ``pool.water_depth`` (the caustics' depth).
    """
    b = cfg["pool"]
    L, Wd = (float(v) for v in b["size_m"])
    depth = float(get(b, "water_depth", "pool"))
    sc = S.Scene()
    up = np.array([0.0, 0.0, 1.0])
    fm = sc.add_texture(tex(b["floor_texture"], (L, Wd), rng, "pool.floor_texture", wrap=False))
    sc.add(S.quad(np.array([0.0, 0.0, 0.0]), np.array([L, 0.0, 0.0]), np.array([0.0, Wd, 0.0]), fm,
                  name="floor"))
    wall_h = float(b.get("wall_height", depth + 0.3))
    wt = sc.add_texture(tex(b["wall_texture"], (2.0, 2.0), rng, "pool.wall_texture", wrap=True))
    for o, r in (([0, 0, wall_h], [L, 0, 0]), ([L, Wd, wall_h], [-L, 0, 0]),
                 ([L, 0, wall_h], [0, Wd, 0]), ([0, Wd, wall_h], [0, -Wd, 0])):
        rv = np.array(r, float)
        sc.add(S.quad(np.array(o, float), rv, np.array([0, 0, -wall_h - 0.01]), wt,
                      (np.linalg.norm(rv) / 2.0, (wall_h + 0.01) / 2.0), name="wall"))
    camera, lens = make_camera(cfg["camera"])
    medium = make_medium(cfg, presets, up, np.array([0.0, 0.0, depth]))
    m = cfg["motion"]
    duration = float(get(cfg, "duration_s", ""))
    W = np.asarray(m["waypoints"], float)       # [x, y, altitude above the floor]
    motion = HandheldMotion(W, duration, rng_motion, float(m["pos_jitter_m"]), float(m["tilt_deg"]),
                            float(m["yaw_deg"]), tuple(m["band_hz"]), float(m.get("start_yaw_deg", 0.0)))
    return Built(sc, camera, medium, motion, duration,
                 info={"world_frame": "pool floor corner; x along the pool, y across, z up; floor at z = 0",
                       "water_surface_z": depth, "caustics_depth_m": depth, "lens": lens.to_dict()})


BUILDERS = {"basin": build_basin, "seafloor": build_seafloor, "survey": build_survey, "pool": build_pool}


def build(cfg: dict[str, Any], rng: np.random.Generator, presets: dict[str, Any],
          rng_motion: np.random.Generator) -> Built:
    """The scene, cameras and motion of ``cfg['scenario']``; the motion's jitter has its own random stream."""
    name = cfg.get("scenario")
    if name not in BUILDERS:
        raise ConfigError(f"expected one of {', '.join(BUILDERS)}, got {name!r}", field="scenario")
    try:
        return BUILDERS[name](cfg, rng, presets, rng_motion)
    except KeyError as e:
        raise ConfigError("missing", field=str(e.args[0])) from None
