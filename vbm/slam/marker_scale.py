"""Metric scale from fiducials of known size seen in the two initialisation views (``--scale-markers``).

A monocular map has no scale. A square marker (or a ChArUco board) of known size that is seen
in both views of the initialisation fixes it: its corners, triangulated from the two views in
map units, form a shape whose size in metres the layout gives. Only the *size* is used — the
distances between the corners of one fiducial, never where the layout places it — so a later
``vbm evaluate`` against the same markers' survey poses stays independent of the tracking.

The scale of each fiducial is the least-squares similarity scale between its triangulated
corners and its corners in the layout (Umeyama); the map's scale is their median, and its
spread says how well the views agree (a marker seen with little parallax gives a poor one,
so fiducials whose triangulation angle is too small are left out).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np


@dataclass
class MarkerScale:
    """The metres per map unit found at one initialisation, and the fiducials behind it."""

    metres_per_unit: float
    fiducials: list[str] = field(default_factory=list)
    per_fiducial: list[float] = field(default_factory=list)

    @property
    def spread(self) -> float:
        """Relative spread (max − min) / median of the per-fiducial scales (0 for a single one)."""
        v = np.asarray(self.per_fiducial, float)
        return float((v.max() - v.min()) / np.median(v)) if len(v) > 1 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"metres_per_unit": self.metres_per_unit, "fiducials": list(self.fiducials),
                "per_fiducial": [round(v, 9) for v in self.per_fiducial], "spread": round(self.spread, 6)}


def _keyed(obs: Any) -> dict[tuple[str, tuple[float, ...]], tuple[np.ndarray, np.ndarray]]:
    """Points of an Observations by (fiducial label, its corner in the fiducial's own layout)."""
    out = {}
    for label, start, n in obs.groups:
        for i in range(start, start + n):
            w = obs.world_points[i]
            out[(label, tuple(np.round(w, 7).tolist()))] = (obs.image_points[i], w)
    return out


def _triangulate(xn0: np.ndarray, xn1: np.ndarray, T_cw1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Midpoints [N,3] of the rays through normalised points of view 0 (identity) and view 1
    (``T_cw1``), in view 0's frame, and the angle (rad) between each pair of rays."""
    from vbm.geometry.triangulation import camera_centre, parallax_angles, triangulate_midpoint

    c1 = camera_centre(T_cw1)
    d0 = np.column_stack([xn0, np.ones(len(xn0))])
    d1 = np.column_stack([xn1, np.ones(len(xn1))]) @ T_cw1[:3, :3]     # view-1 rays in view 0: Rᵀ r
    X = triangulate_midpoint(np.zeros_like(d0), d0, np.broadcast_to(c1, d1.shape), d1)
    return X, parallax_angles(X, np.zeros(3), c1)


def _size_ratio(X: np.ndarray, W: np.ndarray) -> float:
    """Metres per map unit of one fiducial: Umeyama's scale c of W ≈ c R X + t; NaN if degenerate."""
    from vbm.errors import DataError
    from vbm.geometry.umeyama import umeyama_alignment
    try:
        return float(umeyama_alignment(X, W)[2])
    except DataError:
        return float("nan")


def _median_scale(names: list[str], scales: list[float]) -> MarkerScale | None:
    keep = [(n, c) for n, c in zip(names, scales) if np.isfinite(c) and c > 0]
    if not keep:
        return None
    return MarkerScale(float(np.median([c for _, c in keep])), [n for n, _ in keep], [c for _, c in keep])


def marker_scale(obs0: Any, obs1: Any, normalize: Callable[[np.ndarray], np.ndarray], T_cw1: np.ndarray,
                 min_angle_deg: float = 1.0, min_points: int = 4) -> MarkerScale | None:
    """Metres per map unit from the fiducials seen in both views, or None when none qualifies.

    ``obs0``/``obs1``: ``vbm.markers.detection.Observations`` of view 0 (the map's origin) and
    view 1 (pose ``T_cw1`` in map units); ``normalize``: pixels → undistorted normalised
    coordinates of the tracking camera. A fiducial needs ``min_points`` corners in both views,
    in front of both cameras, seen under a median ray angle of at least ``min_angle_deg``.
    """
    a, b = _keyed(obs0), _keyed(obs1)
    labels = sorted({k[0] for k in a.keys() & b.keys()})
    names, scales = [], []
    for label in labels:
        keys = [k for k in a.keys() & b.keys() if k[0] == label]
        if len(keys) < min_points:
            continue
        px0 = np.array([a[k][0] for k in keys], float)
        px1 = np.array([b[k][0] for k in keys], float)
        W = np.array([a[k][1] for k in keys], float)
        X, angle = _triangulate(normalize(px0), normalize(px1), T_cw1)
        z1 = (X @ T_cw1[:3, :3].T + T_cw1[:3, 3])[:, 2]
        if np.any(X[:, 2] <= 0) or np.any(z1 <= 0) or np.degrees(np.median(angle)) < min_angle_deg:
            continue
        names.append(label)
        scales.append(_size_ratio(X, W))
    return _median_scale(names, scales)


def _triangulate_views(T_cws: list[np.ndarray], xns: list[np.ndarray]) -> np.ndarray | None:
    """One point from normalised observations in several views (linear DLT, Hartley & Zisserman
    §12.2), or None when it is behind a camera."""
    A = []
    for T, x in zip(T_cws, xns):
        P = T[:3, :]
        A.append(x[0] * P[2] - P[0])
        A.append(x[1] * P[2] - P[1])
    _, _, vt = np.linalg.svd(np.asarray(A))
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        return None
    X = X[:3] / X[3]
    if any((T[:3, :3] @ X + T[:3, 3])[2] <= 0 for T in T_cws):
        return None
    return X


def map_scale(views: list[tuple[np.ndarray, Any]], normalize: Callable[[np.ndarray], np.ndarray],
              min_views: int = 3, min_points: int = 4) -> MarkerScale | None:
    """Metres per map unit from every keyframe that saw a fiducial (the map's final poses).

    ``views``: (T_cw of a keyframe, its Observations). Each fiducial corner seen in at least
    ``min_views`` keyframes is triangulated from all of them — a much longer baseline than the
    initialisation pair, so the scale is set again after tracking from this.
    """
    seen: dict[tuple[str, tuple[float, ...]], list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for T, obs in views:
        for key, (px, w) in _keyed(obs).items():
            seen.setdefault(key, []).append((T, px, w))
    labels = sorted({k[0] for k, v in seen.items() if len(v) >= min_views})
    names, scales = [], []
    for label in labels:
        X, W = [], []
        for key, v in seen.items():
            if key[0] != label or len(v) < min_views:
                continue
            xn = normalize(np.array([p for _, p, _ in v], float))
            P = _triangulate_views([T for T, _, _ in v], list(xn))
            if P is not None:
                X.append(P)
                W.append(v[0][2])
        if len(X) < min_points:
            continue
        names.append(label)
        scales.append(_size_ratio(np.array(X), np.array(W)))
    return _median_scale(names, scales)
