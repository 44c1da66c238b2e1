"""Accuracy and cost of ``vbm track`` next to COLMAP's incremental mapper on simulated dives.

For each scenario (and water preset) a dataset is rendered with ``vbm.simulate`` (cached),
tracked by vbm and — on the same frames — reconstructed by pycolmap's incremental mapper
(SIFT, sequential matching, the true central intrinsics held fixed). Each method runs in its
own subprocess so that its peak memory is its own. Printed side by side: ATE RMSE after Sim(3)
alignment (m and % of path length), per-axis RMSE (mm), % frames posed, wall and CPU time,
fps, peak memory.

    .venv/bin/python bench/track_accuracy.py --scenarios basin survey --frames 600
    .venv/bin/python bench/track_accuracy.py --scenarios survey --water clear coastal turbid --no-colmap
    .venv/bin/python bench/track_accuracy.py --scenarios planar-survey   # fast stand-in (vbm.slam.synthetic)
    .venv/bin/python bench/track_accuracy.py --scenarios reef_lens --frames 450   # not tuned on: bare lens, noise

vbm runs twice: as ``vbm track`` does by default (with the offline refinement) and with
``--no-refine``; the refinement line gives the time it adds and the ATE before and after.
Mean track length (keyframes per map point) and keyframe count come from run.json. COLMAP is
given the true lens (OPENCV model, held fixed) on central cameras, and on flat-port scenes the
same one-plane central approximation vbm tracks with. Datasets and COLMAP's (slow) results are
cached in bench/out/ (gitignored).

Wall times on a shared 2-core machine are pessimistic; CPU-time fps is printed too.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from vbm.slam import peak_rss_mb  # noqa: E402  (VmHWM: a child's own peak, not its parent's)




def dataset(scenario: str, water: str | None, frames: int, seed: int, root: Path) -> Path:
    """Render (or reuse) a dataset folder."""
    name = f"{scenario}{'_' + water if water else ''}_{frames}_s{seed}"
    out = root / name
    if (out / "dataset.json").is_file():
        return out
    if scenario == "planar-survey":  # stand-in survey: lawnmower lines over a textured plane
        from vbm.slam.synthetic import lawnmower_path, write_dataset
        return write_dataset(out, lawnmower_path(frames), seed=seed)
    from vbm.simulate import generate_dataset, load_scenario
    cfg, _ = load_scenario(scenario)
    if water:
        cfg["water"] = water
    generate_dataset(cfg, out, seed=seed, frames=frames)
    return out


def working_distance(ds: Path) -> float:
    """Median camera height over the scene (m): where the flat-port approximation is fitted."""
    from vbm.io.trajectory import read_trajectory
    gt = read_trajectory(ds / "ground_truth.csv")
    return float(max(0.05, np.median(gt.positions[:, 2])))


def worker_vbm(ds: Path, out: Path, config: dict, stride: int = 1, camera: str = "camera_true.yaml") -> dict:
    from vbm.slam import track_video
    t0, c0 = time.perf_counter(), time.process_time()
    res = track_video(ds / "video.mp4", ds / camera, config, out, stride=stride)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)   # the BA worker process, after it exited
    cpu += ch.ru_utime + ch.ru_stime
    return {"wall_s": wall, "cpu_s": cpu, "frames": res.n_frames, "fps": res.fps}


def _central_camera(ds: Path, wd: float):
    from vbm.io.camera_file import load_camera
    from vbm.slam.frontend import central_model
    return central_model(load_camera(ds / "camera_true.yaml"), wd)


def worker_colmap(ds: Path, out: Path, wd: float) -> dict:
    import cv2

    from vbm._pycolmap import pycolmap
    from vbm.io.video import FrameReader
    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for fr in FrameReader(ds / "video.mp4"):
        name = f"{fr.index:06d}.png"
        if not (img_dir / name).exists():
            cv2.imwrite(str(img_dir / name), fr.image)
        names.append(name)
    info = _central_camera(ds, wd)
    cam = info.central
    d = cam.to_dict()
    # the true lens of a bare (no-port) camera, or the central approximation vbm tracks a flat port with
    params = [cam.fx, cam.fy, cam.cx, cam.cy, d.get("k1", 0.0), d.get("k2", 0.0), d.get("p1", 0.0), d.get("p2", 0.0)]
    model = "OPENCV"
    extra = [float(d.get(k, 0.0)) for k in ("k3", "k4", "k5", "k6")]
    if any(extra):                      # COLMAP's OPENCV model stops at k2: the full one has k3..k6
        model, params = "FULL_OPENCV", params + extra
    db = out / "database.db"
    if db.exists():
        db.unlink()
    t0, c0 = time.perf_counter(), time.process_time()
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = model
    ro.camera_params = ",".join(repr(float(p)) for p in params)
    pycolmap.extract_features(db, img_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro)
    pycolmap.match_sequential(db)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = False
    opts.ba_refine_extra_params = False
    opts.ba_refine_principal_point = False
    opts.random_seed = 0
    sparse = out / "sparse"
    sparse.mkdir(exist_ok=True)
    recs = pycolmap.incremental_mapping(db, img_dir, sparse, opts)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rows = []
    if recs:
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        for im in rec.images.values():
            if not im.has_pose:
                continue
            cw = im.cam_from_world()
            R = cw.rotation.matrix()
            C = -R.T @ cw.translation
            rows.append([int(Path(im.name).stem), *C.tolist()])
    rows.sort()
    np.savetxt(out / "positions.txt", np.array(rows).reshape(-1, 4))
    return {"wall_s": wall, "cpu_s": cpu, "frames": len(names), "fps": len(names) / wall}


def evaluate(positions: np.ndarray, frames: np.ndarray, ds: Path, segments: np.ndarray | None = None) -> dict:
    """ATE after Sim(3) alignment (Umeyama, as evo) and per-axis RMSE against ground truth.

    With ``segments`` (vbm's maps, each in its own world frame) every map is aligned on its own
    and the errors of all of them pooled; maps of fewer than 3 poses count as posed, not in the ATE.
    """
    from vbm.errors import DataError
    from vbm.geometry.umeyama import umeyama_alignment
    from vbm.io.trajectory import read_trajectory_table
    gt = read_trajectory_table(ds / "ground_truth.csv")
    gpos = gt[["x", "y", "z"]].to_numpy(float)
    gframe = gt["frame"].to_numpy(int)
    idx = {f: i for i, f in enumerate(gframe.tolist())}
    sel = np.array([f in idx for f in frames.tolist()], bool)
    est = positions[sel]
    ref = gpos[[idx[f] for f in frames[sel].tolist()]]
    seg = np.zeros(len(est), int) if segments is None else np.asarray(segments)[sel]
    length = float(np.sum(np.linalg.norm(np.diff(gpos, axis=0), axis=1)))
    out = {"posed_pct": 100.0 * len(est) / len(gframe), "path_m": length, "maps": len(np.unique(seg)),
           "main_posed_pct": 100.0 * float(np.sum(seg == 0)) / len(gframe)}
    errs = []
    for k in np.unique(seg):
        a = seg == k
        if a.sum() >= 3:
            try:
                R, t, c = umeyama_alignment(est[a], ref[a], with_scale=True)
            except DataError:       # a small map along a line: posed, but no Sim(3) to align it by
                continue
            errs.append((c * (R @ est[a].T)).T + t - ref[a])
    if not errs:
        return {**out, "ate_m": float("nan"), "ate_pct": float("nan"), "axis_mm": [float("nan")] * 3}
    e = np.concatenate(errs)
    ate = float(np.sqrt(np.mean(np.sum(e ** 2, 1))))
    return {**out, "ate_m": ate, "ate_pct": 100 * ate / length,
            "axis_mm": (1000 * np.sqrt(np.mean(e ** 2, 0))).tolist()}


def vbm_figures(run_dir: Path, ds: Path) -> dict:
    """ATE of a vbm run folder, its keyframe count, mean track length and refinement figures."""
    from vbm.io.trajectory import read_trajectory_table
    t = read_trajectory_table(run_dir / "trajectory.csv")
    ok = t["x"].notna().to_numpy()
    r = evaluate(t[["x", "y", "z"]].to_numpy(float)[ok], t["frame"].to_numpy(int)[ok], ds,
                 t["segment"].to_numpy(int, na_value=-1)[ok])
    info = json.loads((run_dir / "run.json").read_text())
    r["approx_rms_px"] = info["camera"]["central_approximation_rms_px"]
    ms = info.get("map_statistics", {})
    r["keyframes"] = ms.get("keyframes", info["counts"].get("keyframes"))
    r["track_len"] = ms.get("mean_track_length_keyframes", float("nan"))
    r["refinement"] = info.get("refinement", {})
    return r


def run_worker(kind: str, ds: Path, out: Path, extra: dict) -> dict:
    cmd = [sys.executable, __file__, "--worker", kind, "--dataset", str(ds), "--out", str(out),
           "--extra", json.dumps(extra)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def fps_sweep(scenario: str, seconds: float, seed: int, root: Path, rates: list[float]) -> None:
    """Frame-rate sweep: one dataset rendered at the highest rate, tracked with ``--stride`` for the others.

    Prints, per rate: frames tracked, % posed (of the frames given to the tracker), ATE (mm and %
    of the path), keyframes, how many frames were located by descriptors (wide baseline), and
    CPU ms per frame.
    """
    from vbm.io.trajectory import read_trajectory_table
    from vbm.simulate import generate_dataset, load_scenario
    base = max(rates)
    frames = int(round(seconds * base))
    out = root / f"{scenario}_{base:g}fps_{frames}_s{seed}"
    if not (out / "dataset.json").is_file():
        cfg, _ = load_scenario(scenario)
        cfg["fps"] = base
        cfg["calib"] = None           # the sweep needs no calibration images
        generate_dataset(cfg, out, seed=seed, frames=frames)
    wd = working_distance(out)
    print(f"frame-rate sweep: {scenario}, {frames} frames rendered at {base:g} fps (seed {seed})")
    print(f"{'fps':>6s} {'stride':>6s} {'frames':>6s} {'posed %':>8s} {'ATE mm':>8s} {'ATE %':>7s} {'KFs':>5s} "
          f"{'wide':>5s} {'cpu ms/fr':>9s} {'wall s':>7s} {'refine cpu s':>12s} {'maps':>5s} {'largest %':>7s}")
    for rate in sorted(rates, reverse=True):
        stride = max(1, int(round(base / rate)))
        run = out / f"run_vbm_stride{stride}"
        r = run_worker("vbm", out, run, {"config": {"camera": {"flatport_working_distance_m": wd}}, "stride": stride})
        if "error" in r:
            print(f"{base / stride:6.2f} {stride:6d} error: {r['error']}")
            continue
        t = read_trajectory_table(run / "trajectory.csv")
        ok = t["x"].notna().to_numpy()
        seg = t["segment"].to_numpy(int, na_value=-1)[ok]
        ev = evaluate(t[["x", "y", "z"]].to_numpy(float)[ok], t["frame"].to_numpy(int)[ok], out, seg)
        info = json.loads((run / "run.json").read_text())
        n_kf = int(t["keyframe"].astype(bool).sum())
        wide = info.get("wide_baseline", {}).get("frames", 0)
        main = 100.0 * float(np.max(np.unique(seg, return_counts=True)[1])) / len(t) if len(seg) else 0.0
        print(f"{base / stride:6.2f} {stride:6d} {len(t):6d} {100 * ok.mean():8.1f} {1000 * ev['ate_m']:8.2f} "
              f"{ev['ate_pct']:7.3f} {n_kf:5d} {wide:5d} {1000 * r['cpu_s'] / max(1, len(t)):9.1f} {r['wall_s']:7.1f} "
              f"{info.get('refinement', {}).get('cpu_s', float('nan')):12.1f} {ev['maps']:5d} {main:7.1f}")
    print("(the ATE is after the offline refinement, each map aligned on its own (maps of < 3 poses: posed, not in "
          "the ATE); refine cpu s: its part of the run's CPU time; largest %: frames posed in the largest map)")


def housing_dataset(name: str, housing: dict | None, frames: int, seed: int, root: Path,
                    altitude: tuple[float, float], texture: str | None, size: tuple[int, int]) -> Path:
    """The survey behind one housing (or none), altitude swept over ``altitude`` in the clip.

    No port: the same lens with its focal length × n_water (sea), i.e. the field of view it has
    behind a port, so that only the refraction differs. The altitude sinusoid has the clip's
    duration as its period, so every clip spans the whole band whatever its phase.
    """
    from vbm.simulate import generate_dataset, load_scenario
    out = root / f"housings_{name}{'_' + texture if texture else ''}_{size[0]}x{size[1]}_{frames}_s{seed}"
    if (out / "dataset.json").is_file():
        return out
    cfg, _ = load_scenario("survey")
    fps = float(cfg["fps"])
    cfg["motion"]["altitude_m"] = list(altitude)
    cfg["motion"]["altitude_period_s"] = frames / fps
    cfg["calib"] = None     # no calibration images: the true camera is used
    cfg["camera"]["lens"]["width"], cfg["camera"]["lens"]["height"] = size   # same field of view
    if texture == "sand":   # a case not tuned on: sand and weed only, no rock texture
        cfg["texture"]["rock_above_m"] = 10.0
    if housing is None:
        lens = cfg["camera"]["lens"]
        f_air = (lens["width"] / 2) / np.tan(np.radians(lens.pop("hfov_deg")) / 2)
        lens["fx"] = lens["fy"] = f_air * 1.340
        from vbm.camera.opencv import OpenCVCamera
        w, h = lens["width"], lens["height"]
        bare = OpenCVCamera(w, h, f_air, f_air, (w - 1) / 2, (h - 1) / 2, *(float(lens.get(k, 0.0)) for k in
                                                                            ("k1", "k2", "p1", "p2", "k3")))
        if name in ("no_port_fov", "no_port_fov_vig"):
            # no port, but the pixel -> angle mapping of the lens behind the GoPro's flat port (its
            # central model over the altitude band): the same field of view at the edges too, where
            # the port's pincushion narrows it beyond the paraxial x1.34 (25.8 vs 27.9 deg half-width)
            from vbm.camera.flatport import FlatPortCamera, housing_preset
            central = FlatPortCamera(bare, housing_preset("gopro_flat")).central_approximation_range(*altitude).camera
            lens.update({k: v for k, v in central.to_dict().items() if k not in ("model", "width", "height")})
        if name in ("no_port_vig", "no_port_fov_vig"):
            # no port, but the vignetting of the videos behind a port: there the lens (f_air) sees
            # its whole angle, so the rim is darker than with the x1.34 lens of the no-port control
            # (corner 0.52 vs 0.64 of the centre at the survey's 0.7 cos^4). The same light lost at
            # the corner (the renderer's vignetting_corner, its cos^4 of the bare lens' undistorted
            # corner ray); mid-edge within 0.03 of the port's. no_port_fov_vig: both, the GoPro
            # port's video without its refraction (its mapping and its rim)
            r2 = float(np.sum(bare.undistort(np.array([[0.0, 0.0]])) ** 2))
            strength = float(cfg["sensor"].get("vignetting", 0.0))
            cfg["sensor"]["vignetting_corner"] = strength * (1.0 - 1.0 / (1.0 + r2) ** 2)
        cfg["camera"]["housing"] = None
    else:
        cfg["camera"]["housing"] = housing
    generate_dataset(cfg, out, seed=seed, frames=frames)
    return out


def start_altitude(ds: Path) -> float:
    """Median camera-to-scene depth over the first frame (m), from the true pose and scene mesh:
    what an altimeter would give at initialisation (``scale.altitude_m``)."""
    import open3d as o3d

    from vbm.io.camera_file import load_camera
    from vbm.io.ply import read_triangle_mesh
    from vbm.io.trajectory import read_trajectory
    cam = load_camera(ds / "camera_true.yaml")
    T = read_trajectory(ds / "ground_truth.csv").poses()[0]
    o, d = cam.unproject(cam.pixel_grid(16).astype(float))
    ok = np.all(np.isfinite(d), axis=1)
    o, d = o[ok], d[ok]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(read_triangle_mesh(ds / "scene.ply")))
    rays = np.hstack([o @ T[:3, :3].T + T[:3, 3], d @ T[:3, :3].T]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    z = (o + t[:, None] * d)[:, 2]     # camera-frame depth of each hit
    return float(np.median(z[np.isfinite(z)]))


def scene_depth_m(ds: Path, step: int = 5) -> float:
    """Median over the clip (every ``step``-th frame) of each frame's median scene depth along the
    optical axis from the lens (m; true pose, rays of the exact camera on a 16-px grid cast on the
    scene mesh): what ``--working-distance`` stands for, the dive's typical distance to the scene,
    and what ``approx_exact`` scales each map to (its frames' median depth). ``working_distance``
    is the camera's height above the seabed's datum instead (relief and tilt make the two differ by
    several %). Cached in the dataset folder (scene_depth.json)."""
    return float(_cached(ds, "scene_depth.json", str(step), lambda: _scene_depth_m(ds, step)))


def _scene_depth_m(ds: Path, step: int) -> float:
    import open3d as o3d

    from vbm.io.trajectory import read_trajectory
    cam, scene = _true_camera_and_scene(ds)
    o, d = cam.unproject(cam.pixel_grid(16).astype(float))
    ok = np.all(np.isfinite(d), axis=1)
    o, d = o[ok], d[ok]
    med = []
    for T in read_trajectory(ds / "ground_truth.csv").poses()[::step]:
        rays = np.hstack([o @ T[:3, :3].T + T[:3, 3], d @ T[:3, :3].T]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        z = (o + t[:, None] * d)[:, 2]
        z = z[np.isfinite(z)]
        if len(z):
            med.append(float(np.median(z)))
    return float(np.median(med))


# --housings controls without a port: the paraxial field of view (focal length x 1.34), the port's
# own pixel -> angle mapping (no_port_fov: the same field of view to the image corners), and the
# port videos' vignetting (no_port_vig: the darker rim of the wider bare lens, refraction aside).
# 640x480, 300 frames, RPE medians (metric runs): no port 0.55 %, no_port_vig 0.58 % (seed 0),
# no_port_fov 0.63 % (seeds 0 1), GoPro exact 0.72 %: the mapping costs part of the GoPro's gap, vignetting none.
# Those figures predate the refinement's revisits and the port videos' snow at its true size (render.focal_in_water);
# re-run on b3d0caf (seeds 0 1 2, metric / exact): no port 0.34 %, no_port_fov 0.39 %, GoPro exact 0.40 %, deep glass
# exact 0.43 %: the exact runs are within 1.03x / 1.10x of the control with their own mapping, 1.19x / 1.28x of no port
# no_port_fov_vig, both (the GoPro port's video without its refraction; cb5115b, seeds 0 1 2): 3.1 5.4 10.0 mm,
# RPE 0.40 % (no_port_fov 2.8 3.1 3.2 mm): GoPro exact against it 1.18x ATE, 1.00x RPE; seed 2's gap is the vignetting.
CONTROLS = ("no_port", "no_port_fov", "no_port_vig", "no_port_fov_vig")
DRIFT_FRAMES = 60   # --housings: the early rotation drift is measured over this many frames (4 s at 15 fps)


def rotation_drift_deg(run_dir: Path, ds: Path, frames: int) -> float:
    """RMS over the first ``frames`` posed frames of the orientation error relative to the first
    one (deg): |log((R_0ᵀ R_k)(G_0ᵀ G_k)ᵀ)| of estimate R and truth G, gauge-free. Behind every port
    this early rotation drift, coupled to a position error on a near-planar seabed, is what
    the housings' ATE has in common (README, "Track")."""
    from vbm.geometry.quaternion import quat_to_matrix
    from vbm.io.trajectory import read_trajectory_table
    t = read_trajectory_table(run_dir / "trajectory.csv")
    t = t[t["x"].notna()].iloc[:frames]
    g = read_trajectory_table(ds / "ground_truth.csv").set_index("frame").loc[t["frame"].to_numpy(int)]
    R = quat_to_matrix(t[["qx", "qy", "qz", "qw"]].to_numpy(float))
    G = quat_to_matrix(g[["qx", "qy", "qz", "qw"]].to_numpy(float))
    E = R[0].T @ R @ np.transpose(G, (0, 2, 1)) @ G[0]             # (R_0ᵀ R_k)(G_0ᵀ G_k)ᵀ
    ang = np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return float(np.degrees(np.sqrt(np.mean(ang ** 2))))


def rotation_drift_cross_track_deg(run_dir: Path, ds: Path, frames: int) -> float:
    """The part of ``rotation_drift_deg`` about the horizontal axis across the track (deg, RMS over
    the same frames): the world-frame error rotation (G_0 R_0ᵀ) R_k G_kᵀ projected on ẑ × travel.

    Over a flat seabed a pitch along the direction of travel and a translation along it move the
    image alike (to first order in the field of view): monocular tracking's weak direction there.
    A drift mostly about this axis is that ambiguity, not a housing-specific error."""
    from scipy.spatial.transform import Rotation

    from vbm.geometry.quaternion import quat_to_matrix
    from vbm.io.trajectory import read_trajectory_table
    t = read_trajectory_table(run_dir / "trajectory.csv")
    t = t[t["x"].notna()].iloc[:frames]
    g = read_trajectory_table(ds / "ground_truth.csv").set_index("frame").loc[t["frame"].to_numpy(int)]
    R = quat_to_matrix(t[["qx", "qy", "qz", "qw"]].to_numpy(float))
    G = quat_to_matrix(g[["qx", "qy", "qz", "qw"]].to_numpy(float))
    Ew = G[0] @ R[0].T @ R @ np.transpose(G, (0, 2, 1))
    travel = np.diff(g[["x", "y", "z"]].to_numpy(float)[[0, -1]], axis=0)[0] * [1.0, 1.0, 0.0]
    axis = np.cross([0.0, 0.0, 1.0], travel / max(np.linalg.norm(travel), 1e-12))
    comp = Rotation.from_matrix(Ew).as_rotvec() @ axis
    return float(np.degrees(np.sqrt(np.mean(comp ** 2))))


def _cached(ds: Path, name: str, key: str, compute: Callable[[], Any]) -> Any:
    """``compute()``'s JSON value, cached under ``key`` in the dataset folder's ``name``."""
    cache = ds / name
    known = json.loads(cache.read_text()) if cache.is_file() else {}
    if key not in known:
        known[key] = compute()
        cache.write_text(json.dumps(known))
    return known[key]


def _true_camera_and_scene(ds: Path) -> tuple[Any, Any]:
    """The dataset's exact camera and an Open3D ray-casting scene of its mesh."""
    import open3d as o3d

    from vbm.io.camera_file import load_camera
    from vbm.io.ply import read_triangle_mesh
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(read_triangle_mesh(ds / "scene.ply")))
    return load_camera(ds / "camera_true.yaml"), scene


def view_relief_pct(ds: Path, frames: int, step: int = 10) -> float:
    """Median over the first ``frames`` frames (every ``step``-th) of the seabed's depth spread in
    view, (95th − 5th percentile) / median of the depth along a 16-px grid of rays, in %: how far the
    scene the tracker starts on is from a plane (a plane leaves pitch and along-track translation
    apart only through the field of view). Cached in the dataset folder (view_relief.json)."""
    return float(_cached(ds, "view_relief.json", f"{frames}/{step}", lambda: _view_relief_pct(ds, frames, step)))


def _view_relief_pct(ds: Path, frames: int, step: int) -> float:
    import open3d as o3d

    from vbm.io.trajectory import read_trajectory
    cam, scene = _true_camera_and_scene(ds)
    o, d = cam.unproject(cam.pixel_grid(16).astype(float))
    ok = np.all(np.isfinite(d), axis=1)
    o, d = o[ok], d[ok]
    spread = []
    for T in read_trajectory(ds / "ground_truth.csv").poses()[:frames:step]:
        rays = np.hstack([o @ T[:3, :3].T + T[:3, 3], d @ T[:3, :3].T]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        z = (o + t[:, None] * d)[:, 2]
        z = z[np.isfinite(z)]
        spread.append(100.0 * (np.percentile(z, 95) - np.percentile(z, 5)) / np.median(z))
    return float(np.median(spread))


def klt_flow_error_px(ds: Path, frames: int = 40, step: int = 2) -> tuple[float, float]:
    """RMS error (px; raw grey, CLAHE'd grey) of frame-to-frame KLT against the true flow over the
    first ``frames`` frames (every ``step``-th pair): corners of frame k, their scene points by
    casting the exact camera's rays at the true pose into the mesh, projected into frame k+1
    (errors above 3 px: lost tracks, left out). The tracker's KLT (17 px window, 3 levels) and
    CLAHE (clip 2, 8 tiles). Tracking-free, so not chaotic: whether a housing's video is measured
    worse than the no-port one, before any estimation. Cached in the dataset folder."""
    raw, clahe = _cached(ds, "klt_flow_error.json", f"{frames}/{step}", lambda: _klt_flow_error_px(ds, frames, step))
    return raw, clahe


def _klt_flow_error_px(ds: Path, frames: int, step: int) -> list[float]:
    import cv2
    import open3d as o3d

    from vbm.io.trajectory import read_trajectory
    cam, scene = _true_camera_and_scene(ds)
    Ts = read_trajectory(ds / "ground_truth.csv").poses()
    cap = cv2.VideoCapture(str(ds / "video.mp4"))
    grey = []
    for _ in range(frames + 1):
        ok, im = cap.read()
        if not ok:
            break
        grey.append(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY))
    clahe = cv2.createCLAHE(2.0, (8, 8))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03)
    errs: dict[str, list[np.ndarray]] = {"raw": [], "clahe": []}
    for k in range(0, len(grey) - 1, step):
        p = cv2.goodFeaturesToTrack(grey[k], 3000, 0.002, 5)
        if p is None:
            continue
        p = p.reshape(-1, 2).astype(float)
        o, d = cam.unproject(p)
        R, t = Ts[k][:3, :3], Ts[k][:3, 3]
        hit = scene.cast_rays(o3d.core.Tensor(np.hstack([o @ R.T + t, d @ R.T]).astype(np.float32)))["t_hit"].numpy()
        ok = np.isfinite(hit) & np.all(np.isfinite(d), axis=1)
        Xw = (o[ok] + hit[ok, None] * d[ok]) @ R.T + t
        T1 = np.linalg.inv(Ts[k + 1])
        q, okq = cam.project(Xw @ T1[:3, :3].T + T1[:3, 3])
        p, q = p[ok][okq], q[okq]
        for kind, (a, b) in (("raw", (grey[k], grey[k + 1])),
                             ("clahe", (clahe.apply(grey[k]), clahe.apply(grey[k + 1])))):
            est, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p.astype(np.float32).reshape(-1, 1, 2), None,
                                                  winSize=(17, 17), maxLevel=3, criteria=crit)
            e = np.linalg.norm(est.reshape(-1, 2) - q, axis=1)
            errs[kind].append(e[(st.ravel() == 1) & (e < 3.0)])
    return [float(np.sqrt(np.mean(np.concatenate(errs[k]) ** 2))) if errs[k] else float("nan") for k in ("raw", "clahe")]


