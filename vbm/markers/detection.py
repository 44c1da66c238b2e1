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
           "contour": "CORNER_REFINE_CONTOUR", "apriltag": "CORNER_REFINE_APRILTAG"}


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


def _detector_parameters(cfg: dict[str, Any]):
    import cv2

    p = cv2.aruco.DetectorParameters()
    method = str(cfg.get("corner_refinement", "subpix")).lower()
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
        params = _detector_parameters(cfg)
        self._aruco = [(d, cv2.aruco.ArucoDetector(aruco_dictionary(d), params)) for d in layout.dictionaries]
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
        for dname, det in self._aruco:
            corners, ids, _ = det.detectMarkers(gray)
            if ids is None:
                continue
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
