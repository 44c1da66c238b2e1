"""Board corner detection in single images: chessboard (SB, classic + cornerSubPix) and ChArUco."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vbm.calibrate.board import Board
from vbm.calibrate.lattice import Grown, densify, grid_points, grow
from vbm.calibrate.verify import board_continues, failure_text, geometry_check, grid_shape, verify_grid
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
    lattice_rms: float = float("nan")   # px, RMS of the verification's homography + radial fit of this grid


@dataclass
class Detections:
    """Result of searching a set of images: the views with a board and the ones without."""

    views: list[View] = field(default_factory=list)
    not_found: list[str] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)   # found and verified, dropped by the robust fit
    failed_verification: list[tuple[str, str]] = field(default_factory=list)   # (image, why) grids not verified
    larger: list[tuple[str, tuple[int, int] | None]] = field(default_factory=list)  # a verified larger grid
    detectors: dict[str, int] = field(default_factory=dict)   # views won by each detector
    first_rms: dict[str, float] = field(default_factory=dict)  # per-view RMS of the robust fit's first pass
    rejected_rms: dict[str, float] = field(default_factory=dict)  # ... of the views it dropped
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


def _orient_grid(g: np.ndarray) -> np.ndarray:
    """Undo mirror-image numberings, then put the first corner towards the image top-left, so left
    and right views of a stereo pair (and views of one camera) number the corners the same way; a
    rectangular chessboard is symmetric under a 180° turn, so the detectors may return either order.
    ``g`` is [rows, cols, 2]."""
    c = g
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
    return np.ascontiguousarray(c)


def _orient_chessboard(corners: np.ndarray, board: Board) -> np.ndarray:
    """``_orient_grid`` of a full board's corner list [n, 2] (row-major)."""
    return _orient_grid(corners.reshape(board.rows, board.cols, 2)).reshape(-1, 2)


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


@dataclass
class Outcome:
    """What searching one image gave: the view used (or None) and why.

    ``status``: ``found``, ``not_found`` (no detector returned a grid), ``rejected`` (every grid
    failed verification; ``reason`` says which check), ``larger`` (a verified grid larger than the
    board: the asked size is wrong, or another board is in view). ``grid`` is the (cols, rows)
    of the largest verified grid (any size), ``tried`` each detector's result.
    """

    view: View | None
    status: str
    reason: str = ""
    grid: tuple[int, int] | None = None
    tried: dict[str, str] = field(default_factory=dict)


@dataclass
class _Checked:
    detector: str
    grid: np.ndarray | None   # [r, c, 2] verified (possibly trimmed) corners, or None when rejected
    residual: float
    why: str = ""             # why it was rejected
    raw: np.ndarray | None = None    # the refined grid before verification
    numbered: tuple[np.ndarray, np.ndarray] | None = None   # a grown partial board: (corners [n,2], ids [n])


@dataclass
class _Candidate:
    detector: str
    grid: np.ndarray          # [r, c, 2] verified corners, full resolution
    residual: float


