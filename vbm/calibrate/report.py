"""Calibration report: per-image RMS table, residual vectors plot, corner-coverage heat map,
parameters with uncertainties, and the quality warnings (too few images, poor coverage, RMS)."""
from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from vbm.calibrate.detection import View
from vbm.calibrate.fit_central import Fit
from vbm.io.atomic import atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:  # pragma: no cover
    from vbm.calibrate.result import CalibrationResult


def coverage(views: list[View], image_size: tuple[int, int], grid: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Corner counts on a (rows, cols) grid of image cells and the fraction of cells with any."""
    w, h = image_size
    pts = np.concatenate([v.corners for v in views]) if views else np.zeros((0, 2))
    H, _, _ = np.histogram2d(pts[:, 1], pts[:, 0], bins=[grid[1], grid[0]], range=[[0, h], [0, w]])
    return H, float(np.mean(H > 0))


def quality_warnings(fit: Fit, views: list[View], image_size: tuple[int, int], cfg: dict[str, Any]) -> list[str]:
    """Warnings a user should act on: too few images, poor coverage of the image, RMS above the goal."""
    out = []
    n_min = int(cfg.get("min_images", 10))
    if len(views) < n_min:
        out.append(f"too few images: {len(views)} views with the board (at least {n_min} recommended)")
    H, frac = coverage(views, image_size, tuple(cfg.get("coverage_grid", (8, 6))))
    if frac < float(cfg.get("min_coverage", 0.6)):
        out.append(f"poor coverage: corners in {100 * frac:.0f}% of the image cells (want ≥ "
                   f"{100 * float(cfg.get('min_coverage', 0.6)):.0f}%); show the board near the edges and corners")
    else:
        empty = int(sum(H[i, j] == 0 for i in (0, -1) for j in (0, -1)))
        if empty:
            out.append(f"poor coverage: {empty} of the 4 image corners have no board corner, so the distortion "
                       "there is extrapolated; show the board in the image corners too")
    lim = float(cfg.get("max_rms_px", 0.5))
    if fit.rms > lim:
        out.append(f"RMS reprojection error {fit.rms:.3f} px is above {lim:g} px (mapping needs 0.2-0.5 px); "
                   "check the board size, blurred images, or try another --model")
    return out


def parameter_table(fit: Fit) -> pd.DataFrame:
    """name, value, std, unit of the fitted camera parameters (metres, radians, px)."""
    rows = []
    cam = fit.camera
    for k, v in cam.items():
        if isinstance(v, (int, float)) and k not in ("width", "height"):
            unit = "px" if k in ("fx", "fy", "cx", "cy") else ""
            rows.append({"name": k, "value": float(v), "std": fit.std.get(k, np.nan), "unit": unit})
    h = cam.get("housing")
    if isinstance(h, dict):
        rows.append({"name": "housing.distance", "value": h["distance"], "std": fit.std.get("distance", np.nan),
                     "unit": "m"})
        for key, name in (("alpha", "tilt_alpha"), ("beta", "tilt_beta"), ("tilt_rad", "tilt")):
            rows.append({"name": f"housing.{name}", "value": float(fit.extra.get(key, np.nan)),
                         "std": fit.std.get(name, np.nan), "unit": "rad"})
        for key in ("thickness", "n_glass", "n_water"):
            rows.append({"name": f"housing.{key}", "value": h[key], "std": fit.std.get(key, np.nan),
                         "unit": "m" if key == "thickness" else ""})
    return pd.DataFrame(rows)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return buf.getvalue()


def residual_plot(fit: Fit, views: list[View], image_size: tuple[int, int], scale: float) -> bytes:
    """PNG: residual vectors (× ``scale``) at every corner over the image, and |residual| against radius."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    byname = {v.name: v for v in views}
    P = np.concatenate([byname[n].corners for n in fit.view_names])
    R = np.concatenate(fit.residuals)
    mag = np.linalg.norm(R, axis=1)
    w, h = image_size
    fig, ax = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [1.6, 1]})
    q = ax[0].quiver(P[:, 0], P[:, 1], R[:, 0] * scale, R[:, 1] * scale, mag, angles="xy", scale_units="xy",
                     scale=1, cmap="viridis", width=0.002)
    ax[0].set_xlim(0, w)
    ax[0].set_ylim(h, 0)
    ax[0].set_aspect("equal")
    ax[0].set_title(f"{fit.model}: residuals (observed − projected) × {scale:g}, RMS {fit.rms:.3f} px")
    ax[0].set_xlabel("u (px)")
    ax[0].set_ylabel("v (px)")
    fig.colorbar(q, ax=ax[0], label="|residual| (px)")
    c = np.array([w / 2, h / 2]) if "cx" not in fit.camera else np.array([fit.camera["cx"], fit.camera["cy"]])
    r = np.linalg.norm(P - c, axis=1)
    ax[1].scatter(r, mag, s=3, alpha=0.5)
    ax[1].set_xlabel("distance from the principal point (px)")
    ax[1].set_ylabel("|residual| (px)")
    ax[1].set_title("residual against image radius")
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def coverage_plot(views: list[View], image_size: tuple[int, int], grid: tuple[int, int]) -> bytes:
    """PNG: heat map of how many corners fell in each image cell, with the corners on top."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H, frac = coverage(views, image_size, grid)
    w, h = image_size
    fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.8))
    im = ax.imshow(H, extent=[0, w, h, 0], cmap="magma", interpolation="nearest")
    pts = np.concatenate([v.corners for v in views])
    ax.scatter(pts[:, 0], pts[:, 1], s=1, c="cyan", alpha=0.4)
    ax.set_title(f"corner coverage: {len(views)} views, {100 * frac:.0f}% of {grid[0]}×{grid[1]} cells")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    fig.colorbar(im, ax=ax, label="corners per cell", fraction=0.035)
    fig.tight_layout()
    return _png(fig)


def write_report(result: "CalibrationResult", out_dir: str | Path, cfg: dict[str, Any]) -> Path:
    """Write per_image.csv, parameters.csv, residuals.png, coverage.png, model_choice.csv and report.md."""
    out = Path(out_dir)
    fit, views = result.fit, result.views
    size = result.image_size
    grid = tuple(cfg.get("coverage_grid", (8, 6)))
    byname = {v.name: v for v in views}
    d = result.detections
    per = pd.DataFrame({"image": fit.view_names, "rms_px": fit.per_view_rms,
                        "rms_first_fit_px": [d.first_rms.get(n, np.nan) for n in fit.view_names],
                        "corners": [len(r) for r in fit.residuals],
                        "detector": [byname[n].detector for n in fit.view_names],
                        "sharpness": [byname[n].sharpness for n in fit.view_names],
                        "status": "used"})
    dropped = [{"image": n, "rms_px": np.nan, "rms_first_fit_px": d.first_rms.get(n, d.rejected_rms.get(n, np.nan)),
                "corners": 0, "detector": "", "sharpness": np.nan, "status": "dropped: RMS outlier of the first fit"}
               for n in d.rejected]
    dropped += [{"image": n, "rms_px": np.nan, "rms_first_fit_px": np.nan, "corners": 0, "detector": "",
                 "sharpness": np.nan, "status": f"rejected by verification: {why}"} for n, why in d.failed_verification]
    dropped += [{"image": n, "rms_px": np.nan, "rms_first_fit_px": np.nan, "corners": 0, "detector": "",
                 "sharpness": np.nan, "status": f"larger verified grid {g}"} for n, g in d.larger]
    if dropped:
        per = pd.concat([per, pd.DataFrame(dropped)], ignore_index=True)
    atomic_write_text(out / "per_image.csv", per.to_csv(index=False))
    params = parameter_table(fit)
    atomic_write_text(out / "parameters.csv", params.to_csv(index=False))
    atomic_write_bytes(out / "residuals.png", residual_plot(fit, views, size, float(cfg.get("residual_scale", 100))))
    atomic_write_bytes(out / "coverage.png", coverage_plot(views, size, grid))
    if result.choice is not None:
        atomic_write_text(out / "model_choice.csv", pd.DataFrame(result.choice.table()).to_csv(index=False))
    lines = [f"# vbm calibrate — {fit.model}", "",
             f"- board: {result.board.describe()}",
             f"- views used: {len(fit.view_names)} of {result.detections.searched} searched; "
             f"board not found in {len(result.detections.not_found)}, unreadable {len(result.detections.unreadable)}",
             f"- RMS reprojection error: **{fit.rms:.4f} px** over {fit.n_points} corners",
             f"- model: {fit.model} — {result.reason}"]
    h = fit.camera.get("housing")
    if isinstance(h, dict):
        lines.append(f"- housing: interface distance **{1e3 * h['distance']:.2f} ± "
                     f"{1e3 * fit.std.get('distance', np.nan):.2f} mm**, window tilt **"
                     f"{np.degrees(fit.extra.get('tilt_rad', np.nan)):.3f} ± {np.degrees(fit.std.get('tilt', np.nan)):.3f}°**"
                     f" (1-sigma); glass {1e3 * h['thickness']:g} mm, n_glass {h['n_glass']:g}, n_water {h['n_water']:g}")
    lines.append("")
    if result.stereo is not None:
        s = result.stereo
        lines += [f"- stereo: {len(s.pair_names)} pairs, baseline **{1e3 * s.baseline:.2f} mm**, "
                  f"RMS {s.rms:.4f} px (with each camera's intrinsics fixed: {s.rms_fixed_intrinsics:.4f} px)", ""]
    if result.warnings:
        lines += ["## Warnings", ""] + [f"- {w}" for w in result.warnings] + [""]
    if result.choice is not None:
        lines += ["## Model choice (leave-images-out)", "", "| model | training RMS (px) | held-out RMS (px) | note |",
                  "|---|---|---|---|"]
        for s in result.choice.scores:
            lines.append(f"| {s.model} | {s.train_rms:.4f} | {s.heldout_rms:.4f} | {s.error} |")
        lines.append("")
    lines += ["## Parameters (1-sigma)", "", "| name | value | std | unit |", "|---|---|---|---|"]
    for _, r in params.iterrows():
        sd = "fixed" if not np.isfinite(r["std"]) else f"{r['std']:.2g}"
        lines.append(f"| {r['name']} | {r['value']:.6g} | {sd} | {r['unit']} |")
    lines += ["", "## Per-image RMS (first fit → final fit)", "",
              "| image | first fit RMS (px) | final RMS (px) | corners | detector | status |", "|---|---|---|---|---|---|"]
    for _, r in per.iterrows():
        lines.append(f"| {Path(str(r['image'])).name} | {r['rms_first_fit_px']:.4f} | {r['rms_px']:.4f} | "
                     f"{r['corners']} | {r['detector']} | {r['status']} |")
    lines += ["", "![residuals](residuals.png)", "", "![coverage](coverage.png)", ""]
    atomic_write_text(out / "report.md", "\n".join(lines))
    return out