RPE_FRAMES = 15     # --housings: relative pose error over this many frames (1 s at 15 fps)


def relative_pose_error(run_dir: Path, ds: Path, delta: int = RPE_FRAMES) -> tuple[float, float]:
    """RMS relative pose error over ``delta``-frame steps: translation in % of the true step and
    rotation in degrees, after one Sim(3) alignment of the whole run (Umeyama on positions).

    The ATE of one 300-frame clip is chaotic: the same no-port images through the unscaled, the
    metric and the index-1 exact pipelines gave 4.5 / 9.5 / 8.0 mm (640x480, seed 1), while their
    1-s RPE was 0.53 / 0.60 / 0.54 %. The ATE integrates an early drift in the weak direction; the
    RPE measures how well each stretch is tracked, averaged over the whole clip."""
    from vbm.geometry.quaternion import quat_to_matrix
    from vbm.geometry.umeyama import umeyama_alignment
    from vbm.io.trajectory import read_trajectory_table
    t = read_trajectory_table(run_dir / "trajectory.csv")
    t = t[t["x"].notna()]
    g = read_trajectory_table(ds / "ground_truth.csv").set_index("frame")
    frames = t["frame"].to_numpy(int)
    keep = np.isin(frames, g.index.to_numpy(int))
    t, frames = t[keep], frames[keep]
    g = g.loc[frames]
    if len(t) <= delta:
        return float("nan"), float("nan")
    P, Q = t[["x", "y", "z"]].to_numpy(float), g[["x", "y", "z"]].to_numpy(float)
    R, tr, c = umeyama_alignment(P, Q, with_scale=True)
    Pe = c * P @ R.T + tr
    Re = R @ quat_to_matrix(t[["qx", "qy", "qz", "qw"]].to_numpy(float))
    G = quat_to_matrix(g[["qx", "qy", "qz", "qw"]].to_numpy(float))
    i = np.flatnonzero(frames[delta:] - frames[:-delta] == delta)   # steps of exactly delta frames (no gap)
    j = i + delta
    de = np.einsum("nji,nj->ni", Re[i], Pe[j] - Pe[i])              # R_iᵀ (p_j − p_i), in camera i
    dg = np.einsum("nji,nj->ni", G[i], Q[j] - Q[i])
    et = np.linalg.norm(de - dg, axis=1) / np.maximum(np.linalg.norm(dg, axis=1), 1e-9)
    dR = np.einsum("nji,njk->nik", np.einsum("nji,njk->nik", Re[i], Re[j]), np.einsum("nji,njk->nik", G[i], G[j]))
    er = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return float(100 * np.sqrt(np.mean(et ** 2))), float(np.degrees(np.sqrt(np.mean(er ** 2))))


