"""``build_map()``: the whole of ``vbm map`` — keyframe depth → TSDF fusion → cloud, mesh → ortho, DEM, rugosity.

Keyframes are processed as the video is decoded (``keyframes.stream_keyframes``) and each
depth map is integrated into the TSDF at once and dropped, so memory is the volume's (bounded
by ``fusion.max_surface_voxels``) plus a few frames, whatever the dive's length. Every file
states its frame (``MapFrame.describe``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vbm.errors import ConfigError, DataError, InputError

PRODUCTS = ("dense", "mesh", "ortho", "dem")


@dataclass
class MapResult:
    """What ``vbm map`` made: numbers (map.json) and files."""

    out_dir: Path
    numbers: dict[str, Any] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def parse_products(products: str | list[str] | tuple[str, ...] | None) -> tuple[str, ...]:
    """``"ortho,dem"`` → ("ortho", "dem"); ConfigError on an unknown name."""
    if products is None:
        return PRODUCTS
    items = [p.strip().lower() for p in (products.split(",") if isinstance(products, str) else products)]
    items = [p for p in items if p]
    bad = [p for p in items if p not in PRODUCTS]
    if bad or not items:
        raise ConfigError(f"unknown product {bad[0]!r}; expected a comma-separated list of {', '.join(PRODUCTS)}"
                          if bad else f"no product named; expected some of {', '.join(PRODUCTS)}", field="products")
    return tuple(p for p in PRODUCTS if p in items)


def parse_length(value: str | float | None, field_name: str) -> float | None:
    """``"2mm"``, ``"0.5cm"``, ``"0.002"`` (m) → metres."""
    if value is None:
        return None
    if isinstance(value, (int, float)):
        v = float(value)
    else:
        s = str(value).strip().lower()
        mul = 1.0
        for suffix, m in (("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)):
            if s.endswith(suffix):
                s, mul = s[: -len(suffix)], m
                break
        try:
            v = float(s) * mul
        except ValueError:
            raise ConfigError(f"expected a length such as 2mm, 0.5cm or 0.002 (m), got {value!r}",
                              field=field_name) from None
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(f"expected a positive length, got {value!r}", field=field_name)
    return v


def _ground_area(points_map: np.ndarray) -> float:
    """Area of the sparse map's footprint: its bounding box on the two main axes."""
    P = points_map[np.all(np.isfinite(points_map), axis=1)]
    if len(P) < 3:
        return 0.0
    c = P - P.mean(axis=0)
    _, _, Vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
    q = c @ Vt[:2].T
    lo, hi = np.percentile(q, [1, 99], axis=0)
    return float(np.prod(hi - lo))


