"""map.md: the map's numbers for people (mm / cm where small, the frame named first)."""
from __future__ import annotations

from typing import Any


def _len(v: float | None, metric: bool) -> str:
    if v is None:
        return "—"
    if not metric:
        return f"{v:.4g} run units"
    return f"{1000 * v:.2f} mm" if abs(v) < 1 else f"{v:.3f} m"


def _holes(h: dict[str, Any] | None) -> str:
    if not h:
        return "off"
    left = [f"{h[k]} {what}" for k, what in (("holes_too_large", "too large"), ("holes_not_smooth", "beside a step"))
            if h.get(k)]
    return (f"{h['filled_pixels']} px ({100 * h['filled_fraction']:.1f} % of the map) in "
            f"{h['holes'] - h.get('holes_too_large', 0) - h.get('holes_not_smooth', 0)} of {h['holes']} enclosed holes"
            + (f"; left: {', '.join(left)}" if left else ""))


def _coverage(c: dict[str, Any] | None) -> str:
    if not c:
        return "off"
    return f"{100 * c['measured_fraction']:.1f} % / {100 * c['mapped_fraction']:.1f} % of {c['footprint_cells']} sampled cells"


def map_markdown(n: dict[str, Any], files: list[str]) -> str:
    """The report text of a map.json dictionary ``n``."""
    metric = n["frame"]["metric"]
    area_unit = "m²" if metric else "run units²"
    r = n["rugosity"]
    lines = [
        "# vbm map", "",
        f"Frame: {n['frame']['description']}.", f"Ground plane: {n['ground']['kind']}.", "",
        "| measure | value |", "|---|---|",
        f"| covered area | {n.get('covered_area_m2', 0):.4g} {area_unit} |",
        f"| GSD (ortho / DEM pixel) | {_len(n['gsd_m'], metric)} |",
        f"| TSDF voxel | {_len(n['voxel_m'], metric)} |",
        f"| height range (1–99 %) | {_len(n.get('height_range_m'), metric)} "
        f"({_len(n.get('height_p1_m'), metric)} … {_len(n.get('height_p99_m'), metric)}) |",
        f"| rugosity, whole map (3D / planar area at {_len(r['resolution_m'], metric)}) | {r['whole_map']:.4f} |",
        f"| rugosity per {r['cell_m']:g} {'m' if metric else 'run-unit'} cell (min … max, {r['cells']} cells) | "
        + (f"{r['cell_min']:.3f} … {r['cell_max']:.3f} |" if r["cells"] else "— |"),
        f"| dense points / sparse points | {n['dense_points']} / {n['sparse_points']} |",
        f"| mesh | {n['mesh_vertices']} vertices, {n['mesh_triangles']} triangles |",
        f"| keyframes with depth | {n['keyframes']['with_depth']} of {n['keyframes']['in_run']} |",
        f"| holes closed (heights from the rim, colours from the keyframes) | {_holes(n.get('holes_filled'))} |",
        f"| coverage of the seabed the keyframes saw well lit (measured / after filling) | {_coverage(n.get('coverage'))} |",
        f"| time (wall / CPU) | {n['timings_s']['total']:.1f} s / {n['timings_s']['cpu_total']:.1f} s |",
    ]
    g = n.get("ground_control")
    if g is not None:
        lines += ["", f"Ground control: {g['corners_used']} of {g['corners']} fiducial corners of "
                      f"{', '.join(g['fiducials'])} (in {g['frames_searched']} frames), residual RMS "
                      f"{1000 * g['residual_rms_m']:.2f} mm, max {1000 * g['residual_max_m']:.2f} mm."]
    checks = n.get("reference_checks") or {}
    if checks:
        lines += ["", "Against the reference rasters:", "", "| check | value |", "|---|---|"]
    o = checks.get("ortho")
    if o is not None:
        lines.append(f"| orthomosaic offset to the reference orthophoto (RMS / median / 90 %, {o.get('tiles', 0)} tiles) | "
                     + (f"{o['rms_px']:.2f} / {o['median_px']:.2f} / {o['p90_px']:.2f} px "
                        f"({1000 * o['rms_m']:.2f} mm RMS) |" if o.get("tiles") else "no tile with texture on both |"))
    d = checks.get("dem")
    if d is not None:
        lines.append(f"| DEM height error (RMSE / mean, {d['pixels']} px) | {1000 * d['height_rmse_m']:.2f} / "
                     f"{1000 * d['height_mean_m']:.2f} mm |")
        lines.append(f"| rugosity: map / reference | {d['rugosity_estimate']:.4f} / {d['rugosity_true']:.4f} "
                     f"({d['rugosity_error_pct']:+.1f} %) |")
    lines += ["", "Files: " + ", ".join(f"`{f}`" for f in files + ["map.md"]), ""]
    return "\n".join(lines)