def _read_colmap_observations(run_dir: Path) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A run's colmap/ keyframe map: {frame: T_cw}, and per observation its frame, point index,
    undistorted (PINHOLE) pixel, plus the points [P,3] and the PINHOLE intrinsics fx fy cx cy."""
    from vbm.geometry.quaternion import quat_to_matrix
    cam = (run_dir / "colmap" / "cameras.txt").read_text().split("\n")
    fx, fy, cx, cy = map(float, [ln for ln in cam if ln and not ln.startswith("#")][0].split()[4:8])
    lines = [ln for ln in (run_dir / "colmap" / "images.txt").read_text().split("\n") if not ln.startswith("#")]
    poses, fr, pid, uv = {}, [], [], []
    for head, body in zip(lines[0::2], lines[1::2]):
        h = head.split()
        if len(h) < 10:
            continue
        frame = int(h[9].split("_")[1].split(".")[0])
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(np.array([float(h[2]), float(h[3]), float(h[4]), float(h[1])]))
        T[:3, 3] = [float(v) for v in h[5:8]]
        poses[frame] = T
        a = np.array(body.split(), float).reshape(-1, 3)
        fr.append(np.full(len(a), frame))
        pid.append(a[:, 2].astype(np.int64))
        uv.append(a[:, :2])
    ids, xyz = [], []
    for ln in (run_dir / "colmap" / "points3D.txt").read_text().split("\n"):
        if ln and not ln.startswith("#"):
            v = ln.split()
            ids.append(int(v[0]))
            xyz.append([float(x) for x in v[1:4]])
    index = {k: i for i, k in enumerate(ids)}
    pid = np.concatenate(pid)
    keep = np.array([q in index for q in pid.tolist()])
    return (poses, np.concatenate(fr)[keep], np.array([index[q] for q in pid[keep].tolist()], np.int64),
            np.concatenate(uv)[keep], np.array(xyz).reshape(-1, 3), np.array([fx, fy, cx, cy]))


def observation_fit_px(run_dir: Path, ds: Path, frames: int) -> tuple[float, float]:
    """RMS (px, each residual clipped at 3) of a run's keyframe observations in its first ``frames``
    frames, best fitted at its own poses (its central camera) and at the true ones (the dataset's
    exact camera): each point triangulated again and refined on its reprojection error, poses fixed
    (the estimate side in the tracker's central camera: behind a flat port it includes that model's error).

    Gauge- and scale-free, and far less chaotic than an ATE: truth fitting worse than the estimate
    means the measured observations disagree with the true geometry (the estimate bends to them).
    """
    from vbm.io.camera_file import load_camera
    from vbm.io.trajectory import read_trajectory
    from vbm.slam.frontend import central_model
    cam = load_camera(ds / "camera_true.yaml")
    poses, fr, pid, uv, xyz, (fx, fy, cx, cy) = _read_colmap_observations(run_dir)
    last = {}
    for f_, p_ in zip(fr.tolist(), pid.tolist()):
        last[p_] = max(last.get(p_, -1), f_)
    early = np.array([last[p_] < frames for p_ in pid.tolist()])
    fr, pid, uv = fr[early], pid[early], uv[early]
    n_obs = np.bincount(pid, minlength=len(xyz))
    sel = n_obs[pid] >= 2
    fr, pid, uv = fr[sel], pid[sel], uv[sel]
    if not len(fr):
        return float("nan"), float("nan")
    info = json.loads((run_dir / "run.json").read_text())["camera"]
    central = cam if cam.is_central else central_model(cam, float(info["working_distance_m"]),
                                                       tuple(info["depth_range_m"]), "depth_range").central
    px = central.distort(np.c_[(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy])    # the measured image pixels
    Te = np.array([poses[f_] for f_ in fr.tolist()])
    est = _best_fit_rms(central, np.linalg.inv(Te), px, pid, len(xyz))    # the tracker's camera, its poses
    true = _best_fit_rms(cam, read_trajectory(ds / "ground_truth.csv").poses()[fr], px, pid, len(xyz))
    return est, true


def _best_fit_rms(cam, Twc: np.ndarray, px: np.ndarray, pid: np.ndarray, n_points: int) -> float:
    """RMS (px, residuals clipped at 3) of observations ``px`` [N,2] of points ``pid`` seen from
    camera-to-world poses ``Twc`` [N,4,4], each point triangulated on the camera's rays (midpoint)
    and refined by Gauss-Newton on its reprojection error, poses fixed."""
    Tcw = np.linalg.inv(Twc)
    o, d = cam.unproject(px)
    o = np.einsum("nij,nj->ni", Twc[:, :3, :3], o) + Twc[:, :3, 3]
    d = np.einsum("nij,nj->ni", Twc[:, :3, :3], d)
    M = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(A, pid, M)
    np.add.at(b, pid, np.einsum("nij,nj->ni", M, o))
    used = np.unique(pid)
    X = np.full((n_points, 3), np.nan)
    X[used] = np.linalg.solve(A[used] + 1e-12 * np.eye(3), b[used][..., None])[..., 0]

    def residual(Xw: np.ndarray) -> np.ndarray:
        q, _ = cam.project(np.einsum("nij,nj->ni", Tcw[:, :3, :3], Xw[pid]) + Tcw[:, :3, 3])
        return q - px

    for _ in range(5):
        r = residual(X)
        J = np.zeros((len(px), 2, 3))
        for k in range(3):
            dX = X.copy()
            dX[:, k] += 1e-6 * (1.0 + np.abs(X[:, k]))
            J[:, :, k] = (residual(dX) - r) / (dX[:, k] - X[:, k])[pid, None]
        ok = np.all(np.isfinite(r), 1) & np.all(np.isfinite(J), (1, 2))
        H = np.zeros((n_points, 3, 3))
        g = np.zeros((n_points, 3))
        np.add.at(H, pid[ok], np.einsum("nki,nkj->nij", J[ok], J[ok]))
        np.add.at(g, pid[ok], np.einsum("nki,nk->ni", J[ok], r[ok]))
        X[used] -= np.linalg.solve(H[used] + 1e-9 * np.eye(3), g[used][..., None])[..., 0]
    e = np.linalg.norm(residual(X), axis=1)
    return float(np.sqrt(np.mean(np.minimum(e[np.isfinite(e)], 3.0) ** 2)))


def _housing_fits(housing: dict | None, base: dict, alt: float, fits: list[str],
                  controls: list[str] | None = None, model_max_px: float = 0.0,
                  scene_depth: float | None = None) -> list[tuple[str, dict]]:
    """The runs of one dataset: (fit label, track config).

    Behind a housing: the fits asked for. No port: the controls the housings are compared with,
    unscaled (``none``, for one_plane and depth_range) and given the altitude (``metric``, for
    exact), and with ``exact`` asked for also ``exact_n1``: the same images through the exact
    flat-port pipeline with every index 1 (no refraction: it must track as the lens does).
    ``controls``: only those no-port runs (``--controls``), e.g. ``metric`` alone beside exact."""
    metric = {"scale": {"altitude_m": alt}}
    exact = {"camera": {**base, "flatport_fit": "exact"}, **metric}
    if housing is None:
        runs = [("none", {"camera": base}), ("metric", {"camera": base, **metric})]
        if "exact" in fits:
            runs.append(("exact_n1", exact))
        return [r for r in runs if controls is None or r[0] in controls]
    per_fit = {"one_plane": {"camera": {**base, "flatport_fit": "one_plane"}},
               "depth_range": {"camera": {**base, "flatport_fit": "depth_range"}},
               "exact": exact,
               # exact refraction given a guessed altitude, the depth range's geometric mean (what the
               # depth-range model assumes of the scale to place its centre): the corrections at a scale
               # off by the start altitude's ratio to it
               "exact_assumed": {"camera": {**base, "flatport_fit": "exact"},
                                 "scale": {"altitude_m": float(np.sqrt(np.prod(base["flatport_depth_range_m"])))}}}
    # approx_exact: depth-range tracking, then the map scaled so that its keyframes' median depth is
    # the working distance, and the refinement on exact refraction; _lo / _hi give a working distance
    # 25 % short / 30 % long (what a user's guess may be off by; the bench's is the dive's median altitude)
    for f, k in (("approx_exact", 1.0), ("approx_exact_lo", 0.75), ("approx_exact_hi", 1.3)):
        per_fit[f] = {"camera": {**base, "flatport_fit": "approx_exact",
                                 "flatport_working_distance_m": k * base["flatport_working_distance_m"]}}
    # approx_exact given the clip's true median scene depth as the working distance (scene_depth_m), not
    # the camera's median height: the mode as good as its input can be
    if scene_depth is not None:
        per_fit["approx_exact_depth"] = {"camera": {**base, "flatport_fit": "approx_exact",
                                                    "flatport_working_distance_m": float(scene_depth)}}
    # diagnostic: the depth-range model with every outlier gate widened by the model's own maximum
    # error over the range (does the depth-range model lose its off-plane observations to the gates?)
    if "depth_range_wide" in fits:
        per_fit["depth_range_wide"] = {"camera": {**base, "flatport_fit": "depth_range"},
                                       **_widened_gates(model_max_px)}
    return [(f, per_fit[f]) for f in fits]


def _widened_gates(extra_px: float) -> dict:
    """Track-config overrides: every outlier / reprojection gate (``*outlier_px``, ``max_reproj_px``)
    of configs/track.yaml plus ``extra_px`` (the central model's max error over the range)."""
    from vbm.config import load_config

    def walk(d: dict) -> dict:
        out = {}
        for k, v in d.items():
            if isinstance(v, dict):
                sub = walk(v)
                if sub:
                    out[k] = sub
            elif (k.endswith("outlier_px") or k == "max_reproj_px") and isinstance(v, (int, float)) \
                    and not isinstance(v, bool):
                out[k] = float(v) + extra_px
        return out
    return walk(load_config("track"))


def _model_max_px(ds: Path, lo: float, hi: float) -> float:
    """The depth-range central model's max error over [lo, hi] m (px), for the camera of ``ds``."""
    from vbm.io.camera_file import load_camera
    return float(load_camera(ds / "camera_true.yaml").central_approximation_range(lo, hi).max_px)


def index_one_camera(ds: Path) -> str:
    """camera_n1.yaml beside a no-port dataset's camera: its lens behind a flat port of index 1
    everywhere (air, glass and water), i.e. the same camera through the flat-port code path."""
    from vbm.camera.flatport import FlatPortCamera, FlatPortHousing
    from vbm.io.camera_file import load_camera, save_camera
    out = ds / "camera_n1.yaml"
    if not out.is_file():
        h = FlatPortHousing.from_dict({"normal": [0.0, 0.0, 1.0], "distance": 0.03, "thickness": 0.01,
                                       "n_air": 1.0, "n_glass": 1.0, "n_water": 1.0})
        save_camera(out, FlatPortCamera(load_camera(ds / "camera_true.yaml"), h))
    return out.name


def code_version() -> str:
    """The commit the tracker runs from (``git describe --always --dirty``), kept with each cached
    run: the --housings table reuses runs, and runs of different code are not comparable (the
    revisits and tracking_normalized refinement changed the survey's RPE by ~2x)."""
    p = subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"], capture_output=True, text=True)
    return p.stdout.strip() or "unknown"


def _housing_case(a: argparse.Namespace, name: str, housing: dict | None, seed: int) -> list[tuple[str, str, int, dict]]:
    """Render (or reuse) one housing's dataset for ``seed`` and track it with every fit (cached)."""
    from vbm.io.trajectory import read_trajectory_table
    lo, hi = a.altitude
    ds = a.data / f"housings_{name}{'_' + a.texture if a.texture else ''}_{a.size[0]}x{a.size[1]}_{a.frames}_s{seed}"
    if not (ds / "dataset.json").is_file() and a.table_only:
        return []
    if not (ds / "dataset.json").is_file():   # rendered in a subprocess too (threads here only wait)
        r = run_worker("render", ds, ds, {"args": [name, housing, a.frames, seed, str(a.data), [lo, hi], a.texture,
                                                   list(a.size)]})
        if "error" in r:
            return [(name, "render", seed, r)]
    wd = working_distance(ds)
    alt = start_altitude(ds)
    base = {"flatport_working_distance_m": wd, "flatport_depth_range_m": [lo, hi]}
    rows = []
    fits = a.fits if name not in CONTROLS[1:] else [f for f in a.fits if f != "exact"]   # exact_n1: no_port's only
    wide = _model_max_px(ds, lo, hi) if housing is not None and "depth_range_wide" in fits else 0.0
    depth = scene_depth_m(ds) if housing is not None and "approx_exact_depth" in fits else None
    for fit, cfg in _housing_fits(housing, base, alt, fits, a.controls, wide, depth):
        if a.no_refine:   # the tracking stage alone (its own runs: fit label + _noref)
            fit, cfg = f"{fit}_noref", {**cfg, "refinement": {"enabled": False}}
        if a.flat_field:  # the video's vignetting removed before CLAHE (frontend.flat_field): label + _ff
            fit, cfg = f"{fit}_ff", {**cfg, "frontend": {"flat_field": {"enabled": True}}}
        out = ds / f"run_{fit}"
        cached = ds / f"result_{fit}.json"     # tracking runs are reused: the table can be re-printed
        if cached.is_file() and not a.rerun:
            r = json.loads(cached.read_text())
            if "rot_drift_deg" not in r and (out / "trajectory.csv").is_file():   # cached before the column
                r["rot_drift_deg"] = rotation_drift_deg(out, ds, DRIFT_FRAMES)
            if "obs_fit_px" not in r and (out / "colmap" / "points3D.txt").is_file():
                r["obs_fit_px"] = observation_fit_px(out, ds, DRIFT_FRAMES)
            if "rot_drift_xtrack_deg" not in r and (out / "trajectory.csv").is_file():
                r["rot_drift_xtrack_deg"] = rotation_drift_cross_track_deg(out, ds, DRIFT_FRAMES)
            r["relief_pct"] = view_relief_pct(ds, DRIFT_FRAMES)
            r["klt_err_px"] = klt_flow_error_px(ds)
            if (out / "trajectory.csv").is_file():
                r["rpe"] = relative_pose_error(out, ds)
            rows.append((name, fit, seed, r))
            continue
        if a.table_only:
            continue
        cam = index_one_camera(ds) if fit.startswith("exact_n1") else "camera_true.yaml"
        r = run_worker("vbm", ds, out, {"config": cfg, "camera": cam})
        if "error" not in r:
            t = read_trajectory_table(out / "trajectory.csv")
            ok = t["x"].notna().to_numpy()
            r.update(evaluate(t[["x", "y", "z"]].to_numpy(float)[ok], t["frame"].to_numpy(int)[ok], ds))
            info = json.loads((out / "run.json").read_text())["camera"]
            r["rot_drift_deg"] = rotation_drift_deg(out, ds, DRIFT_FRAMES)
            r["obs_fit_px"] = observation_fit_px(out, ds, DRIFT_FRAMES)
            r["rot_drift_xtrack_deg"] = rotation_drift_cross_track_deg(out, ds, DRIFT_FRAMES)
            r["relief_pct"] = view_relief_pct(ds, DRIFT_FRAMES)
            r["klt_err_px"] = klt_flow_error_px(ds)
            r["rpe"] = relative_pose_error(out, ds)
            r["approx"] = (info.get("central_approximation_rms_px") or 0.0, info.get("central_approximation_max_px")
                           or 0.0, 1000 * (info.get("axial_offset_m") or 0.0))
            r["code"] = code_version()
            cached.write_text(json.dumps(r))
        rows.append((name, fit, seed, r))
        print(name, f"seed {seed}", fit, json.dumps({k: v for k, v in r.items() if k in ("ate_m", "posed_pct", "error")}),
              file=sys.stderr, flush=True)
    return rows


def housings_main(a: argparse.Namespace) -> None:
    """``--housings``: the survey behind every preset housing and behind no port, tracked with the
    one-plane model, the depth-range model and exact refraction (metric scale from the altitude),
    on several seeds (scene, texture and path differ): median and spread of the ATE per housing
    and fit, and the goal ratios on the medians. One 300-frame clip's ATE is chaotic (a small
    change moves the scale drift of the whole clip), so one seed decides nothing: the same
    no-port images through three pipelines that should agree gave 4.5-9.5 mm. The 1-s RPE
    (``relative_pose_error``) of those runs agreed within 13 %, so the goal ratios are printed on
    it too; klt err (tracking-free) and the controls say whether a gap is in the images."""
    from concurrent.futures import ThreadPoolExecutor

    from vbm.camera.flatport import housing_presets
    lo, hi = a.altitude
    cases: list[tuple[str, dict | None]] = [(c, None) for c in CONTROLS if not a.only or c in a.only]
    cases += [(k, h.to_dict()) for k, h in housing_presets().items() if not a.only or k in a.only]
    # each case runs its tracker in subprocesses: threads only wait, --jobs of them at once
    jobs = [(name, housing, seed) for seed in a.seeds for name, housing in cases]
    t0, c0 = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        results = list(pool.map(lambda j: _housing_case(a, *j), jobs))
    rows = [r for rs in results for r in rs]
    by: dict[tuple[str, str], list[dict]] = {}
    for name, fit, seed, r in rows:
        by.setdefault((name, fit), []).append(r)
    print(f"survey, {a.frames} frames of {a.size[0]}x{a.size[1]}, altitude {lo:g}-{hi:g} m"
          f"{', texture ' + a.texture if a.texture else ''}, seeds {' '.join(map(str, a.seeds))}; "
          "ATE after Sim(3) alignment, median [min-max] over the seeds")
    print(f"{'housing':22s} {'fit':12s} {'ATE mm median':>13s} {'[min - max]':>17s} {'per seed mm':>28s} "
          f"{'posed %':>7s} {'approx rms/max px':>17s} {'cpu fps':>7s} {'vs no port':>10s} {'rot drift deg':>13s} "
          f"{'obs fit est/true px':>19s} {'x-track deg':>11s} {'relief %':>8s} {'klt err raw/clahe px':>20s} "
          f"{'RPE % / deg':>14s} {'RPE vs no port':>14s}")
    med = {k: float(np.median([r["ate_m"] for r in v if "error" not in r])) if any("error" not in r for r in v)
           else float("nan") for k, v in by.items()}
    # like against like: exact refraction has the altitude (metric scale), so it is compared with
    # the no-port run given the same altitude ("metric"); the unscaled fits with the unscaled one
    ref_of = {"exact": "metric", "metric": "metric", "exact_n1": "metric"}
    ref_of.update({f"{k}_noref": f"{v}_noref" for k, v in ref_of.items()})
    ref_of.update({f"{k}_noref": "none_noref" for k in ("none", "one_plane", "depth_range", "exact_assumed")})
    ref_of.update({f"{k}_ff": f"{v}_ff" for k, v in list(ref_of.items())})
    ref_of.update({f"{k}_ff": "none_ff" for k in ("none", "one_plane", "depth_range", "exact_assumed")})
    ref_of.update({f"{k}_noref_ff": "none_noref_ff" for k in ("none", "one_plane", "depth_range", "exact_assumed")})
    rpe_med = {k: float(np.median([r["rpe"][0] for r in v if "rpe" in r])) if any("rpe" in r for r in v)
               else float("nan") for k, v in by.items()}
    for (name, fit), v in by.items():
        ok = [r for r in v if "error" not in r]
        errs = [r["error"] for r in v if "error" in r]
        if not ok:
            print(f"{name:22s} {fit:12s} error: {errs[0] if errs else '?'}")
            continue
        ate = np.array([1000 * r["ate_m"] for r in ok])
        ap = ok[0].get("approx", (0, 0, 0))
        b = med.get(("no_port", ref_of.get(fit, "none")))
        rel = f"{med[(name, fit)] / b:10.2f}" if b and np.isfinite(b) else f"{'-':>10s}"
        rb = rpe_med.get(("no_port", ref_of.get(fit, "none")))
        rpe_rel = f"{rpe_med[(name, fit)] / rb:14.2f}" if rb and np.isfinite(rb) else f"{'-':>14s}"
        per = " ".join(f"{x:.1f}" for x in ate) + (f" +{len(errs)} err" if errs else "")
        fps = np.median([r["frames"] / r["cpu_s"] for r in ok])
        print(f"{name:22s} {fit:12s} {np.median(ate):13.2f} {f'[{ate.min():.1f} - {ate.max():.1f}]':>17s} "
              f"{per:>28s} {min(r['posed_pct'] for r in ok):7.1f} {ap[0]:8.2f}/{ap[1]:<8.2f} {fps:7.1f} {rel} "
              f"{np.median([r.get('rot_drift_deg', np.nan) for r in ok]):13.2f} "
              f"{np.median([r.get('obs_fit_px', (np.nan, np.nan))[0] for r in ok]):9.3f}/"
              f"{np.median([r.get('obs_fit_px', (np.nan, np.nan))[1] for r in ok]):<9.3f} "
              f"{np.median([r.get('rot_drift_xtrack_deg', np.nan) for r in ok]):11.2f} "
              f"{np.median([r.get('relief_pct', np.nan) for r in ok]):8.1f} "
              f"{np.median([r.get('klt_err_px', (np.nan, np.nan))[0] for r in ok]):10.3f}/"
              f"{np.median([r.get('klt_err_px', (np.nan, np.nan))[1] for r in ok]):<9.3f} "
              f"{rpe_med[(name, fit)]:7.2f}/{np.median([r.get('rpe', (np.nan, np.nan))[1] for r in ok]):<6.3f} "
              f"{rpe_rel}")
    for what, figure, ctrl in [(w, f, c) for w, f in (("ATE", med), ("RPE", rpe_med)) for c in CONTROLS]:
        for fit, goal, ref_fit in [(f + sfx, g, r + sfx) for sfx in ("", "_noref", "_ff", "_noref_ff")
                                   for f, g, r in (("exact", 1.10, "metric"), ("depth_range", 1.50, "none"), ("exact_assumed", 1.50, "none"),
                                                   ("approx_exact", 1.50, "none"), ("approx_exact_lo", 1.50, "none"),
                                                   ("approx_exact_hi", 1.50, "none"), ("approx_exact_depth", 1.50, "none"),
                                                   ("depth_range_wide", 1.50, "none"))]:
            b = figure.get((ctrl, ref_fit))
            ratios = {n: figure[(n, f)] / b for (n, f) in by if f == fit and n not in CONTROLS and b and
                      np.isfinite(figure[(n, f)])}
            if not ratios:
                continue
            worst = max(ratios, key=ratios.get)
            print(f"{what} {fit}: worst housing / {ctrl} ({ref_fit}), on medians = {ratios[worst]:.2f} ({worst}; goal <= "
                  f"{goal:.2f}): {'met' if ratios[worst] <= goal else 'NOT met'}; met by {sum(v <= goal for v in ratios.values())}"
                  f"/{len(ratios)} housings")
    codes = sorted({r.get("code", "unrecorded") for _, _, _, r in rows if "error" not in r})
    if len(codes) > 1:
        print(f"WARNING: cached runs of {len(codes)} code versions ({', '.join(codes)}): not comparable; --rerun "
              "the older ones")
    print("(exact_n1: the no-port images through the exact flat-port pipeline with all indices 1: the tracker's own "
          "run-to-run spread, refraction aside)")
    print(f"(obs fit est/true px: RMS of the keyframe observations of the first {DRIFT_FRAMES} frames at the run's "
          "estimate / at the true poses (points re-triangulated on exact rays): truth fitting worse means the "
          "observations disagree with the true geometry)")
    print(f"(rot drift deg: median over the seeds of the RMS orientation error relative to the first frame over the "
          f"first {DRIFT_FRAMES} frames, gauge-free; x-track deg: its part about the horizontal axis across the track, "
          "the pitch a flat seabed confuses with along-track motion; relief %: the seabed's depth spread in view over "
          "those frames, 95th - 5th percentile / median)")
    print("(klt err raw/clahe px: RMS of frame-to-frame KLT against the true flow over the first 40 frames, on the "
          "raw and the CLAHE'd grey video: the housing's images measured before any estimation, not chaotic)")
    print(f"(RPE: relative pose error over {RPE_FRAMES}-frame steps after one Sim(3) alignment, translation in % of the "
          "true step / rotation in deg; RPE vs no port as 'vs no port': far less chaotic than one clip's ATE)")
    print(f"(vs no port: medians; exact and metric against the no-port run given the same altitude (metric), the "
          f"unscaled fits against the unscaled no-port run (none); bench wall {time.perf_counter() - t0:.0f} s, "
          f"--jobs {a.jobs}, load average {' '.join(f'{x:.1f}' for x in __import__('os').getloadavg())})")


def print_refinement(label: str, d: dict) -> None:
    """The refinement pass of one dataset: time it added and ATE / map figures before and after."""
    a, b = d.get("vbm"), d.get("vbm-noref")
    if not a or not b or "error" in a or "error" in b:
        return
    ref = a.get("refinement", {})
    if not ref.get("enabled"):
        print(f"{label}: refinement not run ({ref.get('reason', '?')})")
        return
    bf, af = ref["before"], ref["after"]
    print(f"{label}: refinement {ref['time_s']:.1f} s wall / {ref['cpu_s']:.1f} s CPU "
          f"(run: {a['cpu_s'] - b['cpu_s']:+.1f} s CPU); ATE {1000 * b['ate_m']:.2f} -> {1000 * a['ate_m']:.2f} mm; "
          f"reprojection RMS {bf['reprojection_rms_px']:.3f} -> {af['reprojection_rms_px']:.3f} px; "
          f"observations {bf['keyframe_observations']} -> {af['keyframe_observations']} in keyframes "
          f"+ {af['frame_observations']} in {ref['frames_with_stored_observations']} other frames; "
          f"track length {bf['mean_track_length_keyframes']:.2f} -> {af['mean_track_length_keyframes']:.2f} "
          f"keyframes ({af.get('mean_track_length_frames', float('nan')):.1f} frames); "
          f"{ref['points_fused']} points fused, {ref.get('new_points', 0)} new points "
          f"({ref.get('timings_s', {}).get('new_points', 0.0):.1f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["basin", "survey"])
    ap.add_argument("--water", nargs="*", default=[None], help="water presets (configs/simulate/water.yaml)")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=REPO / "bench" / "out", help="dataset cache (gitignored)")
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--rerun-colmap", action="store_true", help="ignore a cached COLMAP run of the dataset")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--dataset", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--extra", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--fps-sweep", action="store_true",
                    help="frame-rate sweep (--rates) of the first scenario instead of the comparison")
    ap.add_argument("--rates", type=float, nargs="+", default=[30, 10, 3, 1], help="frame rates of the sweep")
    ap.add_argument("--seconds", type=float, default=40.0, help="length of the sweep's dive (s)")
    ap.add_argument("--housings", action="store_true",
                    help="the survey behind each preset housing and no port: one-plane / depth-range / exact ATE")
    ap.add_argument("--only", nargs="*", default=None, help="--housings: only these presets (no_port: the baseline)")
    ap.add_argument("--rerun", action="store_true", help="--housings: track again even when a result is cached")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2],
                    help="--housings: dataset seeds (scene, texture and path); median and spread over them")
    ap.add_argument("--fits", nargs="+", default=["one_plane", "depth_range", "exact"],
                    choices=["one_plane", "depth_range", "exact", "exact_assumed", "approx_exact", "approx_exact_lo",
                             "approx_exact_hi", "approx_exact_depth", "depth_range_wide"],
                    help="--housings: the housing fits to run (approx_exact_depth: approx_exact given the true median "
                         "scene depth as the working distance)")
    ap.add_argument("--controls", nargs="+", default=None, choices=["none", "metric", "exact_n1"],
                    help="--housings: only these no-port runs (default: those the fits call for)")
    ap.add_argument("--no-refine", action="store_true",
                    help="--housings: the runs without the offline refinement (the tracking stage's figures)")
    ap.add_argument("--table-only", action="store_true", help="--housings: print the cached runs only, run nothing")
    ap.add_argument("--jobs", type=int, default=1, help="--housings: tracking runs at once (subprocesses)")
    ap.add_argument("--altitude", nargs=2, type=float, default=[0.5, 3.0], metavar=("MIN", "MAX"),
                    help="--housings: altitude band swept during the clip (m)")
    ap.add_argument("--size", nargs=2, type=int, default=[640, 480], metavar=("W", "H"),
                    help="--housings: image size (the survey lens' field of view is kept)")
    ap.add_argument("--flat-field", action="store_true",
                    help="--housings: the runs with frontend.flat_field on (the video's vignetting removed)")
    ap.add_argument("--texture", default=None, choices=["sand"], help="--housings: another seabed (not tuned on)")
    a = ap.parse_args()
    if a.housings and not a.worker:
        housings_main(a)
        return
    if a.worker:
        extra = json.loads(a.extra)
        if a.worker == "render":
            n, h, fr, sd, root, alt, tex, size = extra["args"]
            t0 = time.process_time()
            housing_dataset(n, h, int(fr), int(sd), Path(root), tuple(alt), tex, tuple(size))
            r = {"cpu_s": time.process_time() - t0}
        else:
            r = worker_vbm(a.dataset, a.out, extra.get("config", {}), int(extra.get("stride", 1)),
                           extra.get("camera", "camera_true.yaml")) \
                if a.worker == "vbm" else worker_colmap(a.dataset, a.out, float(extra["wd"]))
        r["peak_mb"] = peak_rss_mb()
        print(json.dumps(r))
        return
    if a.fps_sweep:
        fps_sweep(a.scenarios[0], a.seconds, a.seed, a.data, a.rates)
        return
    rows = []
    for sc in a.scenarios:
        for water in a.water:
            try:
                ds = dataset(sc, water, a.frames, a.seed, a.data)
            except Exception as err:  # a scenario that does not exist yet
                print(f"{sc}: cannot render ({type(err).__name__}: {err})", file=sys.stderr)
                continue
            wd = working_distance(ds)
            label = f"{sc}{'/' + water if water else ''}"
            for meth, refine in (("vbm", True), ("vbm-noref", False)):
                cfg = {"camera": {"flatport_working_distance_m": wd}, "refinement": {"enabled": refine}}
                run_dir = ds / ("run_vbm" if refine else "run_vbm_noref")
                r = run_worker("vbm", ds, run_dir, {"config": cfg})
                if "error" not in r:
                    r.update(vbm_figures(run_dir, ds))
                rows.append((label, meth, r))
            if not a.no_colmap:
                cached = ds / "colmap" / "result.json"
                if cached.is_file() and not a.rerun_colmap:   # COLMAP takes ~200x longer: reuse its run
                    c = json.loads(cached.read_text())
                else:
                    c = run_worker("colmap", ds, ds / "colmap", {"wd": wd})
                    if "error" not in c:
                        cached.write_text(json.dumps(c))
                if "error" not in c:
                    P = np.loadtxt(ds / "colmap" / "positions.txt").reshape(-1, 4)
                    c.update(evaluate(P[:, 1:], P[:, 0].astype(int), ds))
                rows.append((label, "colmap", c))
    print(f"{'dataset':18s} {'method':9s} {'ATE mm':>8s} {'ATE %':>7s} {'x/y/z RMSE mm':>20s} {'posed %':>8s} "
          f"{'wall s':>8s} {'cpu s':>7s} {'fps':>6s} {'cpu fps':>7s} {'peak MB':>8s} {'KFs':>5s} {'track':>6s}")
    for label, meth, r in rows:
        if "error" in r:
            print(f"{label:18s} {meth:9s} error: {r['error']}")
            continue
        ax = "/".join(f"{v:.2f}" for v in r["axis_mm"])
        kf = f"{r['keyframes']:5d}" if r.get("keyframes") is not None else f"{'-':>5s}"
        tl = f"{r['track_len']:6.2f}" if r.get("track_len") is not None else f"{'-':>6s}"
        print(f"{label:18s} {meth:9s} {1000 * r['ate_m']:8.2f} {r['ate_pct']:7.3f} {ax:>20s} {r['posed_pct']:8.1f} "
              f"{r['wall_s']:8.1f} {r['cpu_s']:7.1f} {r['frames'] / r['wall_s']:6.1f} {r['frames'] / r['cpu_s']:7.1f} "
              f"{r['peak_mb']:8.0f} {kf} {tl}" + (f"  {r['maps']} maps, main {r['main_posed_pct']:.1f} % posed"
                                                 if r.get("maps", 1) > 1 else ""))
    print("(KFs: keyframes in the map; track: mean keyframes observing a map point)")
    by = {}
    for label, meth, r in rows:
        by.setdefault(label, {})[meth] = r
    for label, d in by.items():
        print_refinement(label, d)
        if "vbm" in d and "colmap" in d and "error" not in d["vbm"] and "error" not in d["colmap"]:
            print(f"{label}: vbm is {d['colmap']['wall_s'] / d['vbm']['wall_s']:.1f}x faster than COLMAP (wall), "
                  f"{d['colmap']['cpu_s'] / d['vbm']['cpu_s']:.1f}x (CPU)")


if __name__ == "__main__":
    main()
