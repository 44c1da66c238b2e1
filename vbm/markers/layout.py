"""The marker layout (``markers_layout.yaml``): which fiducials exist and where their corners are.

Format in docs/internals.md: a default ``dictionary``, free ``markers`` (id, size, world corners
TL, TR, BR, BL; ``T_world_marker`` for people) and optional ChArUco ``boards`` (dictionary,
squares along x and y, square and marker sides in m, ``T_world_board`` in OpenCV's CharucoBoard
frame). The world corner coordinates are authoritative. Every field is validated so a bad layout
fails with the file, the field and what was expected.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vbm.errors import ConfigError


@dataclass
class BoardSpec:
    """A ChArUco board placed in the world."""

    dictionary: str
    squares: tuple[int, int]      # squares along x, y (OpenCV's CharucoBoard size)
    square: float                 # m
    marker: float                 # m
    T_world_board: np.ndarray     # 4×4
    legacy: bool = False          # OpenCV < 4.6 layout for boards with an even number of rows
    name: str = ""

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard`` of this board."""
        import cv2

        b = cv2.aruco.CharucoBoard(self.squares, self.square, self.marker, aruco_dictionary(self.dictionary))
        if self.legacy:
            b.setLegacyPattern(True)
        return b

    def corner_world(self) -> np.ndarray:
        """World coordinates [K,3] of the board's chessboard (ChArUco) corners, by ChArUco id."""
        P = np.asarray(self.cv_board().getChessboardCorners(), dtype=float).reshape(-1, 3)
        return P @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]

    def marker_world(self) -> dict[int, np.ndarray]:
        """World corners [4,3] (ArUco order) of the board's own markers, by marker id."""
        b = self.cv_board()
        ids = np.asarray(b.getIds()).ravel()
        out = {}
        for i, obj in zip(ids, b.getObjPoints()):
            P = np.asarray(obj, dtype=float).reshape(4, 3)
            out[int(i)] = P @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]
        return out


@dataclass
class MarkerLayout:
    """Free markers by (dictionary, id) with world corners [4,3], and ChArUco boards."""

    markers: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)
    sizes: dict[tuple[str, int], float] = field(default_factory=dict)
    boards: list[BoardSpec] = field(default_factory=list)
    path: str = ""

    @property
    def dictionaries(self) -> list[str]:
        """Dictionaries of the free markers (each needs its own ArUco detector pass)."""
        return sorted({d for d, _ in self.markers})


def aruco_dictionary(name: str):
    """``cv2.aruco`` predefined dictionary by name (DICT_4X4_50, DICT_APRILTAG_36h11, ...)."""
    import cv2

    code = getattr(cv2.aruco, str(name), None) if str(name).startswith("DICT_") else None
    if not isinstance(code, int):
        known = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise ConfigError(f"expected an OpenCV dictionary name, one of {known}; got {name!r}", field="dictionary")
    return cv2.aruco.getPredefinedDictionary(code)


def _dictionary(name: Any, where: str, path: str):
    try:
        return aruco_dictionary(name)
    except ConfigError as err:
        raise ConfigError(str(err).split(": ", 1)[-1], path=path, field=where) from None


def _matrix(v: Any, shape: tuple[int, ...], where: str, path: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a {'×'.join(map(str, shape))} list of numbers", path=path, field=where) from None
    if a.shape != shape:
        raise ConfigError(f"expected a {'×'.join(map(str, shape))} list of numbers, got shape {a.shape}",
                          path=path, field=where)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"expected finite numbers, got {np.count_nonzero(~np.isfinite(a))} NaN or infinite "
                          f"value(s)", path=path, field=where)
    return a


def _rigid(T: np.ndarray, where: str, path: str) -> np.ndarray:
    R = T[:3, :3]
    if np.linalg.norm(R @ R.T - np.eye(3)) > 1e-6 or np.linalg.det(R) < 0 or \
            not np.allclose(T[3], [0, 0, 0, 1]):
        raise ConfigError("expected a rigid 4×4 transform (orthonormal rotation, last row 0 0 0 1)",
                          path=path, field=where)
    return T


def _positive(v: Any, where: str, path: str) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a positive length in metres, got {v!r}", path=path, field=where) from None
    if not (np.isfinite(x) and x > 0):
        raise ConfigError(f"expected a positive length in metres, got {v!r}", path=path, field=where)
    return x


def _square_corners(T: np.ndarray, size: float) -> np.ndarray:
    """World corners TL, TR, BR, BL of a marker with frame T (x right, y up, z out of the face)."""
    h = size / 2.0
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    return local @ T[:3, :3].T + T[:3, 3]


