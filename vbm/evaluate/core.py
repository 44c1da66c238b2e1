"""``evaluate()``: read, associate, align, measure, plot and report — the whole of ``vbm evaluate``."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from vbm.errors import ConfigError, DataError, InputError
from vbm.evaluate.alignment import fit_alignment, select_fit_pairs
from vbm.evaluate.association import associate
from vbm.evaluate.map_accuracy import MapAccuracy, ReferenceSurface, map_accuracy
from vbm.evaluate.metrics import RPEResult, ape, path_lengths, rpe_frames, rpe_path
from vbm.evaluate.result import EvaluationResult
from vbm.geometry.quaternion import quat_to_matrix

RUN_TRAJECTORIES = ("trajectory.csv", "trajectory.tum")


def resolve_estimate(path: str | Path) -> Path:
    """A run folder's trajectory.csv (else trajectory.tum), or the file itself."""
    p = Path(path)
    if p.is_dir():
        for name in RUN_TRAJECTORIES:
            if (p / name).is_file():
                return p / name
        raise InputError(f"run folder has no {' or '.join(RUN_TRAJECTORIES)}", path=p)
    if not p.exists():
        raise InputError("file not found (expected a run folder or a trajectory file)", path=p)
    return p


def _run_viewing_distance(est_file: Path, positions: np.ndarray, axes: np.ndarray) -> float:
    """The cameras' viewing distance from the sparse map.ply beside the run's trajectory."""
    from vbm.evaluate.alignment import viewing_distance
    from vbm.io.ply import read_point_cloud

    mp = est_file.parent / "map.ply"
    if not mp.is_file():
        raise InputError("--align sim3_view needs the run's map.ply beside the trajectory (the cameras' viewing "
                         "distance); give the run folder as ESTIMATE", path=est_file, field="align")
    L = viewing_distance(positions, axes, read_point_cloud(mp)[0])
    if L is None:
        raise DataError("--align sim3_view: no camera sees enough of map.ply to give a viewing distance",
                        path=mp, field="align")
    return L


def _find_maps(estimate: Path, map_path: str | Path | None) -> list[Path]:
    """map.ply and map_filtered.ply: from ``map_path`` (and its filtered sibling) or the run folder."""
    if map_path is not None:
        mp = Path(map_path)
        if mp.is_dir():
            mp = mp / "map.ply"
        if not mp.is_file():
            raise InputError("map file not found", path=mp, field="map")
        maps = [mp]
        if mp.name in ("dense.ply", "mesh.ply"):     # a `vbm map` folder: measure both of its surfaces
            other = mp.with_name("mesh.ply" if mp.name == "dense.ply" else "dense.ply")
            return maps + ([other] if other.is_file() else [])
        sibling = mp.with_name("map_filtered.ply")
        if mp.name == "map.ply" and sibling.is_file():
            maps.append(sibling)
        return maps
    folder = Path(estimate) if Path(estimate).is_dir() else None
    if folder is None:
        raise InputError("--reference-surface needs a map: give --map RUN_DIR/map.ply or a run folder as ESTIMATE",
                         path=estimate, field="map")
    maps = [folder / n for n in ("map.ply", "map_filtered.ply") if (folder / n).is_file()]
    if not maps:
        raise InputError("run folder has no map.ply to compare with the reference surface", path=folder,
                         field="map")
    return maps


def _unposed_rows(path: Path, n_posed: int) -> int:
    """Frames of a trajectory.csv / markers.csv that have no pose (lost, no marker seen)."""
    from vbm.io.trajectory import read_trajectory_table, sniff_trajectory_format

    try:
        if sniff_trajectory_format(path) != "csv":
            return 0
        return max(len(read_trajectory_table(path)) - n_posed, 0)
    except Exception:  # counting is informative only; the trajectory itself was read fine
        return 0


def main_map_poses(est: Any) -> tuple[Any, int]:
    """The poses of the main map (segment 0) of a trajectory.csv with a ``segment`` column, and
    how many poses of other maps were left out: each map has its own world frame and scale, so
    one alignment over all of them would mix frames (DESIGN.md)."""
    if est.extra is None or "segment" not in est.extra.columns:
        return est, 0
    seg = est.extra["segment"].to_numpy(dtype=float, na_value=0.0)
    main = seg == 0
    return (est, 0) if main.all() else (est.subset(main), int((~main).sum()))


