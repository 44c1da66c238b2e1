"""Board corner detection in single images: chessboard (SB, classic + cornerSubPix) and ChArUco."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vbm.calibrate.board import Board
from vbm.errors import ConfigError


@dataclass
class View:
    """The board corners found in one image.

    ``corners`` [n,2] px (float64), ``ids`` [n] index into ``Board.object_points()``;
    ``name`` identifies the image (a path, or ``video.mp4#123`` for a video frame).
    """

    name: str
    corners: np.ndarray
    ids: np.ndarray
    image_size: tuple[int, int]
    sharpness: float = float("nan")
    frame: int | None = None
    detector: str = ""
    key: int = -1        # position among the input images, or the video frame index (pairs stereo views)


@dataclass
class Detections:
    """Result of searching a set of images: the views with a board and the ones without."""

    views: list[View] = field(default_factory=list)
    not_found: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)   # found, but dropped as misdetections
    image_size: tuple[int, int] | None = None
    searched: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]


def _flags(names: list[str], prefix: str = "CALIB_CB_") -> int:
    flags = 0
    for n in names:
        try:
            flags |= int(getattr(cv2, prefix + str(n).upper()))
        except AttributeError:
            raise ConfigError(f"unknown cv2.{prefix}* flag '{n}'", field="detection") from None
    return flags


def to_gray(image: np.ndarray) -> np.ndarray:
    """8-bit greyscale of a BGR/grey image (16-bit images are scaled down)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return img


def _orient_chessboard(corners: np.ndarray, board: Board) -> np.ndarray:
    """Undo mirror-image numberings, then put the first corner towards the image top-left, so left
    and right views of a stereo pair (and views of one camera) number the corners the same way; a
    rectangular chessboard is symmetric under a 180° turn, so the detectors may return either order."""
    c = corners.reshape(board.rows, board.cols, 2)
    # A board is always seen from its printed side, so board x (along a row) × board y (down a
    # column) points into the image (z > 0, image y down). A numbering that gives the opposite
    # sign is a mirror image (the classic detector returns such orders for even×even boards) and
    # no rigid pose can explain it: reverse the rows.
    a = c[0, -1] - c[0, 0]
    b = c[-1, 0] - c[0, 0]
    if a[0] * b[1] - a[1] * b[0] < 0:
        c = c[::-1]
    d = c[-1, -1] - c[0, 0]
    if d[0] + d[1] < 0:
        c = c[::-1, ::-1]
    return c.reshape(-1, 2)


def sharpness(gray: np.ndarray, corners: np.ndarray | None = None) -> float:
    """Variance of the Laplacian inside the board's bounding box (whole image without corners)."""
    if corners is not None and len(corners):
        x0, y0 = np.floor(corners.min(axis=0)).astype(int)
        x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
        h, w = gray.shape[:2]
        roi = gray[max(y0, 0):min(y1 + 1, h), max(x0, 0):min(x1 + 1, w)]
        if roi.size >= 16:
            gray = roi
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


class BoardDetector:
    """Finds one board in images according to the ``detection:`` section of configs/calibrate.yaml."""

    def __init__(self, board: Board, cfg: dict[str, Any]):
        self.board = board
        self.cfg = cfg
        self.detector = str(cfg.get("detector", "auto"))
        if self.detector not in ("auto", "sb", "classic"):
            raise ConfigError(f"expected auto, sb or classic, got '{self.detector}'", field="detection.detector")
        self.sb_flags = _flags(cfg.get("sb_flags", []))
        self.classic_flags = _flags(cfg.get("classic_flags", []))
        w = int(cfg.get("subpix_window", 11))
        self.subpix = ((w, w), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT,
                                          int(cfg.get("subpix_iterations", 30)),
                                          float(cfg.get("subpix_epsilon", 1e-4))))
        self.refine_sb = bool(cfg.get("refine_sb", True))
        self.size_mismatch: dict[str, int] = {}   # image -> corners of a larger board found there
        self._charuco = None
        if board.kind == "charuco":
            self._charuco = cv2.aruco.CharucoDetector(board.charuco_board())
            self.min_charuco = int(cfg.get("charuco_min_corners", 6))

    def detect(self, image: np.ndarray, name: str = "", frame: int | None = None) -> View | None:
        """The board's corners in ``image`` (BGR or grey), or None when it is not found."""
        gray = to_gray(image)
        size = (gray.shape[1], gray.shape[0])
        if self._charuco is not None:
            ch_corners, ch_ids, _, _ = self._charuco.detectBoard(gray)
            if ch_ids is None or len(ch_ids) < self.min_charuco:
                return None
            corners = ch_corners.reshape(-1, 2).astype(np.float64)
            ids = ch_ids.ravel().astype(np.int64)
            return View(name, corners, ids, size, sharpness(gray, corners), frame, "charuco")
        corners, used = None, ""
        if self.detector in ("auto", "sb"):
            # CALIB_CB_LARGER lets SB return the whole board when it is bigger than asked, which
            # tells a wrong --board from a board that is not there (the classic detector would
            # happily return a sub-grid of a larger board).
            ok, c = cv2.findChessboardCornersSB(gray, self.board.pattern_size,
                                                flags=self.sb_flags | cv2.CALIB_CB_LARGER)
            if ok and len(c) != self.board.n_corners:
                self.size_mismatch[name] = len(c)
                return None
            if ok:
                corners, used = c, "sb"
        if corners is None and self.detector in ("auto", "classic"):
            ok, c = cv2.findChessboardCorners(gray, self.board.pattern_size, flags=self.classic_flags)
            if ok and self.detector == "classic":
                # OpenCV's calibration sample exactly: a fixed window (11 → 23×23 px)
                corners, used = cv2.cornerSubPix(gray, c, *self.subpix), "classic"
            elif ok:
                corners, used = self._subpix(gray, c), "classic+subpix"
        elif corners is not None and self.refine_sb:
            corners, used = self._subpix(gray, corners), "sb+subpix"
        if corners is None:
            return None
        corners = _orient_chessboard(corners.reshape(-1, 2).astype(np.float64), self.board)
        return View(name, corners, np.arange(self.board.n_corners), size, sharpness(gray, corners), frame, used)

    def _subpix(self, gray: np.ndarray, c: np.ndarray) -> np.ndarray:
        """cornerSubPix with a search window that stays inside one square: half-width ≤ 0.4 × the
        smallest corner spacing (a wider window latches onto the neighbouring corner)."""
        win, zero, crit = self.subpix
        g = c.reshape(self.board.rows, self.board.cols, 2)
        spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=2).min(),
                      np.linalg.norm(np.diff(g, axis=1), axis=2).min())
        w = int(max(2, min(win[0], np.floor(0.4 * spacing))))
        return cv2.cornerSubPix(gray, np.ascontiguousarray(c, dtype=np.float32).reshape(-1, 1, 2), (w, w), zero, crit)

    def size_hint(self, image: np.ndarray) -> str:
        """A hint when the board is found nowhere: does a neighbouring size match (squares vs corners)?"""
        if self.board.kind != "chessboard":
            return ""
        gray = to_gray(image)
        c, r = self.board.pattern_size
        for cc, rr in [(c - 1, r - 1), (r, c), (c + 1, r + 1), (r - 1, c - 1)]:
            if cc < 2 or rr < 2:
                continue
            ok, _ = cv2.findChessboardCorners(gray, (cc, rr), flags=self.classic_flags)
            if ok:
                return f"; a {cc}x{rr} board is visible in the first image — --board counts inner corners"
        return ""
