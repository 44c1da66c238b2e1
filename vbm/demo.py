"""The whole chain on a dataset folder, as a new user's first run (``vbm demo``).

calibrate (under-water board images, flat-port model) → track (the dive video with that
camera) → markers (fiducial ground truth) → evaluate (Sim(3) alignment, APE/RPE, map error)
→ map (dense cloud, mesh, orthomosaic, DEM in the markers' frame, checked against the truth),
plus an evaluation against the simulator's exact poses and a rendering of the point cloud.
A step whose input is missing is reported, not faked; a failing step stops the steps that
need its output and keeps everything already written.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import vbm
from vbm.errors import InputError, VbmError


@dataclass
class DemoStep:
    """One stage of the demo: ``ok``, ``failed`` or ``skipped`` (with why), its time and files."""

    name: str
    status: str
    seconds: float = 0.0
    detail: str = ""
    files: list[Path] = field(default_factory=list)


@dataclass
class DemoResult:
    """The steps run and the headline numbers the demo prints."""

    data_dir: Path
    out_dir: Path
    steps: list[DemoStep] = field(default_factory=list)
    numbers: dict[str, Any] = field(default_factory=dict)
    evaluation: Any = None           # vbm.evaluate.EvaluationResult against the marker ground truth
    exact_evaluation: Any = None     # ... against the simulator's exact poses

    @property
    def ok(self) -> bool:
        return all(s.status == "ok" for s in self.steps)


def sample_data_dir() -> Path:
    """The repository's ``sample_data/`` (made by ``vbm simulate``; see its README)."""
    return Path(vbm.__file__).resolve().parent.parent / "sample_data"


