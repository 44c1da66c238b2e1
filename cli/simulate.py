"""``vbm simulate``: render a synthetic underwater dataset (thin wrapper over vbm.simulate)."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from cli.common import info, is_quiet


@click.command(name="simulate")
@click.argument("scenario", metavar="SCENARIO.yaml")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset folder to write (created if missing).")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed: same seed, same dataset.")
@click.option("--frames", type=click.IntRange(min=1), default=None,
              help="Render only the first N frames of the scenario's video.")
def command(scenario: str, out_dir: Path, seed: int, frames: int | None) -> None:
    """Render SCENARIO (a YAML file, or basin / seafloor / survey from configs/simulate/) into a dataset:
    video.mp4 (+ right.mp4), ground_truth.csv, camera_true.yaml / rig_true.yaml, calib/, markers_layout.yaml,
    scene.ply, dataset.json.

    Example: vbm simulate configs/simulate/basin.yaml -o basin_ds --seed 0 --frames 300
    """
    from vbm.io.paths import check_output_folder
    from vbm.simulate import generate_dataset

    check_output_folder(out_dir, {"SCENARIO": scenario})
    from vbm.simulate.dataset import load_scenario
    load_scenario(scenario)   # a bad scenario is reported before the output folder is created
    from vbm.io.atomic import check_writable
    check_writable(out_dir)

    show = not is_quiet() and sys.stderr.isatty()
    state = {"stage": None, "t0": time.perf_counter()}

    def progress(stage: str, done: int, total: int) -> None:
        if stage != state["stage"]:
            if show and state["stage"] is not None:
                click.echo("", err=True)
            state["stage"], state["t0"] = stage, time.perf_counter()
        if show:
            rate = done / max(time.perf_counter() - state["t0"], 1e-9)
            click.echo(f"\r  {stage}: {done}/{total} ({rate:.1f}/s)", err=True, nl=False)

    t0 = time.perf_counter()
    out = generate_dataset(scenario, out_dir, seed=seed, frames=frames, progress=progress)
    from vbm.simulate.dataset import LAST_TIMING
    fps_rendered = LAST_TIMING.get("frames", 0) / max(LAST_TIMING.get("render_seconds", 0.0), 1e-9)
    if show:
        click.echo("", err=True)
    import json
    meta = json.loads((out / "dataset.json").read_text())
    videos = " + ".join(meta["videos"])
    info(f"vbm simulate: wrote {out}/ — {videos} ({meta['frames']} frames, {meta['fps']:g} fps), "
         f"ground_truth.csv, {meta['camera']}, calib/ ({meta.get('calib', {}).get('water', {}).get('images', 0)} water + "
         f"{meta.get('calib', {}).get('air', {}).get('images', 0)} air images), markers_layout.yaml, scene.ply, "
         f"dataset.json in {time.perf_counter() - t0:.1f} s ({fps_rendered:.1f} video frames rendered/s)")
