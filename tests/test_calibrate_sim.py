"""`vbm calibrate --model flatport` on `vbm simulate`'s rendered calibration images (slow: renders
~90 images, then fits), against the dataset's exact camera_true.yaml."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from vbm.io.camera_file import load_camera_with_calibration


@pytest.fixture(scope="module")
def tilted_dataset(tmp_path_factory) -> Path:
    """The basin scenario with a tilted port (2.3°) 15 mm from the lens, 60 water + 30 air boards."""
    from vbm.simulate import generate_dataset
    out = tmp_path_factory.mktemp("sim") / "tilted"
    sc = {"extends": "basin",
          "camera": {"housing": {"normal": [0.035, -0.02, 1.0], "distance": 0.015}},
          "calib": {"water": {"count": 60, "distance_m": [0.15, 1.0]},
                    "air": {"count": 30, "distance_m": [0.15, 0.8]}}}
    return generate_dataset(sc, out, seed=2, frames=1)


def _fit_flatport_and_check(ds: Path, out: Path, board_option: str, capsys) -> tuple:
    """`vbm calibrate --model flatport` on ds/calib, then RMS ≤ 0.3 px, interface distance within
    1 mm and port tilt within 0.5° of ds/camera_true.yaml; returns (fitted camera, printed text)."""
    rc = main(["-q", "calibrate", str(ds / "calib" / "water"), board_option, str(ds / "calib" / "board.yaml"),
               "--model", "flatport", "--in-air", str(ds / "calib" / "air"), "--water", "fresh",
               "--glass", "acrylic", "--glass-thickness", "3", "-o", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    fit, calib = load_camera_with_calibration(out)
    true, _ = load_camera_with_calibration(ds / "camera_true.yaml")
    assert calib["rms_px"] <= 0.3
    assert abs(fit.housing.distance - true.housing.distance) < 1e-3
    tilt_err = math.degrees(math.acos(min(1.0, float(np.dot(fit.housing.normal_array, true.housing.normal_array)))))
    assert tilt_err < 0.5
    return fit, text


@pytest.mark.slow
def test_flatport_on_rendered_water_images(tilted_dataset: Path, capsys) -> None:
    """RMS ≤ 0.3 px, interface distance within 1 mm, tilt within 0.5° of the rendering camera."""
    fit, text = _fit_flatport_and_check(tilted_dataset, tilted_dataset / "camera_fit.yaml", "--board", capsys)
    m = re.search(r"interface distance ([0-9.]+) ± ([0-9.]+) mm, tilt ([0-9.]+)", text)
    assert m and float(m.group(1)) == pytest.approx(1e3 * fit.housing.distance, abs=0.01)


@pytest.mark.slow
def test_flatport_on_sample_data(tmp_path: Path, capsys) -> None:
    """The same on sample_data/ (the basin scenario as shipped: 20 water + 16 air boards)."""
    ds = Path(__file__).resolve().parent.parent / "sample_data"
    if not (ds / "calib" / "water").is_dir():
        pytest.skip("sample_data/calib not present")
    _fit_flatport_and_check(ds, tmp_path / "camera_fit.yaml", "--board-file", capsys)