def run_demo(data_dir: str | Path | None, out_dir: str | Path,
             progress: Callable[[str], None] | None = None) -> DemoResult:
    """Run calibrate → track → markers → evaluate on ``data_dir`` into ``out_dir``."""
    data = Path(data_dir) if data_dir else sample_data_dir()
    out = Path(out_dir)
    say = progress or (lambda _m: None)
    video = data / "video.mp4"
    if not video.exists():
        raise InputError("no video.mp4 here: expected a dataset made by `vbm simulate`", path=data)
    out.mkdir(parents=True, exist_ok=True)
    res = DemoResult(data_dir=data, out_dir=out)

    def step(name: str, needs: list[Path], fn: Callable[[], tuple[str, list[Path]]]) -> bool:
        missing = [p for p in needs if not p.exists()]
        if missing:
            res.steps.append(DemoStep(name, "skipped", detail="missing " + ", ".join(str(p) for p in missing)))
            return False
        say(f"{name} ...")
        t0 = time.perf_counter()
        try:
            detail, files = fn()
        except VbmError as err:
            res.steps.append(DemoStep(name, "failed", time.perf_counter() - t0, str(err)))
            return False
        res.steps.append(DemoStep(name, "ok", time.perf_counter() - t0, detail, files))
        return True

    from vbm.config import load_config

    settings = load_config("demo")
    camera_yaml = out / "camera.yaml"

    def do_calibrate() -> tuple[str, list[Path]]:
        from vbm.calibrate import calibrate

        air = data / "calib" / "air"
        c = settings.get("calibrate", {})
        result = calibrate([data / "calib" / "water"], data / "calib" / "board.yaml", model=c.get("model", "flatport"),
                           in_air=[air] if air.exists() else None, water=c.get("water"), glass=c.get("glass"),
                           glass_thickness=c.get("glass_thickness"), output=camera_yaml,
                           report_dir=out / "calibration")
        res.numbers["calibration_rms_px"] = float(result.fit.rms)
        res.numbers["calibration_images"] = len(result.fit.view_names)
        h = getattr(result.camera, "housing", None)
        extra = f", port {1e3 * h.distance:.1f} mm" if h is not None else ""
        return (f"{result.model}, RMS {result.fit.rms:.3f} px on {len(result.fit.view_names)} images{extra}",
                [camera_yaml, out / "calibration"])

    calibrated = step("calibrate", [data / "calib" / "water", data / "calib" / "board.yaml"], do_calibrate)
    if not calibrated:
        # Without our own calibration the chain can still run on the dataset's true camera.
        camera_yaml = data / "camera_true.yaml"

    run_dir = out / "run"

    def do_track() -> tuple[str, list[Path]]:
        from vbm.config import merge
        from vbm.slam import track_video

        track_video(video, camera_yaml, merge(load_config("track"), settings.get("track")), run_dir)
        info = json.loads((run_dir / "run.json").read_text())
        counts = info["counts"]
        res.numbers.update(frames_total=counts["frames"], frames_tracked=counts["posed"],
                           keyframes=counts["keyframes"], map_points=counts.get("map_points_filtered"),
                           fps=info["fps"])
        return (f"{res.numbers['frames_tracked']}/{res.numbers['frames_total']} frames with a pose, "
                f"{res.numbers['keyframes']} keyframes, {res.numbers['fps']:.1f} frames/s",
                [run_dir / "trajectory.csv", run_dir / "map_filtered.ply"])

    tracked = step("track", [camera_yaml], do_track)

    markers_csv = out / "markers.csv"

    def do_markers() -> tuple[str, list[Path]]:
        from vbm.markers import estimate_marker_poses

        table = estimate_marker_poses(video, camera_yaml, data / "markers_layout.yaml", out_path=markers_csv)
        posed = int(table["x"].notna().sum())
        res.numbers["marker_poses"] = posed
        return f"{posed}/{len(table)} frames with a marker pose", [markers_csv]

    marked = step("markers", [camera_yaml, data / "markers_layout.yaml"], do_markers)

    def do_evaluate() -> tuple[str, list[Path]]:
        from vbm.evaluate import evaluate

        surface = data / "scene.ply"
        common = dict(reference_surface=surface if surface.exists() else None,
                      map_path=run_dir / "map.ply" if surface.exists() else None)
        res.evaluation = evaluate(run_dir, markers_csv, out / "report", **common)
        s = res.evaluation.summary()
        res.numbers["ate_rmse_m"] = s["radius"]["rmse"]
        res.numbers["rmse_xyz_m"] = [s[a]["rmse"] for a in "xyz"]
        files = [out / "report" / "report.md"]
        if (data / "ground_truth.csv").exists():
            res.exact_evaluation = evaluate(run_dir, data / "ground_truth.csv", out / "report_exact", **common)
            res.numbers["ate_rmse_exact_m"] = res.exact_evaluation.summary()["radius"]["rmse"]
            files.append(out / "report_exact" / "report.md")
        return (f"ATE RMSE {1e3 * res.numbers['ate_rmse_m']:.2f} mm vs markers"
                + (f", {1e3 * res.numbers['ate_rmse_exact_m']:.2f} mm vs exact truth"
                   if "ate_rmse_exact_m" in res.numbers else ""), files)

    if tracked and marked:
        step("evaluate", [run_dir / "trajectory.csv", markers_csv], do_evaluate)
    else:
        res.steps.append(DemoStep("evaluate", "skipped", detail="needs track and markers"))

    alignment = out / "report" / "alignment.json"

    def do_map() -> tuple[str, list[Path]]:
        from vbm.dense import build_map

        # the fiducials place the map as ground control points (their corners, triangulated from
        # the posed frames); without a layout, the trajectory's alignment to the markers does
        from vbm.errors import DataError

        layout = data / "markers_layout.yaml"
        ref_ortho, ref_dem = data / "orthophoto.tif", data / "orthophoto_height.tif"

        def make_map(gcp: Path | None) -> Any:
            metric = gcp is not None or alignment.exists()
            return build_map(run_dir, out / "map", align=alignment if metric and gcp is None else None, gcp=gcp,
                             camera=camera_yaml, video=video, config=settings.get("map"),
                             reference_ortho=ref_ortho if metric and ref_ortho.exists() else None,
                             reference_dem=ref_dem if metric and ref_dem.exists() else None)
        try:
            m = make_map(layout if layout.exists() else None)
        except DataError:
            if not layout.exists():
                raise
            m = make_map(None)   # too few fiducials in view to place the map: the trajectory's alignment
        n = m.numbers
        res.numbers.update(map_dense_points=n["dense_points"], map_covered_area_m2=n.get("covered_area_m2"),
                           map_gsd_m=n["gsd_m"], map_rugosity=n["rugosity"]["whole_map"],
                           map_seconds=n["timings_s"]["total"], map_cpu_s=n["timings_s"]["cpu_total"])
        detail = (f"{n['dense_points']} dense points, GSD {1e3 * n['gsd_m']:.2f} mm, "
                  f"area {1e4 * n.get('covered_area_m2', 0):.0f} cm², rugosity {n['rugosity']['whole_map']:.3f}"
                  if n["frame"]["metric"] else f"{n['dense_points']} dense points (run frame)")
        if (data / "scene.ply").exists() and n["frame"]["metric"]:
            from vbm.evaluate.map_accuracy import ReferenceSurface, map_accuracy

            surface = ReferenceSurface(data / "scene.ply")
            for name in ("dense.ply", "mesh.ply"):
                acc = map_accuracy(out / "map" / name, surface, None)
                res.numbers[f"map_{name.split('.')[0]}_rmse_m"] = acc.summary()["rmse"]
            detail += (f"; RMSE to the true surface: dense {1e3 * res.numbers['map_dense_rmse_m']:.2f} mm, "
                       f"mesh {1e3 * res.numbers['map_mesh_rmse_m']:.2f} mm")
        checks = n.get("reference_checks") or {}
        reg = checks.get("ortho") or {}
        if reg.get("tiles"):
            res.numbers["map_ortho_offset_rms_px"] = reg["rms_px"]
            detail += f"; ortho within {reg['rms_px']:.2f} px RMS of the true orthophoto"
        if "dem" in checks:
            dem = checks["dem"]
            res.numbers.update(map_dem_rmse_m=dem["height_rmse_m"], map_rugosity_true=dem["rugosity_true"])
            detail += (f"; DEM RMSE {1e3 * dem['height_rmse_m']:.2f} mm, rugosity {dem['rugosity_estimate']:.3f} "
                       f"vs true {dem['rugosity_true']:.3f}")
        return detail, [out / "map" / f for f in ("map.md", "ortho.png", "dem.png", "mesh.png")]

    if tracked:
        step("map", [run_dir / "run.json"], do_map)

    if tracked:
        def do_render() -> tuple[str, list[Path]]:
            from vbm.io.render import render_point_cloud

            import numpy as np
            import pandas as pd

            path = pd.read_csv(run_dir / "trajectory.csv")[["x", "y", "z"]].to_numpy(float)
            if res.evaluation is not None:  # draw in the marker (world) frame, metric, z up
                T, up, unit = res.evaluation.alignment.matrix(), "z", "cm"
            else:                           # the tracker's own frame: first camera, arbitrary scale
                T, up, unit = np.eye(4), "-z", "m"
            png = render_point_cloud(run_dir / "map_filtered.ply", out / "map.png", path, transform=T, up=up,
                                     unit=unit, title="sample dive: filtered map and camera path")
            return "point cloud and camera path rendered", [png]

        step("render", [run_dir / "map_filtered.ply"], do_render)
    return res

