"""Finding the layout's fiducials in an image: ArUco / AprilTag markers and ChArUco boards.

``cv2.aruco.ArucoDetector`` (one per dictionary of free markers, sub-pixel corner refinement)
and ``cv2.aruco.CharucoDetector`` (interpolated chessboard corners, more accurate than marker
corners). The result pairs every detected image point with its world point from the layout.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vbm.markers.layout import MarkerLayout, aruco_dictionary

_REFINE = {"none": "CORNER_REFINE_NONE", "subpix": "CORNER_REFINE_SUBPIX",
           "contour": "CORNER_REFINE_CONTOUR", "apriltag": "CORNER_REFINE_APRILTAG",
           "edges": "CORNER_REFINE_SUBPIX"}  # edges: OpenCV's subpix, then vbm's edge-line fit


@dataclass
class Observations:
    """Image points [N,2] (px) and their world points [N,3] (m), grouped by fiducial."""

    image_points: np.ndarray
    world_points: np.ndarray
    groups: list[tuple[str, int, int]] = field(default_factory=list)  # (label, start, count)
    n_markers: int = 0        # free markers + board markers seen

    def __len__(self) -> int:
        return len(self.image_points)

    @property
    def lone_marker(self) -> bool:
        """Exactly one square marker and nothing else: the case of the planar pose ambiguity."""
        return len(self.groups) == 1 and self.groups[0][2] == 4


def _fit_lines(P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted total-least-squares lines through point sets P [...,K,2]: (centroid [...,2], unit direction [...,2])."""
    ws = np.maximum(w.sum(-1, keepdims=True), 1e-12)
    c = (P * w[..., None]).sum(-2) / ws
    d = P - c[..., None, :]
    sxx = (w * d[..., 0] ** 2).sum(-1)
    syy = (w * d[..., 1] ** 2).sum(-1)
    sxy = (w * d[..., 0] * d[..., 1]).sum(-1)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # principal axis of the 2×2 scatter
    return c, np.stack([np.cos(ang), np.sin(ang)], -1)


