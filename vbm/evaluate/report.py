"""The evaluation report folder: summary.csv, errors.csv, rpe.csv, alignment.json, report.md.

Machine-readable files are in metres and degrees-for-rotation as DESIGN.md fixes; report.md
and the printed table show millimetres and degrees with the units named. Every file is written
atomically, so a failed run never leaves a half-written report.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from vbm.io.numeric_csv import save_numeric_csv
from vbm.evaluate.metrics import STAT_NAMES
from vbm.io.atomic import atomic_write, atomic_write_text

if TYPE_CHECKING:
    from vbm.evaluate.result import EvaluationResult

SUMMARY_ROWS = ("x", "y", "z", "radius", "rotation_deg")


def summary_frame(result: "EvaluationResult") -> pd.DataFrame:
    """summary.csv's table: rows x, y, z, radius (m) and rotation_deg (deg); columns max..n."""
    rows = result.ape.summary()
    df = pd.DataFrame([[rows[r][c] for c in STAT_NAMES] for r in SUMMARY_ROWS],
                      index=pd.Index(SUMMARY_ROWS, name="error"), columns=list(STAT_NAMES))
    df["n"] = df["n"].astype(np.int64)
    return df


def rpe_frame(result: "EvaluationResult") -> pd.DataFrame:
    """rpe.csv's table: one row per (pair set, quantity) with units, and the statistics."""
    units = {"trans_m": "m", "trans_pct": "%", "rot_deg": "deg", "rot_deg_per_m": "deg/m", "scale_pct": "%"}
    recs = []
    for r in result.rpe:
        for q, stats in r.summary().items():
            recs.append({"kind": r.kind, "delta": r.delta, "delta_unit": "frames" if r.kind == "frames" else "m",
                         "quantity": q, "unit": units[q], **stats})
    return pd.DataFrame(recs, columns=["kind", "delta", "delta_unit", "quantity", "unit", *STAT_NAMES])


def map_frame(result: "EvaluationResult") -> pd.DataFrame:
    """map_accuracy.csv's table: one row per map file (distances in m, ``within`` a fraction)."""
    recs = [{"map": m.name, "reference": m.reference_kind, "threshold_m": m.within_threshold_m, **m.summary()}
            for m in result.maps]
    return pd.DataFrame(recs)


def write_errors_csv(path: Path, result: "EvaluationResult") -> Path:
    """errors.csv: one row per matched pose (times, both positions, signed error, angle, RPE to the previous)."""
    n = result.ape.radius.shape[0]
    used = np.zeros(n)
    used[result.alignment.used] = 1
    cols: list[tuple[str, np.ndarray, int]] = []
    if result.est_frames is not None:
        cols.append(("frame", result.est_frames.astype(float), 0))
    cols += [("timestamp", result.est_times, 9), ("gt_timestamp", result.gt_times, 9)]
    cols += [(f"gt_{c}", result.gt_positions[:, k], 9) for k, c in enumerate("xyz")]
    cols += [(f"est_{c}", result.est_positions[:, k], 9) for k, c in enumerate("xyz")]
    cols += [(f"e{c}", result.ape.signed[:, k], 9) for k, c in enumerate("xyz")]
    cols += [("radius", result.ape.radius, 9), ("rotation_deg", result.ape.rotation_deg, 9),
             ("rpe_trans_m", result.step_trans_m, 9), ("rpe_rot_deg", result.step_rot_deg, 9),
             ("used_in_alignment", used, 0)]
    # 9 decimals: nanometres, nano-degrees and nanoseconds, below any camera's precision
    return save_numeric_csv(path, [c[0] for c in cols], [c[1] for c in cols], [c[2] for c in cols])


def _fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if v is None or not np.isfinite(v):
        return "–"
    return f"{v * scale:.{digits}f}"


def summary_markdown(result: "EvaluationResult") -> str:
    """The Table-1-style summary: position errors in mm, rotation in degrees, units named."""
    rows = result.ape.summary()
    head = "| error | max | min | mean | RMSE | σ | median | n |\n|---|---|---|---|---|---|---|---|\n"
    lines = []
    for r, label, s in (("x", "x (mm)", 1000.0), ("y", "y (mm)", 1000.0), ("z", "z (mm)", 1000.0),
                        ("radius", "radius (mm)", 1000.0), ("rotation_deg", "rotation (deg)", 1.0)):
        st = rows[r]
        d = 2 if s != 1.0 else 3
        lines.append(f"| {label} | " + " | ".join(_fmt(st[c], s if c != "n" else 1.0, d) for c in STAT_NAMES) + " |")
    return head + "\n".join(lines) + "\n"


def summary_text(result: "EvaluationResult") -> str:
    """The same summary as plain fixed-width text for a terminal."""
    rows = result.ape.summary()
    out = [f"{'':16s}" + "".join(f"{c:>10s}" for c in ("max", "min", "mean", "rmse", "std", "median", "n"))]
    for r, label, s in (("x", "x (mm)", 1000.0), ("y", "y (mm)", 1000.0), ("z", "z (mm)", 1000.0),
                        ("radius", "radius (mm)", 1000.0), ("rotation_deg", "rotation (deg)", 1.0)):
        st = rows[r]
        d = 2 if s != 1.0 else 3
        out.append(f"{label:16s}" + "".join(f"{_fmt(st[c], s, d):>10s}" for c in STAT_NAMES[:-1])
                   + f"{st['n']:>10d}")
    return "\n".join(out)


