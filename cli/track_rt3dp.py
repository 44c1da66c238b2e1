"""`vbm track LEFT --right RIGHT --rig rig.yaml --method rt3dp -o RUN_DIR`: the stereo RT-3DP tracker.

``cli/track.py`` owns the options and calls :func:`run`; this module only loads the inputs,
shows progress and prints a summary. The algorithm is ``vbm.stereo.track_stereo``.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from cli.common import info, is_quiet, say_where_the_partial_run_is
from vbm.camera.rig import StereoRig
from vbm.config import check_settings, load_config, load_user_config, merge


def load_rt3dp_config(config: str | Path | dict | None) -> dict[str, Any]:
    """configs/rt3dp.yaml, with a user's file (or dict) deep-merged over it."""
    base = load_config("rt3dp")
    if config is None:
        return base
    if isinstance(config, dict):
        check_settings(base, config)
        return merge(base, config)
    return merge(base, load_user_config("rt3dp", config))


def run(left: str | Path, right: str | Path, rig: str | Path | StereoRig, out_dir: str | Path,
        config: str | Path | dict | None = None, start: float | None = None, end: float | None = None,
        stride: int = 1) -> Any:
    """Track a stereo pair with RT-3DP and write the run folder; returns the StereoResult."""
    from vbm.io.camera_file import load_rig
    from vbm.stereo import track_stereo

    cfg = load_rt3dp_config(config)
    the_rig = rig if isinstance(rig, StereoRig) else load_rig(rig)
    t0 = time.perf_counter()
    state = {"last": t0, "n": 0}

    def progress(frame: int, st: str, n_points: int) -> None:
        state["n"] += 1
        now = time.perf_counter()
        if not is_quiet() and now - state["last"] > 2.0:
            state["last"] = now
            info(f"rt3dp: frame {frame}  {st}  {state['n'] / (now - t0):.1f} frames/s  {n_points} map points")

    try:
        res = track_stereo(str(left), str(right), the_rig, cfg, out_dir, start=start, end=end, stride=stride,
                           progress=progress)
    except KeyboardInterrupt:
        say_where_the_partial_run_is(out_dir)
        raise
    tracked = sum(s == "tracked" for s in res.state)
    info(f"rt3dp: {len(res.frames)} frames, {tracked} tracked, {len(res.model_frames)} model updates, "
         f"{res.ms_per_frame:.1f} ms/frame ({1e3 / max(res.ms_per_frame, 1e-9):.0f} frames/s) -> {out_dir}")
    return res
