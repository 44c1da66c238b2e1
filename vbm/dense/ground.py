"""The ground frame of the orthomosaic and DEM: a plane of the seabed with x, y on it and z up.

With a marker alignment the map frame already is the markers' frame, whose z = 0 plane is the
layout's floor: the ground frame is the map frame itself. Without one, a plane is fitted to the
dense cloud (least squares, then refitted on the points within 2.5 robust sigmas so that
rocks and debris do not tilt it); z points to the side the cameras were on, x follows the map's
own x projected on the plane.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vbm.errors import DataError


@dataclass
class GroundFrame:
    """ground = R · (map − origin); rows of R are the ground x, y, z axes in map coordinates."""

    R: np.ndarray
    origin: np.ndarray
    kind: str

    def to_ground(self, P: np.ndarray) -> np.ndarray:
        return (np.asarray(P, float) - self.origin) @ self.R.T

    def to_map(self, G: np.ndarray) -> np.ndarray:
        return np.asarray(G, float) @ self.R + self.origin

    def to_dict(self) -> dict:
        return {"kind": self.kind, "R_ground_from_map": self.R.tolist(), "origin_in_map": self.origin.tolist(),
                "formula": "ground = R_ground_from_map @ (map - origin_in_map)"}


def markers_ground() -> GroundFrame:
    """The markers' frame: the layout's z = 0 plane, z up."""
    return GroundFrame(np.eye(3), np.zeros(3), "the markers' z = 0 plane (map frame)")


def fit_ground(points: np.ndarray, camera_centres: np.ndarray) -> GroundFrame:
    """A plane fitted to the seabed points [N,3], oriented towards the cameras [M,3]."""
    P = np.asarray(points, float)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 3:
        raise DataError("too few dense points to fit the seabed plane")
    keep = np.ones(len(P), bool)
    n = np.array([0.0, 0.0, 1.0])
    c = P.mean(axis=0)
    for _ in range(3):
        Q = P[keep]
        c = Q.mean(axis=0)
        _, _, Vt = np.linalg.svd(Q - c, full_matrices=False)
        n = Vt[2]
        r = (P - c) @ n
        mad = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep]))) + 1e-12
        keep = np.abs(r - np.median(r[keep])) <= 2.5 * mad
        if keep.sum() < 3:
            break
    if np.median((np.asarray(camera_centres, float) - c) @ n) < 0:
        n = -n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R = np.stack([x, y, n])
    # origin on the plane below the points' centre
    return GroundFrame(R, c, "a plane fitted to the seabed (dense cloud), z towards the cameras")
