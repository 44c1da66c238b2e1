"""``vbm map``: dense cloud, mesh, orthomosaic, DEM and rugosity of a tracked run."""
from __future__ import annotations

import click

from cli.common import frame_bar, info

EPILOG = """\b
Examples:
  vbm map run/ -o map/ --align report/alignment.json
  vbm map run/ -o map/ --markers markers.csv --gsd 2mm
  vbm map run/ -o map/ --products ortho,dem
  vbm map run/ -o map/ --markers markers.csv --reference-ortho orthophoto.tif --reference-dem orthophoto_height.tif

\b
map/ holds dense.ply (colours, normals), mesh.ply, ortho.png/.tif (+ world files), dem.png/.tif,
rugosity.png, mesh.png (a rendering), map.json and map.md. With --align or --markers every
product is in the markers' metric frame (metres); otherwise in the run's own frame, and
map.json says which. Settings: configs/map.yaml.
"""


@click.command("map", epilog=EPILOG, short_help="Dense cloud, mesh, orthomosaic, DEM and rugosity of a run.")
@click.argument("run_dir", metavar="RUN", type=click.Path(path_type=str))
@click.option("-o", "--output", "output", required=True, type=click.Path(file_okay=False, path_type=str),
              help="Map folder to write (created; files are written whole or not at all).")
@click.option("--align", "align", type=click.Path(path_type=str), default=None,
              help="alignment.json of `vbm evaluate`: put the map in the markers' metric frame.")
@click.option("--markers", "markers", type=click.Path(path_type=str), default=None,
              help="markers.csv of `vbm markers`: fit the Sim(3) to it here and map in its metric frame.")
@click.option("--gcp", "gcp", type=click.Path(path_type=str), default=None, metavar="LAYOUT",
              help="markers_layout.yaml: place the map by its fiducials' corners as ground control points "
                   "(triangulated from the posed frames; map.json gives the residuals).")
@click.option("--gsd", "gsd", default=None, metavar="LENGTH",
              help="Ortho/DEM pixel size, e.g. 2mm, 0.5cm, 0.002 (m); needs a metric frame.  "
                   "[default: the keyframes' median pixel footprint]")
@click.option("--products", "products", default="dense,mesh,ortho,dem", show_default=True,
              help="Comma-separated products to write: dense, mesh, ortho, dem.")
@click.option("--camera", "camera", type=click.Path(path_type=str), default=None,
              help="Camera file, when the one run.json names has moved.  [default: run.json's]")
@click.option("--video", "video", type=click.Path(path_type=str), default=None,
              help="Dive video, when the one run.json names has moved.  [default: run.json's]")
@click.option("--reference-ortho", "reference_ortho", type=click.Path(path_type=str), default=None,
              help="A true orthophoto (GeoTIFF-style + world file, markers' frame; e.g. vbm simulate's "
                   "orthophoto.tif): register the orthomosaic against it (offsets in px). Needs --align/--markers.")
@click.option("--reference-dem", "reference_dem", type=click.Path(path_type=str), default=None,
              help="A true height raster (e.g. vbm simulate's orthophoto_height.tif): the DEM's height error "
                   "and rugosity against it. Needs --align/--markers.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=str), default=None,
              help="YAML deep-merged over configs/map.yaml.")
def command(run_dir: str, output: str, align: str | None, markers: str | None, gcp: str | None, gsd: str | None,
            products: str,
            camera: str | None, video: str | None, reference_ortho: str | None, reference_dem: str | None,
            config_path: str | None) -> None:
    """Make the dense map of RUN (a `vbm track` folder): depth for each keyframe from its posed
    neighbours (plane sweep, ZNCC, multi-view consistency; a flat port's exact rays), fused in a
    TSDF into a cloud and a mesh, then draped on the seabed plane as an orthomosaic and an
    elevation model, with the surface rugosity per cell. The keyframes are decoded again from
    the video that run.json names.
    """
    from vbm.config import load_user_config
    from vbm.dense import build_map
    from vbm.io.paths import check_output_folder

    check_output_folder(output, {"--align": align, "--markers": markers, "--camera": camera, "--video": video,
                                 "--gcp": gcp, "--reference-ortho": reference_ortho, "--reference-dem": reference_dem,
                                 "--config": config_path})

    # checked now (unknown keys, types, negative or zero sizes): not after minutes of depth maps
    overrides = load_user_config("map", config_path) or None
    info(f"vbm map: {run_dir}")
    with frame_bar("vbm map", unit="keyframe") as bar:
        def progress(stage: str, done: int, total: int) -> None:
            if bar is None:
                return
            if stage == "depth":
                bar.total = total
                bar.n = done
                bar.set_postfix_str("depth + fusion")
                bar.refresh()
            else:
                bar.set_postfix_str(stage)

        res = build_map(run_dir, output, align=align, markers=markers, gsd=gsd, products=products, camera=camera,
                        video=video, config=overrides, progress=progress, reference_ortho=reference_ortho,
                        reference_dem=reference_dem, gcp=gcp)
    n = res.numbers
    unit = "m" if n["frame"]["metric"] else "run units"
    mm = 1000.0 if n["frame"]["metric"] else 1.0
    lu = "mm" if n["frame"]["metric"] else "run units"
    r = n["rugosity"]
    info(f"frame: {n['frame']['description']}")
    if "ground_control" in n:
        g = n["ground_control"]
        info(f"ground control: {g['corners_used']} of {g['corners']} corners, residual RMS "
             f"{1000 * g['residual_rms_m']:.2f} mm (max {1000 * g['residual_max_m']:.2f} mm)")
    info(f"covered area {n.get('covered_area_m2', 0):.4g} {unit}², GSD {mm * n['gsd_m']:.3g} {lu}, "
         f"height range {mm * n.get('height_range_m', 0):.3g} {lu} (1-99 %), rugosity {r['whole_map']:.4f}"
         + (f" (per cell {r['cell_min']:.3f}-{r['cell_max']:.3f}, {r['cells']} cells)" if r["cells"] else ""))
    info(f"{n['dense_points']} dense points ({n['dense_points'] / max(n['sparse_points'], 1):.0f}x the sparse map), "
         f"mesh {n['mesh_triangles']} triangles, {n['keyframes']['with_depth']} keyframes; "
         f"{n['timings_s']['total']:.1f} s wall, {n['timings_s']['cpu_total']:.1f} s CPU")
    checks = n.get("reference_checks") or {}
    if "ortho" in checks:
        o = checks["ortho"]
        info(f"orthomosaic vs reference: {o['rms_px']:.2f} px RMS ({1000 * o['rms_m']:.2f} mm), median "
             f"{o['median_px']:.2f} px, {o['tiles']} tiles" if o.get("tiles") else
             "orthomosaic vs reference: no tile with texture on both")
    if "dem" in checks:
        d = checks["dem"]
        info(f"DEM vs reference: height RMSE {1000 * d['height_rmse_m']:.2f} mm (mean {1000 * d['height_mean_m']:.2f} mm), "
             f"rugosity {d['rugosity_estimate']:.4f} vs {d['rugosity_true']:.4f}")
    info(f"wrote {output}/ ({', '.join(sorted(res.files))})")
