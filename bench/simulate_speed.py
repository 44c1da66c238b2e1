"""Rendering speed of `vbm simulate` at 640×480 and a contact sheet of every scenario and turbidity.

    .venv/bin/python bench/simulate_speed.py [--frames 60] [--scenarios basin,seafloor,survey]

Prints, per scenario: scene build time, triangles, and frames rendered per second (one camera;
ray transform + Open3D cast + numba shading + sensor), the cast alone, the cores the process
really got, CPU ms per frame and the frame rate that CPU time allows on 2 free cores. Writes
bench/out/simulate_contact_sheet.png: rows of frames of each scenario, then one survey view under
each turbidity preset. Timings on a shared machine are pessimistic: they say how many cores the
process really got (CPU time / wall time).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

from vbm.simulate.dataset import load_scenario, scenarios_dir
from vbm.simulate.render import Renderer
from vbm.simulate.scenarios import build
from vbm.simulate.water import Medium, Sensor, load_water_presets, resolve_water

OUT = Path(__file__).resolve().parent / "out"


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def bench_scenario(name: str, n_frames: int, presets: dict) -> tuple[list[np.ndarray], dict]:
    cfg, _ = load_scenario(name)
    t0 = time.perf_counter()
    built = build(cfg, np.random.default_rng(0), presets, np.random.default_rng(1))
    t_build = time.perf_counter() - t0
    sensor = Sensor.from_config(cfg["sensor"])
    r = Renderer(built.scene, built.camera, built.medium, sensor)
    fps = float(cfg.get("fps", 30))
    n_total = int(built.duration * fps)
    idx = np.linspace(0, n_total - 1, n_frames).astype(int)
    poses = built.motion.poses(idx / fps)
    r.render(poses[:1], 0)                          # warm-up (numba JIT cache load, first BVH use)
    snow = None
    if cfg.get("render", {}).get("marine_snow"):
        from vbm.simulate.dataset import _snow_params
        snow = _snow_params(cfg["render"], 0, cfg.get("snow_defaults", {}))
    # Time the cast alone, then whole frames.
    import open3d.core as o3c
    t_cast = 0.0
    for T in poses[: min(10, n_frames)]:
        from vbm.simulate.render import _transform_rays
        _transform_rays(r.o_cam, r.d_cam, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), r._rays)
        t1 = time.perf_counter()
        r.raycaster.cast_rays(o3c.Tensor.from_numpy(r._rays))["t_hit"].numpy()
        t_cast += time.perf_counter() - t1
    t_cast /= min(10, n_frames)
    frames = []
    c0, w0 = time.process_time(), time.perf_counter()
    for k, T in enumerate(poses):
        frames.append(r.render(T[None], k, snow, idx[k] / fps))
    wall = time.perf_counter() - w0
    cpu = time.process_time() - c0
    stats = {"build_s": t_build, "triangles": built.scene.n_triangles, "fps": n_frames / wall,
             "cast_ms": t_cast * 1e3, "frame_ms": wall / n_frames * 1e3, "cores_used": cpu / wall,
             "cpu_ms": cpu / n_frames * 1e3}
    sheet = [label(frames[i], f"{name} t={idx[i] / fps:.1f}s") for i in np.linspace(0, n_frames - 1, 4).astype(int)]
    if built.rig is not None:
        rr = Renderer(built.scene, built.rig.right, built.medium, sensor, packed=r.packed, raycaster=r.raycaster)
        rr.exposure = r.exposure
        T = poses[len(poses) // 2] @ built.rig.T_left_right
        sheet[-1] = label(rr.render(T[None], 1), f"{name} right t={idx[len(poses) // 2] / fps:.1f}s")
    extra = {"built": built, "renderer": r, "cfg": cfg, "pose": poses[len(poses) // 3]}
    return sheet, {**stats, **extra}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60, help="frames timed per scenario")
    ap.add_argument("--scenarios", default="basin,seafloor,seafloor_b,survey")
    args = ap.parse_args()
    presets = load_water_presets(scenarios_dir() / "water.yaml")
    rows = []
    print(f"vbm simulate rendering speed, 640x480, {os.cpu_count()} cores shared with other work "
          f"(load average {os.getloadavg()[0]:.1f})")
    print(f"{'scenario':12s} {'build s':>8s} {'triangles':>10s} {'cast ms':>8s} {'frame ms':>9s} "
          f"{'frames/s':>9s} {'cores':>6s} {'CPU ms':>7s} {'2-core est':>10s}")
    last = None
    for name in args.scenarios.split(","):
        sheet, st = bench_scenario(name, args.frames, presets)
        rows.append(np.hstack(sheet))
        # CPU time per frame is far less sensitive to other processes than wall time; with both
        # cores free the frame rate would be about 2 cores / CPU time (an upper estimate).
        print(f"{name:12s} {st['build_s']:8.1f} {st['triangles']:10d} {st['cast_ms']:8.1f} {st['frame_ms']:9.1f} "
              f"{st['fps']:9.1f} {st['cores_used']:6.2f} {st['cpu_ms']:7.1f} {2000.0 / st['cpu_ms']:10.1f}",
              flush=True)
        last = st if name == "survey" else last or st
    # Turbidity: one view of the last scenario under every preset.
    built, r, cfg, T = last["built"], last["renderer"], last["cfg"], last["pose"]
    tiles = []
    for pname in presets:
        med = Medium.from_config(resolve_water(pname, presets), cfg.get("light", {}), built.medium.up,
                                 built.medium.surface)
        rt = Renderer(built.scene, built.camera, med, Sensor.from_config(cfg["sensor"]), packed=r.packed,
                      raycaster=r.raycaster)
        tiles.append(label(rt.render(T[None], 5), f"{cfg['scenario']}: {pname} water"))
    rows.append(np.hstack(tiles[:4] + [np.zeros_like(tiles[0])] * (4 - len(tiles[:4]))))
    sheet = np.vstack([cv2.resize(row, (row.shape[1] // 2, row.shape[0] // 2), interpolation=cv2.INTER_AREA)
                       for row in rows])
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "simulate_contact_sheet.png"
    cv2.imwrite(str(path), sheet)
    print(f"contact sheet: {path}")


if __name__ == "__main__":
    main()