def _rpe_markdown(result: "EvaluationResult") -> str:
    if not result.rpe:
        return "_No relative error: too few matched poses._\n"
    lines = ["| pairs | n | trans. RMSE (mm) | trans. mean (%) | rot. RMSE (deg) | rot. mean (deg/m) | scale drift mean (%) |",
             "|---|---|---|---|---|---|---|"]
    for r in result.rpe:
        s = r.summary()
        path = r.kind == "path"  # % and deg/m of single frame steps are noise over ~zero length
        lines.append(f"| {r.label} | {s['trans_m']['n']} | {_fmt(s['trans_m']['rmse'], 1000.0)} | "
                     f"{_fmt(s['trans_pct']['mean']) if path else '–'} | {_fmt(s['rot_deg']['rmse'], 1.0, 3)} | "
                     f"{_fmt(s['rot_deg_per_m']['mean'], 1.0, 3) if path else '–'} | "
                     f"{_fmt(s['scale_pct']['mean']) if 'scale_pct' in s else '–'} |")
    return "\n".join(lines) + ("\n\nPath lengths (windows, %, deg/m, scale drift) are summed along the ground truth; "
                               "a jittery ground truth (marker poses of a slow camera) lengthens them, which "
                               "shows up as a negative scale drift.\n")


def _map_markdown(result: "EvaluationResult") -> str:
    lines = ["| map | points | mean (mm) | RMSE (mm) | median (mm) | 95th pct (mm) | within 1 cm |",
             "|---|---|---|---|---|---|---|"]
    for m in result.maps:
        s = m.summary()
        pk = f"p{m.percentile:g}"
        lines.append(f"| {m.name} | {s['n']} | {_fmt(s['mean'], 1000.0)} | {_fmt(s['rmse'], 1000.0)} | "
                     f"{_fmt(s['median'], 1000.0)} | {_fmt(s[pk], 1000.0)} | {100 * s['within']:.1f} % |")
    kind = result.maps[0].reference_kind if result.maps else ""
    note = (" (distance to the nearest reference point: over-estimates by up to half the cloud spacing)"
            if kind == "point cloud" else "")
    return "\n".join(lines) + f"\n\nReference: `{result.reference_surface}` ({kind}){note}.\n"


def write_report(result: "EvaluationResult", plots: dict[str, Path]) -> dict[str, Path]:
    """Write every report file into ``result.out_dir``; returns {name: path}."""
    out = Path(result.out_dir)
    files: dict[str, Path] = {}
    summary = summary_frame(result)
    with atomic_write(out / "summary.csv", "w", newline="") as f:
        summary.to_csv(f, lineterminator="\n")  # full precision (repr) for the few summary numbers
    files["summary.csv"] = out / "summary.csv"
    files["errors.csv"] = write_errors_csv(out / "errors.csv", result)
    with atomic_write(out / "rpe.csv", "w", newline="") as f:
        rpe_frame(result).to_csv(f, index=False, lineterminator="\n")
    files["rpe.csv"] = out / "rpe.csv"
    if result.maps:
        with atomic_write(out / "map_accuracy.csv", "w", newline="") as f:
            map_frame(result).to_csv(f, index=False, lineterminator="\n")
        files["map_accuracy.csv"] = out / "map_accuracy.csv"
    else:  # a reused report folder must not keep an earlier run's map table beside this run's numbers
        (out / "map_accuracy.csv").unlink(missing_ok=True)
    atomic_write_text(out / "alignment.json", json.dumps(result.alignment_json(), indent=2) + "\n")
    files["alignment.json"] = out / "alignment.json"
    atomic_write_text(out / "report.md", report_markdown(result, plots))
    files["report.md"] = out / "report.md"
    return files


def report_markdown(result: "EvaluationResult", plots: dict[str, Path]) -> str:
    """report.md: inputs, association, alignment, APE table, RPE table, map table and the plots."""
    al = result.alignment
    a = result.association
    md = [f"# vbm evaluate report\n",
          f"- estimate: `{result.estimate_path}`",
          f"- ground truth: `{result.ground_truth_path}`",
          f"- association: {a.describe()}",
          f"- alignment: **{al.method}** fitted on {al.selection}; scale {al.scale:.6f}"
          + (f" (estimate scale error {result.scale_error_pct:+.3f} %)" if al.method in ("sim3", "scale", "sim3_view") else ""),
          "", "## Absolute error (after alignment)\n", summary_markdown(result),
          "Signed errors are estimate − ground truth along the ground truth's axes; radius is their norm.\n",
          "## Relative error (drift)\n", _rpe_markdown(result)]
    if result.maps:
        md += ["## Map accuracy\n", _map_markdown(result)]
    if plots:
        md.append("## Plots\n")
        for name, p in plots.items():
            md.append(f"![{name}]({Path(p).name})\n")
    return "\n".join(md)