def _parse_window(align_time: Any) -> tuple[float, float] | None:
    if align_time is None:
        return None
    if isinstance(align_time, str):
        parts = align_time.split(":")
        try:
            if len(parts) != 2:
                raise ValueError
            return float(parts[0]), float(parts[1])
        except ValueError:
            raise ConfigError(f"expected T0:T1 in seconds (e.g. 0:5), got {align_time!r}",
                              field="align_time") from None
    t0, t1 = align_time
    return float(t0), float(t1)


def evaluate(estimate_path: str | Path, ground_truth_path: str | Path, out_dir: str | Path | None,
             *, align: str | None = None, align_frames: int | None = None, align_time: Any = None,
             t_max_diff: float | None = None, t_offset: float | None = None, fmt: str = "auto",
             estimate_format: str = "auto", reference_surface: str | Path | None = None,
             map_path: str | Path | None = None, config: dict | None = None, plots: bool = True,
             gt_kwargs: dict | None = None, progress: Callable[[str], None] | None = None
             ) -> EvaluationResult:
    """Align an estimated trajectory to ground truth and write the report folder ``out_dir``.

    Options override ``configs/evaluate.yaml`` (``config`` deep-merges over it first).
    ``fmt`` names the ground truth's format (auto|csv|tum|euroc|kitti|table); ``gt_kwargs`` go to
    its reader (KITTI: ``times=``/``fps=``). ``out_dir=None`` computes without writing.
    ``progress(stage)`` is called as stages start. Raises InputError/ConfigError/DataError.
    """
    import time

    from vbm.config import load_config
    from vbm.io.trajectory import read_trajectory

    cfg = load_config("evaluate", config)
    acfg, lcfg, rcfg, mcfg, pcfg = (cfg.get(k, {}) for k in ("association", "alignment", "rpe", "map", "plots"))
    t_max_diff = float(acfg.get("t_max_diff", 0.02) if t_max_diff is None else t_max_diff)
    t_offset = float(acfg.get("t_offset", 0.0) if t_offset is None else t_offset)
    method = (align or lcfg.get("method", "sim3")).lower()
    if align_frames is None and align_time is None:
        align_frames, align_time = lcfg.get("frames"), lcfg.get("time_window")
    window = _parse_window(align_time)
    timings: dict[str, float] = {}
    note = progress or (lambda stage: None)
    t0 = time.perf_counter()

    note("reading")
    est_file = resolve_estimate(estimate_path)
    gt_path = Path(ground_truth_path)
    if gt_path.is_dir():
        raise InputError("expected a ground-truth trajectory file, found a folder", path=gt_path)
    est = read_trajectory(est_file, estimate_format)
    gt = read_trajectory(gt_path, fmt, **(gt_kwargs or {}))
    est_unposed = _unposed_rows(est_file, len(est)) if estimate_format in ("auto", "csv") else 0
    est, est_other_maps = main_map_poses(est)
    timings["read"] = time.perf_counter() - t0

    note("associating")
    t1 = time.perf_counter()
    from vbm.io.trajectory import sniff_trajectory_format

    gt_fmt = sniff_trajectory_format(gt_path) if fmt == "auto" else fmt
    if gt_fmt == "kitti" and not (gt_kwargs or {}).get("times") and not (gt_kwargs or {}).get("fps"):
        # KITTI poses carry no time, only their row: pair by video frame (as evo pairs KITTI files
        # pose by pose), never by comparing seconds with row numbers
        if est.frames is None:
            if len(est) != len(gt):
                raise DataError(f"the KITTI ground truth has no timestamps and the estimate has no frame numbers "
                                f"({len(est)} vs {len(gt)} poses); give --gt-times times.txt", path=gt_path,
                                field="timestamp")
            est_keys = np.arange(len(est), dtype=float)
        else:
            est_keys = est.frames.astype(float)
        assoc = associate(est_keys, gt.frames.astype(float), 0.0, 0.0,
                          est_name=str(est_file), gt_name=str(gt_path))
        assoc.t_max_diff, assoc.t_offset = 0.0, 0.0
        assoc.by_frame = True
    else:
        assoc = associate(est.timestamps, gt.timestamps, t_max_diff, t_offset,
                          est_name=str(est_file), gt_name=str(gt_path))
    assoc.est_unposed = est_unposed
    assoc.est_other_maps = est_other_maps
    ei, gi = assoc.est_idx, assoc.gt_idx
    est_times = est.timestamps[ei] + t_offset
    est_p, gt_p = est.positions[ei], gt.positions[gi]
    est_R, gt_R = quat_to_matrix(est.quaternions[ei]), quat_to_matrix(gt.quaternions[gi])
    timings["associate"] = time.perf_counter() - t1

    note("aligning")
    t1 = time.perf_counter()
    used, selection = select_fit_pairs(len(ei), est_times, align_frames, window)
    view = {}
    if method == "sim3_view":
        view = {"est_axes": est_R[:, :, 2], "gt_axes": gt_R[:, :, 2],
                "view_distance": _run_viewing_distance(est_file, est_p, est_R[:, :, 2])}
    alignment = fit_alignment(est_p, gt_p, method, used, selection, **view)
    est_pa = alignment.apply_points(est_p)
    est_Ra = alignment.apply_rotations(est_R)
    timings["align"] = time.perf_counter() - t1

    note("measuring")
    t1 = time.perf_counter()
    ape_res = ape(gt_p, gt_R, est_pa, est_Ra)
    rpes: list[RPEResult] = []
    step_t = np.full(len(ei), np.nan)
    step_r = np.full(len(ei), np.nan)
    if len(ei) >= 2:
        all_pairs = bool(rcfg.get("all_pairs", False))
        step = None
        for d in rcfg.get("deltas_frames", [1]) or []:
            if int(d) < len(ei):
                rpes.append(rpe_frames(gt_p, gt_R, est_pa, est_Ra, int(d), all_pairs))
                if int(d) == 1:
                    step = rpes[-1]  # consecutive pairs (i, i+1): the per-pose step errors
        if step is None:
            step = rpe_frames(gt_p, gt_R, est_pa, est_Ra, 1, all_pairs=True)
        step_t[1:], step_r[1:] = step.trans_m, step.rot_deg
        acc = path_lengths(gt_p)
        if acc[-1] > 0:
            for frac in rcfg.get("window_fractions", []) or []:
                r = rpe_path(gt_p, gt_R, est_pa, est_Ra, float(frac) * acc[-1],
                             float(rcfg.get("window_tolerance", 0.1)), rcfg.get("window_max_pairs"), acc)
                if len(r.i):
                    r.label = f"window {100 * float(frac):g} % of path ({r.delta:.3g} m)"
                    rpes.append(r)
    timings["metrics"] = time.perf_counter() - t1

    maps: list[MapAccuracy] = []
    if reference_surface is not None:
        note("map accuracy")
        t1 = time.perf_counter()
        surface = ReferenceSurface(reference_surface)
        for mp in _find_maps(Path(estimate_path), map_path):
            maps.append(map_accuracy(mp, surface, alignment, float(mcfg.get("within_threshold_m", 0.01)),
                                     float(mcfg.get("percentile", 95))))
        timings["map"] = time.perf_counter() - t1
    elif map_path is not None:
        raise ConfigError("--map needs --reference-surface (the true surface to compare the map with)",
                          field="reference_surface")

    result = EvaluationResult(
        estimate_path=est_file, ground_truth_path=gt_path, out_dir=Path(out_dir) if out_dir else Path("."),
        association=assoc, alignment=alignment, ape=ape_res, rpe=rpes, est_times=est_times,
        gt_times=gt.timestamps[gi], est_frames=None if est.frames is None else est.frames[ei],
        gt_positions=gt_p, est_positions=est_pa, step_trans_m=step_t, step_rot_deg=step_r, maps=maps,
        reference_surface=None if reference_surface is None else Path(reference_surface), timings=timings)

    if out_dir is not None:
        from vbm.evaluate.report import write_report

        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise InputError("the report location exists and is not a folder", path=out)
        plot_files: dict[str, Path] = {}
        if plots:
            note("plotting")
            t1 = time.perf_counter()
            plot_files = make_plots(result, pcfg, window)
            timings["plots"] = time.perf_counter() - t1
        note("writing")
        t1 = time.perf_counter()
        result.files = {**write_report(result, plot_files), **plot_files}
        result.files.update(write_aligned(result, est_file, estimate_format, map_path))
        timings["write"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0
    return result


def write_aligned(result: EvaluationResult, est_file: Path, estimate_format: str,
                  map_path: str | Path | None) -> dict[str, Path]:
    """trajectory_aligned.tum / .csv (every estimated pose, in the ground truth's frame) and
    map_aligned.ply (the run's sparse map, likewise), so the aligned results need no more glue."""
    from vbm.geometry.quaternion import matrix_to_quat
    from vbm.io.numeric_csv import save_numeric_csv
    from vbm.io.ply import read_point_cloud, write_point_cloud
    from vbm.io.trajectory import Trajectory, read_trajectory, write_tum

    out = Path(result.out_dir)
    al = result.alignment
    files: dict[str, Path] = {}
    est = read_trajectory(est_file, estimate_format)
    R = al.apply_rotations(quat_to_matrix(est.quaternions))
    P = al.apply_points(est.positions)
    q = matrix_to_quat(R)
    # 9 fixed decimals (nanoseconds, nanometres) through the numba writer: pandas' "%.9g" kept 9
    # significant digits (a Unix timestamp printed as 1.6e+09) and took ~50 s for a million poses
    files["trajectory_aligned.tum"] = write_tum(out / "trajectory_aligned.tum",
                                                Trajectory(est.timestamps, P, q, est.frames, None), decimals=9)
    frames = est.frames if est.frames is not None else np.arange(len(est))
    files["trajectory_aligned.csv"] = save_numeric_csv(
        out / "trajectory_aligned.csv", ["frame", "timestamp", "x", "y", "z", "qx", "qy", "qz", "qw"],
        [np.asarray(frames, float), est.timestamps, *P.T, *q.T], [0] + [9] * 8)
    src = None
    if map_path is not None and Path(map_path).is_file() and Path(map_path).name.startswith("map"):
        src = Path(map_path)
    elif est_file.parent.joinpath("map.ply").is_file() and est_file.name in RUN_TRAJECTORIES:
        src = est_file.parent / "map.ply"
    if src is not None:
        xyz, rgb, attrs = read_point_cloud(src)
        files["map_aligned.ply"] = write_point_cloud(out / "map_aligned.ply", al.apply_points(xyz), rgb, attrs,
                                                     comment="vbm sparse map in the ground truth's frame "
                                                             f"(alignment.json: {al.method})")
    return files


def make_plots(result: EvaluationResult, pcfg: dict, window: tuple[float, float] | None) -> dict[str, Path]:
    """All report PNGs into ``result.out_dir``; returns {name: path}."""
    from vbm.evaluate import plots as P

    out = Path(result.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mp, dpi = int(pcfg.get("max_line_points", 20000)), int(pcfg.get("dpi", 120))
    files: dict[str, Path] = {}
    p2, p3 = P.plot_trajectories(result.gt_positions, result.est_positions, out / "trajectory_top.png",
                                 out / "trajectory_3d.png", result.alignment.used, mp, dpi, t=result.est_times)
    files["trajectory_top.png"], files["trajectory_3d.png"] = p2, p3
    al = result.alignment
    fit = None
    if 0 < len(al.used) < len(result.est_times):
        fit = (float(result.est_times[al.used].min()), float(result.est_times[al.used].max()))
    files["error_over_time.png"] = P.plot_error_over_time(result.est_times, result.ape.signed, result.ape.radius,
                                                          result.ape.rotation_deg, out / "error_over_time.png",
                                                          mp, dpi, fit)
    files["error_histogram.png"] = P.plot_histogram(result.ape.radius, out / "error_histogram.png",
                                                    int(pcfg.get("histogram_bins", 50)), dpi)
    for m in result.maps:
        stem = Path(m.name).stem
        files[f"{stem}_error.png"] = P.plot_map_error(m.points, m.distance, out / f"{stem}_error.png",
                                                      result.gt_positions, int(pcfg.get("max_map_points", 200000)),
                                                      dpi, m.name)
    return files
