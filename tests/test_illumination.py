"""Frontend.normalise_illumination: corners follow the seabed under moving caustics, not the light."""
from __future__ import annotations

import cv2
import numpy as np

from vbm.camera import OpenCVCamera
from vbm.config import load_config
from vbm.simulate.caustics import Caustics
from vbm.simulate.textures import spectral_noise
from vbm.slam.frontend import Frontend


def _frontend(normalise: bool) -> Frontend:
    cfg = load_config("track")["frontend"]
    cfg = {**cfg, "illumination": {**cfg["illumination"], "normalise": normalise}}
    cam = OpenCVCamera(640, 360, 400.0, 400.0, 319.5, 179.5)
    return Frontend(cam, cfg)


def _lit(albedo: np.ndarray, t: float) -> np.ndarray:
    """The albedo under sky light (0.4) + sunlight (0.6) focused by waves at time t, as 8-bit grey."""
    c = Caustics.from_config({"tile_m": 1.0, "grid": 128, "wavelength_m": [0.08, 0.5], "rms_slope": 0.025},
                             2.0, 1.333, 3)
    E = cv2.resize(c.irradiance(t), (640, 640), interpolation=cv2.INTER_CUBIC)[:360]
    return np.clip(albedo * (0.4 + 0.6 * E) * 255, 0, 255).astype(np.uint8)


def test_corners_under_two_caustic_nets_are_the_same_floor_corners():
    rng = np.random.default_rng(0)
    # a floor: grout lines every 40 px on mottled glaze
    yy, xx = np.mgrid[0:360, 0:640]
    grout = (np.minimum(xx % 40, yy % 40) < 2)
    albedo = 0.45 * (1 + 0.15 * spectral_noise((360, 640), rng, beta=1.0, min_wavelength=2, max_wavelength=20))
    albedo = np.where(grout, 0.25, albedo)
    a, b = _lit(albedo, 0.0), _lit(albedo, 1.0)          # one floor, the light of two stills 1 s apart
    right, precision = {}, {}
    for on in (False, True):
        fe = _frontend(on)
        pa, da = fe.detect(fe.preprocess(a), wide=True)
        pb, db = fe.detect(fe.preprocess(b), wide=True)
        knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
        best = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        err = np.array([np.linalg.norm(pa[m.queryIdx] - pb[m.trainIdx]) for m in best])
        right[on], precision[on] = int(np.sum(err < 2.0)), float(np.mean(err < 2.0))
    # measured: 9 of 146 ratio matches right (6 %) on the plain CLAHE image, 363 of 420 (86 %) normalised
    assert precision[False] < 0.3
    assert right[True] > 200 and precision[True] > 0.7, (right, precision)
