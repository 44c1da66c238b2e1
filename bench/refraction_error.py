"""Why vbm models refraction exactly: the error of the best central camera for a flat-port webcam.

A 640×480 webcam (75° horizontal field of view, distortion-free lens) behind a 5 mm acrylic
flat port in fresh water, port 10 / 30 / 60 mm from the lens. For each, the best OpenCV
radial-distortion camera (fx fy cx cy k1 k2 k3) is fitted to the exact flat-port model at 1 m
— what "calibrate under water and ignore refraction" gives — and then used at other
distances. Printed: RMS and max pixel error over the image (Markdown, for the README).
Usage: python bench/refraction_error.py [--fit 1.0] [--thickness 0.005]
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from vbm.camera import GLASS_INDEX, WATER_INDEX, FlatPortCamera, FlatPortHousing, PinholeCamera

DEPTHS = (0.3, 0.5, 1.0, 2.0, 5.0)
PORT_DISTANCES = (0.010, 0.030, 0.060)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", type=float, default=1.0, help="working distance of the fit, m")
    ap.add_argument("--thickness", type=float, default=0.005, help="acrylic thickness, m")
    args = ap.parse_args()

    w, h = 640, 480
    f = (w / 2) / math.tan(math.radians(75.0 / 2))
    lens = PinholeCamera(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
    print(f"Flat-port webcam {w}×{h}, 75° horizontal FOV (f = {f:.1f} px), {args.thickness * 1e3:.0f} mm acrylic "
          f"(n = {GLASS_INDEX['acrylic']}), fresh water (n = {WATER_INDEX['fresh']}).")
    print(f"Best central radial-distortion model (OpenCV k1 k2 k3) fitted at {args.fit:g} m; pixel error over "
          f"the image (41×31 grid) when used for points at depth z:\n")
    head = "| port distance | fitted fx (px) | " + " | ".join(f"{z:g} m RMS / max" for z in DEPTHS) + " |"
    print(head)
    print("|" + "---|" * (2 + len(DEPTHS)))
    for dist in PORT_DISTANCES:
        cam = FlatPortCamera(lens, FlatPortHousing(distance=dist, thickness=args.thickness,
                                                   n_glass=GLASS_INDEX["acrylic"], n_water=WATER_INDEX["fresh"]))
        approx, _ = cam.central_approximation(args.fit, tangential=False)
        cells = []
        for z in DEPTHS:
            e = cam.approximation_errors(approx, z)
            e = e[~np.isnan(e)]
            cells.append(f"{np.sqrt(np.mean(e ** 2)):.3f} / {e.max():.2f}")
        print(f"| {dist * 1e3:.0f} mm | {approx.fx:.1f} | " + " | ".join(cells) + " |")
    print("\nErrors in pixels. At the fitted distance the central model is nearly exact; away from it the")
    print("non-central refraction shows, and grows with the port distance.")


if __name__ == "__main__":
    main()
