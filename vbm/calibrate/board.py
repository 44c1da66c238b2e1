"""Calibration boards: chessboards and ChArUco boards, their object points, and parsing.

Object points are in the board frame of OpenCV (x along a row of corners, y down the
board, z into it), metres. A chessboard's first inner corner is the origin; a ChArUco
board's corners are those of ``cv2.aruco.CharucoBoard.getChessboardCorners``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vbm.errors import ConfigError, InputError

_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


@dataclass(frozen=True)
class Board:
    """A planar calibration target.

    ``cols`` × ``rows`` are the **inner corners** (for ChArUco: squares − 1 along each side);
    ``square`` and ``marker`` are side lengths in metres.
    """

    kind: str                      # "chessboard" | "charuco"
    cols: int
    rows: int
    square: float
    marker: float | None = None    # ChArUco marker side, m
    dictionary: str | None = None  # ChArUco ArUco dictionary name (cv2.aruco.<name>)
    legacy: bool = False           # ChArUco pattern of OpenCV < 4.6 for even row counts

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows) of inner corners, the ``patternSize`` of ``findChessboardCorners``."""
        return self.cols, self.rows

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> np.ndarray:
        """Board-frame corners [cols*rows, 3] in the order of the detectors' corner ids."""
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        ij = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2).astype(np.float64)
        return np.concatenate([ij * self.square, np.zeros((len(ij), 1))], axis=1)

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` of a ChArUco target."""
        import cv2
        if self.kind != "charuco":
            raise ValueError("not a ChArUco board")
        try:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, str(self.dictionary)))
        except AttributeError:
            raise ConfigError(f"unknown ArUco dictionary '{self.dictionary}' (expected a cv2.aruco name "
                              "such as DICT_4X4_50)", field="dictionary") from None
        board = cv2.aruco.CharucoBoard((self.cols + 1, self.rows + 1), float(self.square),
                                       float(self.marker), dictionary)
        if self.legacy:
            board.setLegacyPattern(True)
        return board

    def describe(self) -> str:
        """A short human label, e.g. ``chessboard 9x6 inner corners, 25 mm squares``."""
        text = f"{self.kind} {self.cols}x{self.rows} inner corners, {self.square * 1e3:g} mm squares"
        if self.kind == "charuco":
            text += f", {self.marker * 1e3:g} mm {self.dictionary} markers"
        return text

    def to_dict(self) -> dict[str, Any]:
        """The ``board:`` entry of camera.yaml's ``calibration:`` block (metres)."""
        d: dict[str, Any] = {"type": self.kind, "inner_corners": [self.cols, self.rows], "square": self.square}
        if self.kind == "charuco":
            d.update(marker=self.marker, dictionary=self.dictionary)
        return d


def parse_length(text: str | float, field: str = "square") -> float:
    """A length with a unit (``25mm``, ``2.5cm``, ``0.025m``; bare numbers are metres) in metres."""
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(mm|cm|m)?\s*", str(text))
        if not m:
            raise ConfigError(f"expected a length such as 25mm, 2.5cm or 0.025m, got '{text}'", field=field)
        value = float(m.group(1)) * _UNITS[m.group(2) or "m"]
    if not value > 0:
        raise ConfigError(f"expected a positive length, got '{text}'", field=field)
    return value


def parse_board_size(text: str, field: str = "board") -> tuple[int, int]:
    """``9x6`` → (9, 6): inner corners along a row, along a column."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×,]\s*(\d+)\s*", str(text))
    if not m:
        raise ConfigError(f"expected inner corners as COLSxROWS such as 9x6, got '{text}'", field=field)
    cols, rows = int(m.group(1)), int(m.group(2))
    return check_corners(cols, rows, field, f"'{text}'")


def check_corners(cols: int, rows: int, field: str = "board", given: str | None = None,
                  path: str | Path | None = None) -> tuple[int, int]:
    """(cols, rows) when both are at least 3 (OpenCV's chessboard finders need more than 2)."""
    if cols < 3 or rows < 3:
        raise ConfigError(f"a board needs at least 3x3 inner corners, got {given or f'{cols}x{rows}'}",
                          path=path, field=field)
    return cols, rows


def make_board(size: str | tuple[int, int], square: str | float, kind: str = "chessboard",
               marker: str | float | None = None, dictionary: str | None = None,
               marker_ratio: float = 0.75, default_dictionary: str = "DICT_4X4_50") -> Board:
    """Build a Board from CLI-style values (``"9x6"``, ``"25mm"``)."""
    cols, rows = parse_board_size(size) if isinstance(size, str) else check_corners(int(size[0]), int(size[1]))
    sq = parse_length(square, "square")
    if kind not in ("chessboard", "charuco"):
        raise ConfigError(f"expected chessboard or charuco, got '{kind}'", field="board-type")
    if kind == "chessboard":
        return Board("chessboard", cols, rows, sq)
    mk = parse_length(marker, "marker") if marker is not None else sq * marker_ratio
    if mk >= sq:
        raise ConfigError(f"the marker ({mk * 1e3:g} mm) must be smaller than the square ({sq * 1e3:g} mm)",
                          field="marker")
    return Board("charuco", cols, rows, sq, mk, dictionary or default_dictionary)


def board_from_dict(d: dict[str, Any], path: str | Path | None = None) -> Board:
    """Read a board description (``board.yaml`` of ``vbm simulate`` or the ``calibration.board`` block).

    Accepts ``type``, ``inner_corners: [c, r]`` or ``squares: [c, r]`` (ChArUco/chessboard squares:
    inner corners = squares − 1), ``square`` (m or with a unit), ``marker``, ``dictionary``.
    """
    if not isinstance(d, dict):
        raise InputError("expected a mapping describing the board", path=path)
    d = dict(d.get("board", d)) if isinstance(d.get("board"), dict) else dict(d)
    kind = str(d.get("type", d.get("kind", "chessboard"))).lower()
    if kind not in ("chessboard", "charuco"):
        raise InputError(f"expected type chessboard or charuco, got '{kind}'", path=path, field="type")
    try:
        if "inner_corners" in d:
            cols, rows = (int(v) for v in d["inner_corners"])
        elif "squares" in d:
            cols, rows = (int(v) - 1 for v in d["squares"])
        elif "cols" in d and "rows" in d:
            cols, rows = int(d["cols"]), int(d["rows"])
        else:
            raise InputError("expected 'inner_corners: [cols, rows]' or 'squares: [cols, rows]'",
                             path=path, field="inner_corners")
    except (TypeError, ValueError):
        raise InputError("expected two integers", path=path, field="inner_corners") from None
    check_corners(cols, rows, "inner_corners" if "inner_corners" in d else "squares" if "squares" in d
                  else "cols", path=path)
    if "square" not in d:
        raise InputError("missing the square side (m)", path=path, field="square")
    square = parse_length(d["square"], "square")
    if kind == "chessboard":
        return Board("chessboard", cols, rows, square)
    marker = parse_length(d.get("marker", square * 0.75), "marker")
    return Board("charuco", cols, rows, square, marker, str(d.get("dictionary", "DICT_4X4_50")),
                 bool(d.get("legacy", False)))