def parse_layout(data: dict[str, Any], path: str = "markers_layout.yaml") -> MarkerLayout:
    """Validate a layout mapping (as read from YAML) into a :class:`MarkerLayout`."""
    if not isinstance(data, dict):
        raise ConfigError("expected a mapping with 'markers' and/or 'boards'", path=path)
    default_dict = data.get("dictionary", "DICT_4X4_50")
    if "dictionary" in data:
        _dictionary(default_dict, "dictionary", path)
    layout = MarkerLayout(path=path)
    markers = data.get("markers") or []
    if not isinstance(markers, list):
        raise ConfigError("expected a list of markers", path=path, field="markers")
    for k, m in enumerate(markers):
        where = f"markers[{k}]"
        if not isinstance(m, dict):
            raise ConfigError("expected a mapping with id, size, corners", path=path, field=where)
        try:
            mid = int(m["id"])
        except (KeyError, TypeError, ValueError):
            raise ConfigError("expected an integer marker id", path=path, field=f"{where}.id") from None
        dname = str(m.get("dictionary", default_dict))
        d = _dictionary(dname, f"{where}.dictionary" if "dictionary" in m else "dictionary", path)
        n_ids = d.bytesList.shape[0]
        if not 0 <= mid < n_ids:
            raise ConfigError(f"id {mid} is not in {dname} (ids 0..{n_ids - 1})", path=path, field=f"{where}.id")
        if (dname, mid) in layout.markers:
            raise ConfigError(f"marker id {mid} ({dname}) is listed twice", path=path, field=f"{where}.id")
        size = _positive(m["size"], f"{where}.size", path) if "size" in m else None
        if "corners" in m:
            C = _matrix(m["corners"], (4, 3), f"{where}.corners", path)
            sides = np.linalg.norm(C - np.roll(C, -1, axis=0), axis=1)
            if np.min(sides) <= 0:
                raise ConfigError("corners must be four distinct points TL, TR, BR, BL", path=path,
                                  field=f"{where}.corners")
        elif "T_world_marker" in m and size is not None:
            C = _square_corners(_rigid(_matrix(m["T_world_marker"], (4, 4), f"{where}.T_world_marker", path),
                                       f"{where}.T_world_marker", path), size)
        else:
            raise ConfigError("needs 'corners' (4 world points, m) or 'T_world_marker' and 'size'",
                              path=path, field=where)
        layout.markers[(dname, mid)] = C
        layout.sizes[(dname, mid)] = float(size) if size is not None else float(np.mean(
            np.linalg.norm(C - np.roll(C, -1, axis=0), axis=1)))
    boards = data.get("boards") or []
    if not isinstance(boards, list):
        raise ConfigError("expected a list of boards", path=path, field="boards")
    for k, b in enumerate(boards):
        where = f"boards[{k}]"
        if not isinstance(b, dict):
            raise ConfigError("expected a mapping", path=path, field=where)
        kind = b.get("type", "charuco")
        if kind != "charuco":
            raise ConfigError(f"expected type 'charuco', got {kind!r}", path=path, field=f"{where}.type")
        dname = str(b.get("dictionary", default_dict))
        _dictionary(dname, f"{where}.dictionary" if "dictionary" in b else "dictionary", path)
        sq = b.get("squares")
        if not (isinstance(sq, (list, tuple)) and len(sq) == 2 and all(isinstance(v, int) and v >= 2 for v in sq)):
            raise ConfigError(f"expected [squares along x, squares along y], integers ≥ 2, got {sq!r}",
                              path=path, field=f"{where}.squares")
        square = _positive(b.get("square"), f"{where}.square", path)
        marker = _positive(b.get("marker"), f"{where}.marker", path)
        if marker >= square:
            raise ConfigError(f"marker side {marker} m must be smaller than the square side {square} m",
                              path=path, field=f"{where}.marker")
        T = _rigid(_matrix(b.get("T_world_board", np.eye(4).tolist()), (4, 4), f"{where}.T_world_board", path),
                   f"{where}.T_world_board", path)
        spec = BoardSpec(dname, (int(sq[0]), int(sq[1])), square, marker, T, bool(b.get("legacy", False)),
                         name=str(b.get("name", f"board{k}")))
        # a board's markers must not reuse a free marker's id in the same dictionary
        clash = sorted(i for i in spec.marker_world() if (dname, i) in layout.markers)
        if clash:
            raise ConfigError(f"board markers {clash} ({dname}) are also listed as free markers",
                              path=path, field=where)
        for other in layout.boards:
            if other.dictionary == dname and set(other.marker_world()) & set(spec.marker_world()):
                raise ConfigError(f"two boards use the same marker ids of {dname}; detections would be ambiguous",
                                  path=path, field=where)
        layout.boards.append(spec)
    if not layout.markers and not layout.boards:
        raise ConfigError("the layout lists no markers and no boards", path=path, field="markers")
    return layout


def load_layout(path: str | Path) -> MarkerLayout:
    """Read and validate ``markers_layout.yaml``."""
    from vbm.config import load_yaml

    return parse_layout(load_yaml(path), str(path))
