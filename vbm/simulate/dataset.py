"""``generate_dataset``: a scenario config in, a complete dataset folder out.

DATASET_DIR gets ``video.mp4`` (+ ``right.mp4`` for stereo), ``ground_truth.csv`` (exact T_wc
per frame), ``camera_true.yaml`` / ``rig_true.yaml``, ``calib/water/*.png``, ``calib/air/*.png``,
``calib/board.yaml``, ``markers_layout.yaml``, ``scene.ply`` and ``dataset.json`` (written last:
its presence means the dataset is complete). Every file is written atomically; the same
scenario and seed give the same bytes (the mp4 encoder permitting).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import yaml

import vbm
from vbm.config import configs_dir, load_yaml, merge
from vbm.errors import ConfigError, InputError
from vbm.io.atomic import atomic_write_text, write_image
from vbm.simulate import calib as C
from vbm.simulate.render import Renderer
from vbm.simulate.scenarios import Built, build
from vbm.simulate.water import Medium, Sensor, load_water_presets, resolve_water, timestamp_text

Progress = Callable[[str, int, int], None]

# Seconds spent rendering video frames / in total, and frames rendered, by the last generate_dataset call.
LAST_TIMING: dict[str, float] = {}


def scenarios_dir() -> Path:
    return configs_dir() / "simulate"


def load_scenario(scenario: str | Path | dict[str, Any]) -> tuple[dict[str, Any], str]:
    """(config, source) of a YAML path, a bare name (``basin`` -> configs/simulate/basin.yaml) or a dict.

    ``extends: NAME`` deep-merges the file over another scenario; everything is merged over
    ``configs/simulate/defaults.yaml``.
    """
    cfg, src = _load_raw(scenario)
    if "scenario" not in cfg:
        raise ConfigError("missing; expected basin, seafloor or survey", path=src, field="scenario")
    cfg = merge(load_yaml(scenarios_dir() / "defaults.yaml"), cfg)
    _check_numbers(cfg, src)
    return cfg, src


def _check_numbers(cfg: dict[str, Any], src: str) -> None:
    """Every number finite (``.nan`` would render nothing and write a bare NaN into dataset.json);
    the frame rate and duration positive numbers (they size the video)."""
    stack: list[tuple[str, Any]] = [("", cfg)]
    while stack:
        name, v = stack.pop()
        if isinstance(v, dict):
            stack += [(f"{name}.{k}" if name else str(k), x) for k, x in v.items()]
        elif isinstance(v, list):
            stack += [(f"{name}[{i}]", x) for i, x in enumerate(v)]
        elif isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"expected a finite number, got {v}", path=src, field=name)
    for key in ("fps", "duration_s"):
        if key in cfg:
            v = cfg[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"expected a number > 0, got {v!r}", path=src, field=key)


def _load_raw(scenario: str | Path | dict[str, Any]) -> tuple[dict[str, Any], str]:
    if isinstance(scenario, dict):
        cfg, src = dict(scenario), "<dict>"
    else:
        p = Path(scenario)
        if p.suffix.lower() not in (".yaml", ".yml") and not p.exists() and len(p.parts) == 1:
            cand = scenarios_dir() / f"{p.name}.yaml"
            if not cand.exists():
                known = sorted(q.stem for q in scenarios_dir().glob("*.yaml") if q.stem not in ("water", "defaults"))
                raise InputError(f"no scenario named '{p.name}' (known: {', '.join(known)})", path=str(scenario))
            p = cand
        cfg, src = load_yaml(p), str(p)
    if "extends" in cfg:
        base, _ = _load_raw(str(cfg["extends"]))
        cfg = merge(base, {k: v for k, v in cfg.items() if k != "extends"})
    return cfg, src


def _noise_key(seed: int, stream: int, index: int) -> int:
    return ((seed & 0xFFFFFFFF) << 32 | (stream & 0xFF) << 24 | (index & 0xFFFFFF)) & 0xFFFFFFFFFFFFFFFF


def _overlay(img: np.ndarray, text: str) -> np.ndarray:
    """Burn a webcam clock into the bottom-left corner (white with a dark outline)."""
    org = (8, img.shape[0] - 10)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    return img


def layout_dict(built: Built) -> dict[str, Any]:
    """markers_layout.yaml (docs/internals.md): free markers and ChArUco boards with world corners."""
    d: dict[str, Any] = {"dictionary": built.dictionary, "markers": []}
    for m in built.markers:
        d["markers"].append({"id": int(m.id), "size": float(m.size),
                             "T_world_marker": np.round(m.T_world_marker, 12).tolist(),
                             "corners": np.round(m.corners, 12).tolist()})
    boards = [b for b in built.boards if b.kind == "charuco"]
    if boards:
        d["boards"] = [{"type": "charuco", "dictionary": b.dictionary, "squares": list(b.squares),
                        "square": b.square, "marker": b.marker,
                        "T_world_board": np.round(b.T_world_board, 12).tolist()} for b in boards]
    return d


def _versions() -> dict[str, str]:
    import numba
    import open3d
    import scipy
    return {"vbm": vbm.__version__, "numpy": np.__version__, "opencv": cv2.__version__,
            "open3d": open3d.__version__, "numba": numba.__version__, "scipy": scipy.__version__}


def generate_dataset(scenario: str | Path | dict[str, Any], out_dir: str | Path, seed: int = 0,
                     frames: int | None = None, progress: Progress | None = None) -> Path:
    """Render the dataset of ``scenario`` into ``out_dir``; returns ``out_dir``.

    ``frames`` limits the video to its first N frames (default: the scenario's duration × fps).
    ``progress(stage, done, total)`` is called as work proceeds (stages: scene, calib_water,
    calib_air, video). A wrong setting raises ConfigError naming the scenario file and field.
    """
    cfg, src = load_scenario(scenario)
    try:
        return _generate(cfg, src, Path(out_dir), int(seed), frames, progress)
    except ConfigError as e:
        if e.path is not None:
            raise
        msg = str(e).split(": ", 1)[1] if e.field else str(e)
        raise ConfigError(msg, path=src, field=e.field) from None
    except KeyError as e:  # a required setting the scenario builders index directly
        raise ConfigError(f"missing setting {e}", path=src) from None
    except (TypeError, ValueError) as e:  # float("abc"), int([1]) ... deep in a builder
        raise ConfigError(f"a setting has the wrong type or value ({e})", path=src) from None


def _generate(cfg: dict[str, Any], src: str, out: Path, seed: int, frames: int | None,
              progress: Progress | None) -> Path:
    t_start = time.perf_counter()
    prog = progress or (lambda stage, done, total: None)
    presets = load_water_presets(scenarios_dir() / "water.yaml")
    seq = np.random.SeedSequence(int(seed))
    rng_scene, rng_motion, rng_calib = (np.random.default_rng(s) for s in seq.spawn(3))
    resolve_water(cfg.get("water", "clear"), presets)        # a wrong preset fails before any work
    prog("scene", 0, 1)
    built = build(cfg, rng_scene, presets, rng_motion)
    prog("scene", 1, 1)

    fps = float(cfg.get("fps", 30))
    n_total = int(round(built.duration * fps))
    n = n_total if frames is None else int(frames)
    if n < 1 or n > n_total:
        raise ConfigError(f"expected 1..{n_total} frames ({built.duration:g} s at {fps:g} fps), got {n}",
                          field="frames")
    sensor = Sensor.from_config(cfg.get("sensor", {}))
    rcfg = cfg.get("render", {})

    # Small files first.
    out.mkdir(parents=True, exist_ok=True)
    from vbm.io.camera_file import save_camera, save_rig
    if built.rig is not None:
        save_rig(out / "rig_true.yaml", built.rig, calibration={"source": "vbm simulate (ground truth)"})
    else:
        save_camera(out / "camera_true.yaml", built.camera, calibration={"source": "vbm simulate (ground truth)"})
    atomic_write_text(out / "markers_layout.yaml",
                      "# Fiducials of the simulated scene (world frame of the dataset), metres.\n"
                      + yaml.safe_dump(layout_dict(built), sort_keys=False, default_flow_style=None))
    V, F, *_ = built.scene.mesh_arrays()
    from vbm.simulate.scene import write_mesh_ply
    write_mesh_ply(out / "scene.ply", V, F, built.scene.vertex_colours())

    t_grid = np.arange(n) / fps
    poses = built.motion.poses(t_grid)
    ortho_gsd = orthophoto_gsd(cfg, built, poses)
    if ortho_gsd is not None:
        from vbm.simulate.orthophoto import write_orthophoto
        write_orthophoto(out, built.scene, ortho_gsd)
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv
    write_trajectory_csv(out / "ground_truth.csv",
                         trajectory_table(np.arange(n), t_grid, poses, ["tracked"] * n))
    if built.rig is not None and built.body_motion is not None:
        write_trajectory_csv(out / "ground_truth_rig.csv",
                             trajectory_table(np.arange(n), t_grid, built.body_motion.poses(t_grid),
                                              ["tracked"] * n))

    calib_info = write_calibration(cfg, built, sensor, out, rng_calib, int(seed), presets, prog)

    # The video(s).
    from vbm.io.video import VideoWriter
    vcfg = cfg.get("video", {})
    fourcc = str(vcfg.get("fourcc", "mp4v"))
    cams = [("video.mp4", built.camera, np.eye(4))]
    if built.rig is not None:
        cams.append(("right.mp4", built.rig.right, built.rig.T_left_right))
    renderers = []
    r0 = Renderer(built.scene, cams[0][1], built.medium, sensor, float(rcfg.get("lod_bias", 0.0)))
    renderers.append(r0)
    for _, cam, _ in cams[1:]:
        renderers.append(Renderer(built.scene, cam, built.medium, sensor, float(rcfg.get("lod_bias", 0.0)),
                                  packed=r0.packed, raycaster=r0.raycaster))
    if rcfg.get("caustics"):
        from vbm.simulate.caustics import Caustics
        cc = dict(rcfg["caustics"]) if isinstance(rcfg["caustics"], dict) else {}
        if "caustics_depth_m" not in built.info:
            raise ConfigError(f"caustics are rendered on a flat floor; the {cfg['scenario']} scenario has none",
                              field="render.caustics")
        for r in renderers:
            r.caustics = Caustics.from_config(cc, float(built.info["caustics_depth_m"]),
                                              float(cc.get("n_water", 1.333)), int(seed))
    stills = cfg.get("stills")
    if stills is True:
        stills = {}
    if stills is not None and stills is not False and not isinstance(stills, dict):
        raise ConfigError(f"expected true, false or a mapping (format, jpeg_quality, prefix), got {stills!r}",
                          field="stills")
    if stills is not None and stills is not False:
        fmt = str(stills.get("format", "jpg")).lower()
        if fmt not in ("png", "jpg"):
            raise ConfigError(f"expected png or jpg, got {fmt!r}", field="stills.format")
        still_params = [cv2.IMWRITE_JPEG_QUALITY, int(stills.get("jpeg_quality", 85))] if fmt == "jpg" else []
        (out / "stills").mkdir(exist_ok=True)
    nsub = max(1, int(rcfg.get("motion_blur_subframes", 1)))
    t_exp = float(rcfg.get("exposure_time_s", 0.0))
    snow = _snow_params(rcfg, int(seed), cfg.get("snow_defaults", {}))
    overlay = bool(rcfg.get("timestamp_overlay", False))
    epoch = float(cfg.get("start_epoch", 0.0))
    w, h = built.camera.image_size
    writers = [VideoWriter(out / name, fps, (w, h), fourcc=fourcc) for name, _, _ in cams]
    t_render = 0.0
    try:
        for k in range(n):
            t = k / fps
            ts = t + (np.linspace(-0.5, 0.5, nsub) * t_exp if nsub > 1 else np.zeros(1))
            P = built.motion.poses(ts)
            for ci, ((_, _, T_lc), r, wr) in enumerate(zip(cams, renderers, writers)):
                if ci > 0:       # a rig shares one auto-exposure and white balance (set by the left camera)
                    r.exposure, r.white_balance = renderers[0].exposure, renderers[0].white_balance
                t0 = time.perf_counter()
                img = r.render(P @ T_lc, _noise_key(int(seed), ci, k), snow, t)
                t_render += time.perf_counter() - t0
                if overlay:
                    img = _overlay(img, timestamp_text(epoch, t))
                wr.write(img)
                if stills is not None and stills is not False and ci == 0:   # no EXIF: vbm times such a folder by --fps
                    write_image(out / "stills" / f"{stills.get('prefix', 'IMG_')}{k:04d}.{fmt}", img, still_params)
            prog("video", k + 1, n)
        for wr in writers:
            wr.close()
    except BaseException:
        for wr in writers:
            wr.abort()
        raise

    info = {
        "scenario": cfg["scenario"], "scenario_file": src, "seed": int(seed), "frames": n, "fps": fps,
        "duration_s": n / fps, "image_size": [w, h], "versions": _versions(),
        "camera": "rig_true.yaml" if built.rig is not None else "camera_true.yaml",
        "videos": [name for name, _, _ in cams], "ground_truth": "ground_truth.csv",
        "ground_truth_of": "left camera" if built.rig is not None else "camera",
        "water": built.medium.name, "triangles": built.scene.n_triangles,
        "markers": [int(m.id) for m in built.markers], "dictionary": built.dictionary,
        "boards": [{"type": b.kind, "squares": list(b.squares), "square": b.square,
                    "T_world_board": np.round(b.T_world_board, 12).tolist(),
                    "corners": np.round(b.corners, 12).tolist()} for b in built.boards],
        "calib": calib_info, **built.info, "config": cfg,
    }
    # Timings vary from run to run, so they stay out of the (bit-identical) files.
    LAST_TIMING.clear()
    LAST_TIMING.update(render_seconds=t_render, total_seconds=time.perf_counter() - t_start, frames=n * len(cams))
    atomic_write_text(out / "dataset.json", json.dumps(info, indent=2, sort_keys=False, allow_nan=False) + "\n")
    return out


def orthophoto_gsd(cfg: dict[str, Any], built: Built, poses: np.ndarray) -> float | None:
    """Pixel size (m) of the true orthophoto: ``orthophoto.gsd_m`` of the scenario, else the camera's
    median footprint (height over the scene's median z / focal length in water); None when the
    world is not z-up (the orthophoto looks down the world's z)."""
    up = np.asarray(built.medium.up, float)
    if abs(up[2]) < 0.99:
        return None
    o = cfg.get("orthophoto", {}) or {}
    if o.get("gsd_m") is not None:
        return float(o["gsd_m"])
    V = built.scene.mesh_arrays()[0]
    height = float(np.median(poses[:, 2, 3]) - np.median(V[:, 2]))
    lens = getattr(built.camera, "lens", built.camera)
    n = getattr(getattr(built.camera, "housing", None), "n_water", 1.0)
    f = float(lens.fx) * float(n)
    return max(height / f, 1e-4) if height > 0 else None


def write_orthophoto_only(scenario: str | Path | dict[str, Any], out_dir: str | Path, seed: int = 0,
                          frames: int | None = None, gsd: float | None = None, png: bool = True) -> dict[str, Path]:
    """The true orthophoto of a scenario's scene (same seed → the same scene as ``generate_dataset``),
    without rendering the video: for datasets made before vbm simulate wrote one."""
    from vbm.simulate.orthophoto import write_orthophoto

    cfg, _ = load_scenario(scenario)
    presets = load_water_presets(scenarios_dir() / "water.yaml")
    rng_scene, rng_motion, _ = (np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(3))
    built = build(cfg, rng_scene, presets, rng_motion)
    fps = float(cfg.get("fps", 30))
    n = int(round(built.duration * fps)) if frames is None else int(frames)
    auto = orthophoto_gsd(cfg, built, built.motion.poses(np.arange(n) / fps))
    if auto is None:
        raise ConfigError("this scenario's world is not z-up: no orthophoto", field="orthophoto")
    return write_orthophoto(out_dir, built.scene, float(gsd or auto), png=png)


def _snow_params(rcfg: dict[str, Any], seed: int, defaults: dict[str, Any]) -> dict[str, Any] | None:
    """Marine-snow settings: ``render.marine_snow`` over ``snow_defaults`` (defaults.yaml), or None when off."""
    s = rcfg.get("marine_snow")
    if not s:
        return None
    if s is True:
        s = {}
    if not isinstance(s, dict):
        raise ConfigError("expected false, true or a mapping of marine-snow settings", field="render.marine_snow")
    p = {**defaults, **s, "seed": seed}
    for k in ("density", "cell", "size", "brightness", "defocus", "min_range", "max_range", "sink_speed"):
        if isinstance(p.get(k), bool) or not isinstance(p.get(k), (int, float)):
            raise ConfigError(f"expected a number, got {p.get(k)!r}", field=f"render.marine_snow.{k}")
        p[k] = float(p[k])
    return p


def write_calibration(cfg: dict[str, Any], built: Built, sensor: Sensor, out: Path, rng: np.random.Generator,
                      seed: int, presets: dict[str, Any], prog: Progress) -> dict[str, Any]:
    """calib/water/*.png, calib/air/*.png (stereo: left/ and right/ subfolders) and calib/board.yaml."""
    cc = cfg.get("calib")
    if not cc:
        return {}
    cb = cfg.get("checkerboard") or cc.get("board")
    if not cb:
        raise ConfigError("expected a checkerboard: block (squares, square) for the calibration images",
                          field="checkerboard")
    board = C.CalibBoard(tuple(int(v) for v in cb["squares"]), float(cb["square"]))
    c_in, r_in = board.inner
    atomic_write_text(out / "calib" / "board.yaml",
                      "# The calibration board of calib/water and calib/air (vbm calibrate --board-file).\n"
                      + yaml.safe_dump({"type": "chessboard", "squares": list(board.squares),
                                        "inner_corners": [c_in, r_in], "square": board.square},
                                       sort_keys=False, default_flow_style=None))
    fmt = str(cc.get("image_format", "png")).lower()
    if fmt not in ("png", "jpg"):
        raise ConfigError(f"expected png or jpg, got {fmt!r}", field="calib.image_format")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(cc.get("jpeg_quality", 95))] if fmt == "jpg" else \
        [cv2.IMWRITE_PNG_COMPRESSION, 9]
    info: dict[str, Any] = {"board": {"squares": list(board.squares), "square": board.square}}
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv
    for stream, where in ((1, "water"), (2, "air")):
        sub = cc.get(where)
        if not sub:
            continue
        count = int(sub.get("count", 20))
        bg = float(sub.get("background_m", 2.0))
        scene_cfg = cfg.get("calib_scene", {})
        sc = C.board_scene(board, cc, rng, bg, int(cc.get("square_px", 48)), scene_cfg)
        up = np.array([0.0, -1.0, 0.0])                  # the board stands upright: board y is down
        if where == "water":
            medium = Medium.from_config(resolve_water(cfg.get("water", "clear"), presets), cfg.get("light", {}),
                                        up, np.array([0.0, -1.0, 0.0]))
        else:
            medium = Medium.air(cfg.get("light", {}), up, background=scene_cfg.get("air_background", [0.3] * 3))
        cams = [("", built.camera if where == "water" else _lens(built.camera))]
        if built.rig is not None:
            right = built.rig.right if where == "water" else _lens(built.rig.right)
            cams = [("left/", cams[0][1]), ("right/", right)]
        poses = C.sample_poses(cams[0][1], board, count, rng, tuple(sub.get("distance_m", [0.2, 1.5])),
                               float(sub.get("max_tilt_deg", 40)), float(sub.get("max_roll_deg", 30)),
                               float(cc.get("margin_px", 6)), f"calib.{where}",
                               cams[1][1] if len(cams) > 1 else None,
                               built.rig.T_left_right if len(cams) > 1 else None,
                               float(cc.get("min_square_px", 0.0)),
                               tuple(scene_cfg.get("target_band", (0.05, 0.95))), cc.get("outside"))
        for ci, (prefix, cam) in enumerate(cams):
            T_lc = np.eye(4) if ci == 0 else built.rig.T_left_right

            def save(i: int, img: np.ndarray, prefix=prefix) -> None:
                write_image(out / "calib" / where / f"{prefix}{i:04d}.{fmt}", img, params)
                prog(f"calib_{where}", i + 1 + ci * count, count * len(cams))
            visible = C.render_targets(cam, medium, sensor, board, cc, sc, poses @ T_lc,
                                       _noise_key(seed, 16 + stream * 4 + ci, 0) >> 24,
                                       _noise_key(seed, 16 + stream * 4, 0) >> 24, save)
            if ci == 0:
                atomic_write_text(out / "calib" / f"{where}_visible.csv",
                                  "image,visible_corners,corners\n" + "".join(
                                      f"{i:04d}.{fmt},{v},{c_in * r_in}\n" for i, v in enumerate(visible)))
        write_trajectory_csv(out / "calib" / f"{where}_poses.csv",
                             trajectory_table(np.arange(count), np.arange(count, dtype=float), poses,
                                              ["tracked"] * count))
        info[where] = {"images": count, "distance_m": list(sub.get("distance_m", [0.2, 1.5])),
                       "poses": f"calib/{where}_poses.csv (T_wc, world = board frame)"}
    return info


def _lens(camera):
    return getattr(camera, "lens", camera)