def srgb_to_linear_lut() -> np.ndarray:
    """[256] float32: 8-bit sRGB code -> linear intensity (IEC 61966-2-1)."""
    x = np.arange(256) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def refine_marker_corners(gray: np.ndarray, corners: np.ndarray, n_modules: float, samples: int = 24,
                          profile: int = 15, passes: int = 2, max_shift_px: float = 2.0,
                          lut: np.ndarray | None = None, edge_model: str = "quadratic") -> np.ndarray:
    """Unbiased sub-pixel marker corners [M,4,2]: intersections of lines fitted to the marker's edges.

    cv2.cornerSubPix is biased on the convex corners of a marker (about 0.15 px towards the
    marker's centre even on an ideal image: it is a saddle-point detector), which shrinks the
    marker and puts a 1 m pose ~3 mm too far. Here each edge is located at ``samples`` points
    per half edge by the centroid of the intensity gradient along its normal (unbiased for a
    symmetric blur). ``edge_model="quadratic"`` fits each whole edge's offset from its chord
    with a parabola (lens distortion and refraction bend straight edges) and intersects the
    tangents of adjacent edges at their shared corner; ``"line"`` fits a line to the half of
    each edge next to the corner and intersects those. Corners that move more
    than ``max_shift_px`` keep their input position. Corner order TL, TR, BR, BL (clockwise).
    ``lut`` maps 8-bit codes to linear light first: cameras blur in linear light and then
    gamma-encode, which moves an encoded edge ~0.2–0.5 px into the dark side.
    """
    import cv2

    img = np.ascontiguousarray(lut[gray] if lut is not None else gray, dtype=np.float32)
    C = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
    A, B = C, np.roll(C, -1, axis=1)
    L = np.linalg.norm(B - A, axis=-1)
    tdir = (B - A) / np.maximum(L, 1e-9)[..., None]
    nrm = np.stack([tdir[..., 1], -tdir[..., 0]], -1)   # outward for clockwise (image) corner order
    half = np.clip(0.45 * L / n_modules, 1.0, 4.0)       # stay inside the black border
    t = np.concatenate([np.linspace(0.06, 0.46, samples), np.linspace(0.54, 0.94, samples)])  # two halves
    s = np.linspace(-1.0, 1.0, profile)
    base = A[:, :, None, :] + (t[None, None, :, None] * L[..., None, None]) * tdir[:, :, None, :]  # [M,4,2K,2]
    off = np.zeros(base.shape[:-1])
    for _ in range(passes):
        S = off[..., None] + s * half[..., None, None]                 # [M,4,2K,P]
        pts = base[..., None, :] + S[..., None] * nrm[:, :, None, None, :]
        flat = pts.reshape(-1, profile, 2).astype(np.float32)  # one row per profile (remap wants < 32767 cols)
        vals = cv2.remap(img, np.ascontiguousarray(flat[..., 0]), np.ascontiguousarray(flat[..., 1]),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(S.shape)
        g = np.clip(np.diff(vals, axis=-1), 0, None)                   # dark inside -> bright outside
        sm = 0.5 * (S[..., 1:] + S[..., :-1])
        wsum = g.sum(-1)
        off = np.where(wsum > 0, (g * sm).sum(-1) / np.maximum(wsum, 1e-12), off)
    w = wsum
    K = samples
    if edge_model == "quadratic":
        # off(t) ≈ a + b t + c t² along each edge (t = 0 at its first corner, 1 at its second)
        X = np.stack([np.ones_like(t), t, t * t], -1)                    # [2K,3]
        XtW = X.T[None, None] * w[:, :, None, :]                           # [M,4,3,2K]
        coef = np.linalg.solve(XtW @ X + 1e-12 * np.eye(3), XtW @ off[..., None])[..., 0]
        a, b, c = coef[..., 0], coef[..., 1], coef[..., 2]
        Ls = np.maximum(L, 1e-9)
        # tangent line of the previous edge (k-1 -> k) at t = 1, and of edge k at t = 0
        c1 = np.roll(B + (a + b + c)[..., None] * nrm, 1, axis=1)
        d1 = np.roll(tdir + ((b + 2 * c) / Ls)[..., None] * nrm, 1, axis=1)
        c2 = A + a[..., None] * nrm
        d2 = tdir + (b / Ls)[..., None] * nrm
    else:
        E = base + off[..., None] * nrm[:, :, None, :]
        # corner k: the half of edge k-1 that ends at k, and the half of edge k that starts at k
        prevE, prevW = np.roll(E, 1, axis=1)[:, :, K:], np.roll(w, 1, axis=1)[:, :, K:]
        nextE, nextW = E[:, :, :K], w[:, :, :K]
        c1, d1 = _fit_lines(prevE, prevW)
        c2, d2 = _fit_lines(nextE, nextW)
    # intersect c1 + a d1 = c2 + b d2
    den = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    r = c2 - c1
    a = (r[..., 0] * d2[..., 1] - r[..., 1] * d2[..., 0]) / np.where(np.abs(den) > 1e-6, den, np.nan)
    out = c1 + a[..., None] * d1
    bad = ~np.all(np.isfinite(out), -1) | (np.linalg.norm(out - C, axis=-1) > max_shift_px)
    out[bad] = C[bad]
    return out


def _detector_parameters(cfg: dict[str, Any]):
    import cv2

    p = cv2.aruco.DetectorParameters()
    method = str(cfg.get("corner_refinement", "edges")).lower()
    if method not in _REFINE:
        from vbm.errors import ConfigError
        raise ConfigError(f"expected one of {sorted(_REFINE)}, got {method!r}", field="detection.corner_refinement")
    p.cornerRefinementMethod = getattr(cv2.aruco, _REFINE[method])
    p.cornerRefinementWinSize = int(cfg.get("corner_refinement_win_size", 5))
    p.cornerRefinementMaxIterations = int(cfg.get("corner_refinement_max_iterations", 50))
    p.cornerRefinementMinAccuracy = float(cfg.get("corner_refinement_min_accuracy", 0.01))
    p.minMarkerPerimeterRate = float(cfg.get("min_marker_perimeter_rate", 0.03))
    return p


class MarkerDetector:
    """Detects every fiducial of a layout in BGR or grey images."""

    def __init__(self, layout: MarkerLayout, cfg: dict[str, Any] | None = None):
        import cv2

        cfg = cfg or {}
        self.layout = layout
        self._edges = str(cfg.get("corner_refinement", "edges")).lower() == "edges"
        self._border_bits = int(cfg.get("marker_border_bits", 1))
        lin = str(cfg.get("linearize", "srgb")).lower()
        if lin not in ("srgb", "none"):
            from vbm.errors import ConfigError
            raise ConfigError(f"expected srgb or none, got {lin!r}", field="detection.linearize")
        self._lut = srgb_to_linear_lut() if lin == "srgb" else None
        self._edge_model = str(cfg.get("edge_model", "quadratic")).lower()
        if self._edge_model not in ("quadratic", "line"):
            from vbm.errors import ConfigError
            raise ConfigError(f"expected quadratic or line, got {self._edge_model!r}", field="detection.edge_model")
        self._edge_samples = int(cfg.get("edge_samples", 24))
        params = _detector_parameters(cfg)
        self._aruco = [(d, cv2.aruco.ArucoDetector(aruco_dictionary(d), params),
                        aruco_dictionary(d).markerSize + 2 * self._border_bits) for d in layout.dictionaries]
        self._boards = []
        for b in layout.boards:
            cp = cv2.aruco.CharucoParameters()
            cp.minMarkers = int(cfg.get("charuco_min_markers", 2))
            cp.tryRefineMarkers = bool(cfg.get("charuco_try_refine_markers", True))
            self._boards.append((b, cv2.aruco.CharucoDetector(b.cv_board(), cp, params), b.corner_world()))

    def detect(self, image: np.ndarray) -> Observations:
        """All layout fiducials visible in ``image`` with their world points."""
        import cv2

        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        img_pts: list[np.ndarray] = []
        world: list[np.ndarray] = []
        groups: list[tuple[str, int, int]] = []
        n_markers = 0
        start = 0
        for dname, det, n_modules in self._aruco:
            corners, ids, _ = det.detectMarkers(gray)
            if ids is None or len(ids) == 0:
                continue
            corners = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
            if self._edges:
                corners = refine_marker_corners(gray, corners, n_modules, samples=self._edge_samples,
                                                lut=self._lut if gray.dtype == np.uint8 else None,
                                                edge_model=self._edge_model)
            for c, i in zip(corners, np.asarray(ids).ravel()):
                key = (dname, int(i))
                if key not in self.layout.markers:
                    continue  # a marker of the dictionary that the layout does not place (or a board's)
                img_pts.append(np.asarray(c, dtype=float).reshape(4, 2))
                world.append(self.layout.markers[key])
                groups.append((f"{dname}:{int(i)}", start, 4))
                start += 4
                n_markers += 1
        for b, det, corner_world in self._boards:
            ch_corners, ch_ids, _mc, m_ids = det.detectBoard(gray)
            if m_ids is not None:
                n_markers += len(np.asarray(m_ids).ravel())
            if ch_ids is None or len(ch_ids) == 0:
                continue
            ids = np.asarray(ch_ids).ravel().astype(np.int64)
            img_pts.append(np.asarray(ch_corners, dtype=float).reshape(-1, 2))
            world.append(corner_world[ids])
            groups.append((b.name, start, len(ids)))
            start += len(ids)
        if img_pts:
            return Observations(np.vstack(img_pts), np.vstack(world), groups, n_markers)
        return Observations(np.zeros((0, 2)), np.zeros((0, 3)), [], n_markers)