def build_map(run_dir: str | Path, out_dir: str | Path, *, align: str | Path | None = None,
              markers: str | Path | None = None, gsd: str | float | None = None,
              products: str | list[str] | tuple[str, ...] | None = None, camera: str | Path | None = None,
              video: str | Path | None = None, config: dict | None = None,
              progress: Callable[[str, int, int], None] | None = None,
              reference_ortho: str | Path | None = None, reference_dem: str | Path | None = None,
              gcp: str | Path | None = None) -> MapResult:
    """Make the map folder ``out_dir`` from the run folder ``run_dir`` (see the module docstring).

    ``reference_ortho`` / ``reference_dem``: a true orthophoto / height raster (GeoTIFF-style with a
    world file, in the markers' frame, as ``vbm simulate`` writes or a survey provides); the
    orthomosaic is registered against it (per-tile offsets in px) and the DEM's height error
    measured, into map.json / map.md. Both need a metric (markers') frame.
    ``gcp``: a markers_layout.yaml whose fiducials place the map as ground control points
    (``vbm.dense.gcp``), instead of ``align`` / ``markers`` (the trajectory's alignment).

    ``progress(stage, done, total)`` is called as work proceeds (stages: depth, fusion, rasters).
    Raises InputError / ConfigError / DataError for a user's mistake.
    """
    from vbm.config import load_config
    from vbm.dense.depth import plane_sweep, virtual_camera
    from vbm.dense.frame import resolve_frame
    from vbm.dense.fusion import Fusion, camera_in_map, sweep_truncation, voxel_size
    from vbm.dense.keyframes import plan_keyframes, stream_keyframes
    from vbm.dense.run_input import load_run

    t_start = time.perf_counter()
    c_start = time.process_time()
    cfg = load_config("map", config)
    dcfg, fcfg, gcfg, rcfg, ucfg = (cfg.get(k, {}) for k in ("depth", "fusion", "gsd", "raster", "rugosity"))
    prods = parse_products(products)
    gsd_m = parse_length(gsd, "gsd")
    note = progress or (lambda stage, done, total: None)
    out = Path(out_dir)
    run = load_run(run_dir, camera, video)
    gcp_report = None
    if gcp is not None:
        if align is not None or markers is not None:
            raise ConfigError("give one of --gcp, --align and --markers", field="gcp")
        from vbm.dense.gcp import frame_from_gcps
        note("ground control points", 0, 1)
        frame, gcp_report = frame_from_gcps(run, gcp, cfg.get("gcp"))
    else:
        frame = resolve_frame(run_dir, run.metric, align, markers, cfg.get("alignment"))
    if gsd_m is not None and not frame.metric:
        raise ConfigError("--gsd in metres needs a metric frame: give --align or --markers (the run's monocular "
                          "scale is arbitrary)", field="gsd")
    refs = {"ortho": reference_ortho, "dem": reference_dem}
    for kind, ref in refs.items():
        if ref is None:
            continue
        if not frame.metric:
            raise ConfigError(f"--reference-{kind} needs the markers' metric frame: give --align or --markers",
                              field=f"reference-{kind}")
        if kind not in prods:
            raise ConfigError(f"--reference-{kind} needs the {kind} product (--products)", field=f"reference-{kind}")
        if not Path(ref).is_file():
            raise InputError(f"reference {'orthophoto' if kind == 'ortho' else 'height raster'} not found",
                             path=ref, field=f"reference-{kind}")
    res = MapResult(out)
    timings = res.timings

    wd = (run.info.get("camera") or {}).get("working_distance_m")
    # A flat port's exact rays have a metric size (the glass is millimetres from the lens), so
    # they are used when the map frame is metric; in a monocular run's arbitrary units only the
    # central model can be (map.json says which).
    vcam = virtual_camera(run.camera, float(dcfg.get("scale", 1.0)), wd, exact_rays=frame.metric)
    plans = plan_keyframes(run, vcam, dcfg)
    s = frame.scale
    footprints = np.array([p.median_depth * s / vcam.f for p in plans])
    auto_gsd = float(np.median(footprints)) * float(gcfg.get("auto_factor", 1.0))
    if frame.metric:
        auto_gsd = float(np.clip(auto_gsd, float(gcfg.get("min_m", 2e-4)), float(gcfg.get("max_m", 0.05))))
    g = gsd_m if gsd_m is not None else auto_gsd
    area_est = _ground_area(frame.apply(run.points)) if len(run.points) else 0.0
    voxel = voxel_size(g, area_est, fcfg)
    # voxel blocks (8³) expected: the seabed area in blocks, a few blocks thick (the truncation band)
    blocks = int(3 * area_est / (8 * voxel) ** 2) + 1000
    fusion = Fusion(voxel, float(fcfg.get("truncation_voxels", 4.0)), vcam.K, vcam.width, vcam.height, blocks)
    max_depth_factor = float(fcfg.get("max_depth_factor", 3.0))
    trunc_planes = float(fcfg.get("truncation_planes", 1.0))   # configs/map.yaml's default
    timings["setup"] = time.perf_counter() - t_start

    # --- depth per keyframe, integrated as it comes
    t0 = time.perf_counter()
    n_depth = 0
    kept_fraction: list[float] = []
    note("depth", 0, len(plans))
    pose = {int(f): T for f, T in zip(run.frames, run.T_wc)}
    for plan, colour, grey, neigh in stream_keyframes(run, plans, vcam):
        T_wr = pose[plan.frame]
        T_nr = [np.linalg.inv(pose[f]) @ T_wr for f in plan.neighbours]
        for T in T_nr:
            T[:3, 3] *= s          # metric relative poses when the frame is metric (s = 1 otherwise)
        dm = plane_sweep(grey, neigh, T_nr, vcam, (s * plan.depth_range[0], s * plan.depth_range[1]), dcfg)
        T_mc, _ = camera_in_map(T_wr, frame.S)   # rigid pose of the (now map-scaled) camera
        trunc = sweep_truncation(dm.depth_step(s * plan.median_depth), trunc_planes)
        fusion.integrate(colour, dm.depth, T_mc, 1.0, max_depth_factor * s * plan.median_depth, trunc)
        n_depth += len(dm.pixels)
        kept_fraction.append(len(dm.pixels) / float(vcam.width * vcam.height))
        note("depth", fusion.integrated, len(plans))
    timings["depth_and_fusion"] = time.perf_counter() - t0
    if fusion.integrated == 0:
        raise DataError("no keyframe could be given depth (its neighbour frames could not be decoded?)",
                        path=run.video_text)

    from vbm.dense import outputs as O
    from vbm.io.ply import write_point_cloud

    out.mkdir(parents=True, exist_ok=True)
    frame_text = frame.describe()
    t0 = time.perf_counter()
    note("surface", 0, 1)
    mesh = fusion.mesh(float(fcfg.get("min_weight", 2.0)), int(fcfg.get("min_component_triangles", 200)))
    if len(mesh.triangles) == 0:
        raise DataError("the fused volume is empty: no depth survived the consistency checks", path=run.run_dir)
    dense_xyz = np.asarray(mesh.vertices)
    if "dense" in prods:
        # the cloud is the TSDF's zero crossings (the mesh's vertices), with their colours and normals
        cols = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
        nrm = np.asarray(mesh.vertex_normals, np.float32)
        res.files["dense.ply"] = write_point_cloud(out / "dense.ply", dense_xyz, cols,
                                                   {"nx": nrm[:, 0], "ny": nrm[:, 1], "nz": nrm[:, 2]},
                                                   comment=f"vbm dense cloud; frame: {frame.name}; {frame_text}")
    if "mesh" in prods:
        res.files["mesh.ply"] = O.write_mesh(out / "mesh.ply", mesh)
    timings["surface"] = time.perf_counter() - t0
    del fusion

    # --- ground frame, rasters
    from vbm.dense.dem import dem_statistics, drape, raster_grid
    from vbm.dense.ground import fit_ground, markers_ground
    from vbm.dense.rugosity import rugosity

    t0 = time.perf_counter()
    note("rasters", 0, 1)
    centres_map = frame.apply(run.T_wc[:, :3, 3])
    ground = markers_ground() if frame.name == "markers" else fit_ground(dense_xyz, centres_map)
    V = np.asarray(mesh.vertices)
    Gv = ground.to_ground(V)
    grid, coarsened = raster_grid(Gv[:, :2], g, int(rcfg.get("max_pixels", 40_000_000)))
    colours = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    height, rgb = drape(V, np.asarray(mesh.triangles), colours, ground, grid)
    measured = height   # rugosity and the DEM statistics: measured heights only
    fill_report = None
    max_hole = float(rcfg.get("max_hole_fraction", 0.25))

    def keyframe_views():   # the keyframes decoded again (colour only), in the virtual pinhole
        for plan, colour_img, _, _ in stream_keyframes(run, plans, vcam, depth=False):
            yield colour_img, vcam.K, camera_in_map(pose[plan.frame], frame.S)[0], vcam.valid

    if max_hole > 0 and ("ortho" in prods or "dem" in prods):
        from vbm.dense.fill import fill_holes

        note("filling holes", 0, 1)
        t_fill = time.perf_counter()
        filled = fill_holes(height, rgb, grid, ground, keyframe_views, max_hole,
                            float(rcfg.get("max_hole_rim_slope", 0.25)))
        height, rgb, fill_report = filled.height, filled.rgb, filled.summary()
        timings["fill_holes"] = time.perf_counter() - t_fill   # part of "rasters"
    mapped = np.isfinite(height)
    coverage = None
    ccfg = cfg.get("coverage", {})
    if ccfg.get("enabled", True) and ("ortho" in prods or "dem" in prods):
        from vbm.dense.coverage import footprint_coverage

        note("coverage", 0, 1)
        t_cov = time.perf_counter()
        coverage = footprint_coverage(measured, height, grid, ground, keyframe_views(),
                                      int(ccfg.get("max_cells", 250_000)), float(ccfg.get("blur_fraction", 0.02)),
                                      float(ccfg.get("lit_fraction", 0.25)), int(ccfg.get("min_views", 2))).to_dict()
        timings["coverage"] = time.perf_counter() - t_cov   # part of "rasters"
    if "ortho" in prods and rgb is not None:
        res.files["ortho.png"] = O.ortho_png(out / "ortho.png", rgb, mapped, grid, frame.metric,
                                             float(rcfg.get("scale_bar_fraction", 0.2)))
    if "dem" in prods:
        res.files["dem.png"] = O.dem_png(out / "dem.png", height, grid, frame.metric)
    res.files.update(O.write_geotiffs(out, rgb if "ortho" in prods else None, mapped,
                                      height if "dem" in prods else None, grid, frame_text))
    resolution = float(ucfg.get("resolution_gsd", 4.0)) * grid.gsd
    cell = float(ucfg.get("cell_m", 1.0)) / (1.0 if frame.metric else s)
    whole, per_cell, spacing = rugosity(measured, grid.gsd, resolution, cell, float(ucfg.get("min_cell_coverage", 0.5)))
    if per_cell is not None:
        res.files["rugosity.png"] = O.rugosity_png(out / "rugosity.png", per_cell, cell, whole, frame.metric)
    res.files["mesh.png"] = O.render_mesh(out / "mesh.png", mesh, ground)
    timings["rasters"] = time.perf_counter() - t0

    stats = dem_statistics(measured, grid.gsd)
    finite_cells = per_cell[np.isfinite(per_cell)] if per_cell is not None else np.zeros(0)
    res.numbers = {
        "frame": frame.to_dict(), "ground": ground.to_dict(), "units": "m" if frame.metric else "run units",
        "gsd_m": grid.gsd, "gsd_auto_m": auto_gsd, "gsd_coarsened_to_fit": coarsened, "voxel_m": voxel,
        "raster": grid.to_dict(), **stats, "holes_filled": fill_report, "coverage": coverage,
        "rugosity": {"whole_map": whole, "resolution_m": spacing, "cell_m": cell,
                     "cells": int(len(finite_cells)),
                     "cell_min": float(finite_cells.min()) if len(finite_cells) else None,
                     "cell_max": float(finite_cells.max()) if len(finite_cells) else None,
                     "per_cell": None if per_cell is None else
                     [[None if not np.isfinite(v) else float(v) for v in row] for row in per_cell]},
        "keyframes": {"in_run": int(len(run.kf_frames)), "with_depth": int(fusion_count := len(kept_fraction)),
                      "depth_pixels": int(n_depth),
                      "mean_fraction_with_depth": float(np.mean(kept_fraction)) if kept_fraction else 0.0},
        "depth_image": {"width": vcam.width, "height": vcam.height, "f_px": vcam.f,
                        "rays": ("central camera model" if run.camera.is_central else
                                 "exact flat-port refraction" if vcam.rays_o is not None else
                                 "the flat port's central approximation (exact rays need a metric frame)")},
        "dense_points": int(len(dense_xyz)), "sparse_points": int(len(run.points)),
        "mesh_vertices": int(len(mesh.vertices)), "mesh_triangles": int(len(mesh.triangles)),
        "run": str(run.run_dir), "video": run.video_text, "camera": str(run.camera_path),
        "products": list(prods),
    }
    del fusion_count
    checks: dict[str, Any] = {}
    if reference_ortho is not None and "ortho.tif" in res.files:
        from vbm.evaluate.ortho import register_orthophoto
        checks["ortho"] = {"reference": str(reference_ortho),
                           **register_orthophoto(res.files["ortho.tif"], reference_ortho).summary()}
    if reference_dem is not None and "dem.tif" in res.files:
        from vbm.evaluate.dem import compare_dem
        checks["dem"] = {"reference": str(reference_dem), **compare_dem(res.files["dem.tif"], reference_dem, spacing)}
    if checks:
        res.numbers["reference_checks"] = checks
    if gcp_report is not None:
        res.numbers["ground_control"] = gcp_report
    timings["total"] = time.perf_counter() - t_start
    timings["cpu_total"] = time.process_time() - c_start
    res.numbers["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    res.files["map.json"] = O.write_json(out / "map.json", res.numbers)
    from vbm.dense.report import map_markdown
    from vbm.io.atomic import atomic_write_text

    res.files["map.md"] = atomic_write_text(out / "map.md", map_markdown(res.numbers, sorted(res.files)))
    note("rasters", 1, 1)
    return res