class BoardDetector:
    """Finds one board in images according to the ``detection:`` and ``verification:`` sections of
    configs/calibrate.yaml.

    Chessboards: several detectors are run (on a copy downscaled to ``detect_max_side`` px,
    corners then refined at full resolution), every grid they return is verified
    (``verify.verify_grid``: saddle, alternating colours, smooth lattice), and the verified grid
    with the most corners, then the lowest lattice-fit residual, is kept; the winner is recorded
    in ``View.detector``. With ``partial`` a verified part of the board (running out of the image,
    under a hand) is used too, its corners numbered on the board lattice from its first corner.
    """

    def __init__(self, board: Board, cfg: dict[str, Any], verification: dict[str, Any] | None = None,
                 partial: bool | None = None):
        self.board = board
        self.cfg = cfg
        self.vcfg = dict(verification or {})
        self.detector = str(cfg.get("detector", "auto"))
        if self.detector not in ("auto", "sb", "classic"):
            raise ConfigError(f"expected auto, sb or classic, got '{self.detector}'", field="detection.detector")
        self.sb_flags = _flags(cfg.get("sb_flags", []))
        self.classic_flags = _flags(cfg.get("classic_flags", []))
        self.auto_classic_flags = _flags(cfg.get("auto_classic_flags", cfg.get("classic_flags", [])))
        w = int(cfg.get("subpix_window", 11))
        self.subpix = ((w, w), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT,
                                          int(cfg.get("subpix_iterations", 30)),
                                          float(cfg.get("subpix_epsilon", 1e-4))))
        self.refine_sb = bool(cfg.get("refine_sb", True))
        self.partial = bool(cfg.get("partial", True)) if partial is None else bool(partial)
        self.partial_fraction = float(cfg.get("partial_min_fraction", 0.3))
        self.max_side = int(cfg.get("detect_max_side", 1000))
        self.full_retry = bool(cfg.get("full_resolution_retry", True))
        self.early_stop = bool(cfg.get("classic_first", True))
        self.seed_scales = [float(x) for x in cfg.get("seed_scales", [1.0, 0.5])]
        self.seed_min_side = int(cfg.get("seed_min_side", 400))
        self.verify = bool(self.vcfg.get("enabled", True))
        self._charuco = None
        if board.kind == "charuco":
            self._charuco = cv2.aruco.CharucoDetector(board.charuco_board())
            self.min_charuco = int(cfg.get("charuco_min_corners", 6))

    # ----------------------------------------------------------------------------------------
    def detect(self, image: np.ndarray, name: str = "", frame: int | None = None) -> View | None:
        """The board's corners in ``image`` (BGR or grey), or None when it is not found."""
        return self.search(image, name, frame).view

    def search(self, image: np.ndarray, name: str = "", frame: int | None = None) -> Outcome:
        """Search ``image`` for the board: every detector, every grid verified; see the class docstring."""
        gray = to_gray(image)
        size = (gray.shape[1], gray.shape[0])
        if self._charuco is not None:
            ch_corners, ch_ids, _, _ = self._charuco.detectBoard(gray)
            if ch_ids is None or len(ch_ids) < self.min_charuco:
                return Outcome(None, "not_found", tried={"charuco": "none"})
            corners = ch_corners.reshape(-1, 2).astype(np.float64)
            ids = ch_ids.ravel().astype(np.int64)
            view = View(name, corners, ids, size, sharpness(gray, corners), frame, "charuco")
            return Outcome(view, "found", tried={"charuco": f"{len(ids)} corners"})
        if self.detector == "classic":
            return self._classic_sample(gray, name, frame)
        scale = min(1.0, self.max_side / float(max(size)))
        tried: dict[str, str] = {}
        small = gray if scale >= 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        verified: list[_Checked] = []
        if self.detector == "auto":
            for det, g in self._classic_grids(small, scale, tried):
                g = self._refine(gray, g, det)
                verified.append(self._verified(gray, g, det, tried))
                vg = verified[-1].grid
                if self.early_stop and vg is not None and vg.shape == g.shape:
                    # The classic detector returns the asked size only; its full, verified grid is
                    # the board unless the chessboard goes on beyond it (a larger board than asked):
                    # then, and whenever classic fails, the SB detectors cross-check.
                    beyond = board_continues(gray, vg, self.vcfg)
                    if not beyond:
                        out = self._choose(gray, verified, tried, name, frame)
                        tried[det] += "; the pattern ends at the grid: SB not needed"
                        return out
                    tried[det] += f"; the pattern goes on beyond the grid ({', '.join(beyond)}): cross-checked with SB"
        raw = self._sb_grids(small, scale, tried)
        for det, g in raw:
            verified.append(self._verified(gray, self._refine(gray, g, det), det, tried))
        if self.partial and not self._whole(verified):
            self._grow_partial(gray, small, scale, verified, tried)
        # a grid at this scale: the board is not too small for it
        seen = any(v != "none" for k, v in tried.items() if k.startswith("sb3x3") or "@0" in k)
        if not raw and not seen and not any(ck.grid is not None for ck in verified) and scale < 1.0 \
                and self.full_retry:
            # a small board may only be found at full resolution
            raw = self._sb_grids(gray, 1.0, tried, suffix="@full")
            if self.detector == "auto":
                raw += self._classic_grids(gray, 1.0, tried, suffix="@full")
            for det, g in raw:
                verified.append(self._verified(gray, self._refine(gray, g, det), det, tried))
            if raw and self.partial and not self._whole(verified):
                self._grow_partial(gray, gray, 1.0, verified, tried, seed_search=False)
        if not verified:
            return Outcome(None, "not_found", tried=tried)
        return self._choose(gray, verified, tried, name, frame)

    # ----------------------------------------------------------------------------------------
    def _whole(self, verified: list[_Checked]) -> bool:
        """Has a detector given the whole board, verified?"""
        return any(ck.grid is not None and ck.numbered is None and ck.grid.shape[0] * ck.grid.shape[1]
                   == self.board.n_corners for ck in verified)

    def _grow_partial(self, gray: np.ndarray, small: np.ndarray, scale: float, verified: list[_Checked],
                      tried: dict[str, str], seed_search: bool = True) -> None:
        """A partial board grown (``lattice.grow``) from a seed, appended to ``verified``. Seeds, in
        turn until one grows: the verified grids (largest first); rejected grids that are a
        sub-lattice of the board (every other corner, the diagonal lattice), filled in
        (``lattice.densify``); with ``seed_search``, SB asked for a small sub-board (3×3, allowed to
        grow) on the search copy and on smaller ones (``detection.seed_scales``)."""
        refine = self._refiner(gray)
        Seed = tuple[str, np.ndarray, np.ndarray, "_Checked | None"]     # (detector, ij, corners, its grid)

        def filled(ck: _Checked) -> list[Seed]:
            if ck.grid is None and ck.raw is not None and min(ck.raw.shape[:2]) >= 2:
                d = densify(gray, ck.raw, refine, self.vcfg)
                if d is not None:
                    tried[ck.detector] += f"; a sub-lattice ({d[2]}): filled in to {len(d[0])} corners"
                    return [(ck.detector + "+filled", d[0], d[1], None)]
            return []

        def grown(seeds: list[Seed]) -> bool:
            # the largest seed first; a verified grid whose corners fail the growth's per-corner
            # checks, or beyond which the pattern goes on past the board's size, is not this board
            for det, ij, pts, ck in sorted(seeds, key=lambda t: -len(t[1])):
                why: list[str] = []
                gr = grow(gray, ij, pts, self.board.pattern_size, refine, self.vcfg, why)
                if gr is None:
                    tried[det + "+grown"] = f"refused ({'; '.join(why) or 'no lattice fit'})"
                    if ck is not None:
                        ck.grid, ck.residual = None, float("inf")
                        ck.why = f"{det}: not grown ({'; '.join(why) or 'no lattice fit'})"
                    continue
                tried[det + "+grown"] = f"{len(gr.ij)} corners ({gr.added:+d} to the seed's {len(ij)})"
                if gr.added > 0 or ck is None:
                    verified.append(_Checked(det + "+grown", gr.corners, gr.residual, numbered=self._number(gr)))
                elif not any(v is ck for v in verified):
                    verified.append(ck)
                return True
            return False

        if grown([(ck.detector, *grid_points(ck.grid), ck) for ck in verified
                  if ck.grid is not None and ck.numbered is None and self._fit_board(ck.grid) is not None]):
            return
        if grown([sd for ck in verified for sd in filled(ck)]) or not seed_search:
            return
        # SB asked for a small sub-board on the search copy and on smaller copies: on large squares
        # SB often returns a sub-lattice or a scrambled grid, on a copy of half the size the board's
        # own lattice (dome_board views with a hand)
        for rel in self.seed_scales:
            img = small if rel >= 1.0 else cv2.resize(small, None, fx=rel, fy=rel, interpolation=cv2.INTER_AREA)
            if rel < 1.0 and max(img.shape) < self.seed_min_side:
                break
            for pat in ((3, 3), self._min_pattern()) if rel < 1.0 else ((3, 3),):
                name = f"sb{pat[0]}x{pat[1]}" + ("" if rel >= 1.0 else f"@{rel:g}")
                ok, c = cv2.findChessboardCornersSB(img, pat, flags=self.sb_flags | cv2.CALIB_CB_LARGER)
                shape = grid_shape(c) if ok and c is not None else None
                tried[name] = "none" if shape is None else f"{shape[0]}x{shape[1]}"
                if shape is None:
                    continue
                g = self._refine(gray, self._up(c, scale * rel).reshape(shape[1], shape[0], 2), name)
                ck = self._verified(gray, g, name, tried)
                if ck.grid is not None and self._fit_board(ck.grid) is not None:
                    seeds = [(name, *grid_points(ck.grid), ck)]
                else:
                    seeds = filled(ck if ck.grid is None else _Checked(name, None, float("inf"), raw=g))
                if grown(seeds):
                    return

    def _number(self, gr: Grown) -> tuple[np.ndarray, np.ndarray]:
        """(corners, board ids) of a grown partial board, oriented as ``_orient_grid`` orients a
        rectangular grid: rows along the board's longer side when they must be, no mirror image,
        the first corner towards the image top-left."""
        cols, rows = self.board.pattern_size
        ij = gr.ij.copy()
        if np.ptp(ij[:, 1]) + 1 > cols or np.ptp(ij[:, 0]) + 1 > rows:
            ij = ij[:, ::-1].copy()
        ni, nj = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
        full = np.full((ni, nj, 2), np.nan)
        full[ij[:, 0], ij[:, 1]] = gr.corners

        def mean_step(axis: int) -> np.ndarray:
            d = np.diff(full, axis=axis).reshape(-1, 2)
            d = d[np.all(np.isfinite(d), axis=1)]
            return d.mean(axis=0) if len(d) else np.zeros(2)
        a, b = mean_step(1), mean_step(0)
        if a[0] * b[1] - a[1] * b[0] < 0:          # mirror image: reverse the rows
            ij[:, 0] = ni - 1 - ij[:, 0]
            b = -b
        d = a * (nj - 1) + b * (ni - 1)
        if d[0] + d[1] < 0:                         # first corner towards the image top-left
            ij = np.column_stack([ni - 1 - ij[:, 0], nj - 1 - ij[:, 1]])
        order = np.lexsort((ij[:, 1], ij[:, 0]))
        return gr.corners[order], (ij[order, 0] * cols + ij[order, 1]).astype(np.int64)

    def _refiner(self, gray: np.ndarray):
        """cornerSubPix of points [n,2] whose corner spacing [n] (px) is known: the window's
        half-width ≤ 0.4 × the smallest spacing, as ``_subpix``."""
        win, zero, crit = self.subpix
        h_, w_ = gray.shape[:2]

        def refine(pts: np.ndarray, spacing: np.ndarray) -> np.ndarray:
            w = int(max(2, min(win[0], np.floor(0.4 * float(np.min(spacing))))))
            p = np.clip(np.asarray(pts, dtype=np.float64).reshape(-1, 2), 0.0, [w_ - 1.0, h_ - 1.0])
            q = cv2.cornerSubPix(gray, np.ascontiguousarray(p, dtype=np.float32).reshape(-1, 1, 2), (w, w), zero, crit)
            return q.reshape(-1, 2).astype(np.float64)
        return refine

    # ----------------------------------------------------------------------------------------
    def _min_pattern(self) -> tuple[int, int]:
        c, r = self.board.pattern_size
        if not self.partial:
            return c, r
        f = self.partial_fraction ** 0.5
        return max(3, int(np.ceil(f * c))), max(3, int(np.ceil(f * r)))

    @staticmethod
    def _up(c: np.ndarray, scale: float) -> np.ndarray:
        """Corners found on the copy downscaled by ``scale`` in full-resolution px (pixel centres:
        x_full = (x_small + ½)/s − ½)."""
        c = c.reshape(-1, 2).astype(np.float64)
        return (c + 0.5) / scale - 0.5 if scale < 1.0 else c

    def _sb_grids(self, small: np.ndarray, scale: float, tried: dict[str, str],
                  suffix: str = "") -> list[tuple[str, np.ndarray]]:
        """Unverified SB grids [r, c, 2] (full-resolution px, before refinement) of ``small`` (the
        image downscaled by ``scale``)."""
        out: list[tuple[str, np.ndarray]] = []
        cols, rows = self.board.pattern_size
        # SB allowed to grow past the minimum: the whole board, a part of it, or more than it
        # (hallucinated rows along a plate's edge, or a larger board than asked)
        ok, c = cv2.findChessboardCornersSB(small, self._min_pattern(), flags=self.sb_flags | cv2.CALIB_CB_LARGER)
        larger_full = False
        if ok and c is not None:
            shape = grid_shape(c)
            if shape is not None:
                out.append(("sb+larger" + suffix, self._up(c, scale).reshape(shape[1], shape[0], 2)))
                larger_full = shape in ((cols, rows), (rows, cols))
                tried["sb+larger" + suffix] = f"{shape[0]}x{shape[1]}"
        else:
            tried["sb+larger" + suffix] = "none"
        if not larger_full:
            # SB at the asked size exactly (the same call as above when that found just the board)
            ok, c = cv2.findChessboardCornersSB(small, (cols, rows), flags=self.sb_flags)
            tried["sb" + suffix] = "found" if ok else "none"
            if ok:
                out.append(("sb" + suffix, self._up(c, scale).reshape(rows, cols, 2)))
        return out

    def _classic_grids(self, small: np.ndarray, scale: float, tried: dict[str, str],
                       suffix: str = "") -> list[tuple[str, np.ndarray]]:
        """The classic detector's grid at the asked size (none or one), as ``_sb_grids``."""
        cols, rows = self.board.pattern_size
        ok, c = cv2.findChessboardCorners(small, (cols, rows), flags=self.auto_classic_flags)
        tried["classic" + suffix] = "found" if ok else "none"
        if not ok:
            return []
        # the classic corners are whole-pixel: refine them on the copy they were found in
        # first, so that the full-resolution refinement starts within its window
        c = self._subpix(small, c.reshape(-1, 2), (rows, cols)) if scale < 1.0 else c
        return [("classic" + suffix, self._up(c, scale).reshape(rows, cols, 2))]

    def _fit_board(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(corners [n,2], board ids [n]) of a verified grid that fits the board (transposed if need
        be), numbered on the board lattice from its first corner; None when it is larger than the board."""
        cols, rows = self.board.pattern_size
        for cand in (g, g.transpose(1, 0, 2)):
            r, c = cand.shape[:2]
            if c <= cols and r <= rows and ((r, c) == (rows, cols) or self.partial):
                o = _orient_grid(cand)          # reverses rows and/or columns: the shape stays
                jj, ii = np.meshgrid(np.arange(c), np.arange(r))
                return o.reshape(-1, 2), (ii * cols + jj).ravel().astype(np.int64)
        return None

    def _verified(self, gray: np.ndarray, g: np.ndarray, det: str, tried: dict[str, str]) -> _Checked:
        """The verification of a refined grid ``g`` of detector ``det`` (noted in ``tried[det]``)."""
        if not self.verify:
            return _Checked(det, g, geometry_check(g, (gray.shape[1], gray.shape[0]), self.vcfg)[1])
        chk = verify_grid(gray, g, self.vcfg)
        if chk.grid is None:
            tried[det] += f": rejected ({chk.reason}; failed {failure_text(chk.failed)})"
            return _Checked(det, None, float("inf"), f"{det}: {chk.reason} (failed {failure_text(chk.failed)})", raw=g)
        if chk.grid.shape != g.shape:
            tried[det] += f": trimmed to {chk.grid.shape[1]}x{chk.grid.shape[0]}"
        return _Checked(det, chk.grid, chk.residual)

    def _choose(self, gray: np.ndarray, verified: list[_Checked], tried: dict[str, str], name: str,
                frame: int | None) -> Outcome:
        """The outcome of one image from its verified detector grids."""
        size = (gray.shape[1], gray.shape[0])
        cands: list[_Candidate] = []
        reasons: list[str] = []
        largest: tuple[int, int] | None = None
        min_corners = max(9, int(np.ceil(self.partial_fraction * self.board.n_corners))) if self.partial \
            else self.board.n_corners
        grown: list[_Checked] = []
        for ck in verified:
            det, vg, res = ck.detector, ck.grid, ck.residual
            if vg is None:
                reasons.append(ck.why)
                continue
            if ck.numbered is not None:
                if len(ck.numbered[1]) >= min_corners:
                    tried[det] += f": verified, residual {res:.3f} px"
                    grown.append(ck)
                else:
                    reasons.append(f"{det}: only {len(ck.numbered[1])} verified corners")
                continue
            shape = (vg.shape[1], vg.shape[0])
            if largest is None or shape[0] * shape[1] > largest[0] * largest[1]:
                largest = shape
            if vg.shape[0] * vg.shape[1] < min_corners:
                reasons.append(f"{det}: only {vg.shape[0] * vg.shape[1]} verified corners")
                continue
            tried[det] += f": verified, residual {res:.3f} px"
            cands.append(_Candidate(det, vg, res))
        fitting = [(cd, self._fit_board(cd.grid)) for cd in cands]
        bigger = [cd for cd, f in fitting if f is None]
        fitting = [(cd, f) for cd, f in fitting if f is not None]
        fitting += [(_Candidate(ck.detector, ck.grid, ck.residual), ck.numbered) for ck in grown]
        if bigger and fitting:
            # Rows grown along a plate's edge or over tape are off the lattice by a fraction of a
            # square: the larger grid's lattice fit is much worse than that of the board-sized grid
            # another detector verified. A truly larger board fits as well as its sub-grid.
            best = min(cd.residual for cd, _ in fitting)
            ratio = float(self.vcfg.get("larger_residual_ratio", 3.0))
            floor = float(self.vcfg.get("larger_residual_floor_px", 0.1))
            for cd in bigger:
                if cd.residual > ratio * max(best, floor / ratio):
                    tried[cd.detector] += f"; ignored: lattice residual {cd.residual:.3f} px > {ratio:g} × {best:.3f} px"
            bigger = [cd for cd in bigger if cd.residual <= ratio * max(best, floor / ratio)]
            largest = max(((cd.grid.shape[1], cd.grid.shape[0]) for cd, _ in fitting if cd.grid.ndim == 3),
                          key=lambda t: t[0] * t[1], default=largest) if not bigger else largest
        if bigger:
            # a verified grid larger than the board: its corners would be numbered arbitrarily
            g = max(bigger, key=lambda cd: cd.grid.size).grid
            return Outcome(None, "larger", f"a verified {g.shape[1]}x{g.shape[0]} grid", largest, tried)
        if not fitting:
            return Outcome(None, "rejected", "; ".join(reasons), largest, tried)
        # most corners first (the whole board beats a part of it), then the lowest residual
        cd, (corners, ids) = min(fitting, key=lambda t: (-len(t[1][1]), t[0].residual))
        view = View(name, corners, ids, size, sharpness(gray, corners), frame, cd.detector,
                    lattice_rms=float(cd.residual))
        return Outcome(view, "found", grid=largest, tried=tried)

    def _refine(self, gray: np.ndarray, g: np.ndarray, det: str) -> np.ndarray:
        """cornerSubPix at full resolution (window kept inside one square); SB's own corners are
        kept as they are with ``refine_sb: false`` when they were found at full resolution."""
        r, c = g.shape[:2]
        if det.startswith("sb") and not self.refine_sb and (det.endswith("@full") or self.max_side >= max(gray.shape)):
            return g
        return self._subpix(gray, g.reshape(-1, 2), (r, c)).reshape(r, c, 2).astype(np.float64)

    def _classic_sample(self, gray: np.ndarray, name: str, frame: int | None) -> Outcome:
        """OpenCV's calibration sample exactly: the classic detector at full resolution and a fixed
        cornerSubPix window (11 → 23×23 px). Not verified: this mode reproduces the sample, whose
        window latches onto neighbouring corners on small squares (the verification would drop them)."""
        size = (gray.shape[1], gray.shape[0])
        ok, c = cv2.findChessboardCorners(gray, self.board.pattern_size, flags=self.classic_flags)
        if not ok:
            return Outcome(None, "not_found", tried={"classic": "none"})
        c = cv2.cornerSubPix(gray, c, *self.subpix).reshape(self.board.rows, self.board.cols, 2).astype(np.float64)
        corners = _orient_grid(c).reshape(-1, 2)
        view = View(name, corners, np.arange(self.board.n_corners), size, sharpness(gray, corners), frame, "classic")
        return Outcome(view, "found", grid=self.board.pattern_size, tried={"classic": "found"})

    def _subpix(self, gray: np.ndarray, c: np.ndarray, shape: tuple[int, int] | None = None) -> np.ndarray:
        """cornerSubPix with a search window that stays inside one square: half-width ≤ 0.4 × the
        smallest corner spacing (a wider window latches onto the neighbouring corner)."""
        win, zero, crit = self.subpix
        r, cc = shape or (self.board.rows, self.board.cols)
        g = c.reshape(r, cc, 2)
        d = [np.linalg.norm(np.diff(g, axis=a), axis=2).min() for a in (0, 1) if g.shape[a] > 1]
        spacing = min(d) if d else 2 * win[0]
        w = int(max(2, min(win[0], np.floor(0.4 * spacing))))
        # a corner scaled up from the downscaled copy may land just outside the image, which
        # cornerSubPix refuses: start it on the border (verification then trims it off)
        h_, w_ = gray.shape[:2]
        p = np.clip(np.asarray(c, dtype=np.float64).reshape(-1, 2), 0.0, [w_ - 1.0, h_ - 1.0])
        return cv2.cornerSubPix(gray, np.ascontiguousarray(p, dtype=np.float32).reshape(-1, 1, 2), (w, w), zero, crit)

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
