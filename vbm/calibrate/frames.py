"""Calibration inputs: image files, folders, globs and videos → board detections.

From a video, a well-spread subset of frames is chosen automatically: the board's position
in the image, its apparent size (distance) and tilt should vary, and blurred frames are
dropped (variance of the Laplacian), so that the fit sees the whole field and all depths.
"""
from __future__ import annotations

import glob as globmod
import re
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np

from vbm.calibrate.board import Board
from vbm.calibrate.detection import Detections, Outcome, View
from vbm.calibrate.search import Result, detector_for, read_image, search_all
from vbm.errors import DataError, InputError

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm", ".wmv"}


def expand_inputs(inputs: Iterable[str | Path]) -> list[tuple[str, Path]]:
    """(kind, path) pairs, kind ``image`` or ``video``: folders give their images sorted by name,
    globs are expanded; raises InputError for a path that matches nothing."""
    out: list[tuple[str, Path]] = []
    from vbm.io.video import is_bag
    for item in inputs:
        text = str(item)
        p = Path(text)
        if is_bag(p):   # a ROS 1 / ROS 2 bag: its image topic is read like a video
            out.append(("video", p))
        elif p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTS)
            if not files:
                vids = sorted(f for f in p.iterdir() if f.suffix.lower() in VIDEO_EXTS)
                if not vids:
                    raise InputError("no images (.png, .jpg, ...) or videos in this folder", path=p)
                out.extend(("video", f) for f in vids)
            out.extend(("image", f) for f in files)
        elif p.is_file():
            out.append(("video" if p.suffix.lower() in VIDEO_EXTS else "image", p))
        elif any(ch in text for ch in "*?["):
            files = sorted(Path(f) for f in globmod.glob(text) if Path(f).is_file())
            if not files:
                raise InputError("this pattern matches no files", path=text)
            out.extend(("video" if f.suffix.lower() in VIDEO_EXTS else "image", f) for f in files)
        else:
            raise InputError("file not found", path=text)
    return out


def _video_frames(path: Path, max_candidates: int, topic: str | None = None) -> Iterable[tuple[int, np.ndarray]]:
    """Up to ``max_candidates`` evenly spaced (index, BGR image) frames of a video or a bag's ``topic``."""
    from vbm.io.video import FrameReader

    n = FrameReader(path, topic=topic).frame_count or 0
    stride = max(1, int(np.ceil(n / max_candidates))) if n > 0 else 1
    for fr in FrameReader(path, stride=stride, topic=topic):
        yield fr.index, fr.image


def _board_features(view: View, board: Board) -> np.ndarray:
    """[x, y, log area, tilt_x, tilt_y] of a view: board centre as image fractions, the log of the
    hull area as a fraction of the image (a distance proxy), and two tilt angles from the
    homography with a guessed focal length (max(w, h)); enough to spread the choice."""
    w, h = view.image_size
    c = view.corners
    centre = c.mean(axis=0) / np.array([w, h])
    hull = cv2.convexHull(c.astype(np.float32))
    area = max(float(cv2.contourArea(hull)) / (w * h), 1e-6)
    obj = board.object_points()[view.ids][:, :2]
    tilt = np.zeros(2)
    H, _ = cv2.findHomography(obj, c, 0)
    if H is not None:
        f = float(max(w, h))
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
        M = np.linalg.solve(K, H)
        r1, r2 = M[:, 0], M[:, 1]
        n = np.cross(r1 / np.linalg.norm(r1), r2 / np.linalg.norm(r2))
        n /= np.linalg.norm(n) * np.sign(n[2] if n[2] != 0 else 1.0)
        tilt = np.array([np.arctan2(n[0], n[2]), np.arctan2(n[1], n[2])])
    return np.array([centre[0], centre[1], np.log(area), tilt[0], tilt[1]])


def select_spread(views: list[View], board: Board, max_frames: int, weights: dict[str, float],
                  min_sharpness_ratio: float) -> tuple[list[View], list[str]]:
    """Greedy farthest-point choice of up to ``max_frames`` views in the weighted feature space,
    after dropping blurred views; returns the views (in frame order) and notes on what was dropped."""
    notes: list[str] = []
    if not views:
        return [], notes
    sharp = np.array([v.sharpness for v in views])
    keep = sharp >= min_sharpness_ratio * np.nanmedian(sharp)
    if keep.sum() < min(len(views), 3):
        keep[:] = True
    dropped = int((~keep).sum())
    if dropped:
        notes.append(f"{dropped} blurred frame(s) dropped (variance of Laplacian < "
                     f"{min_sharpness_ratio:g} × median)")
    cand = [v for v, k in zip(views, keep) if k]
    if len(cand) <= max_frames:
        return cand, notes
    wv = np.array([weights.get(k, 1.0) for k in ("x", "y", "log_area", "tilt_x", "tilt_y")])
    F = np.stack([_board_features(v, board) for v in cand]) * wv
    s = np.array([v.sharpness for v in cand])
    chosen = [int(np.argmax(s))]                         # start from the sharpest
    d = np.linalg.norm(F - F[chosen[0]], axis=1)
    while len(chosen) < max_frames:
        i = int(np.argmax(d))
        if d[i] <= 0:
            break
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(F - F[i], axis=1))
    chosen.sort()
    notes.append(f"{len(chosen)} of {len(cand)} frames with the board chosen for spread "
                 "(position, size, tilt, sharpness)")
    return [cand[i] for i in chosen], notes


def _same_size(a: tuple[int, int], b: tuple[int, int]) -> bool:
    return tuple(a) == tuple(b)


def detect_inputs(inputs: Iterable[str | Path], board: Board, cfg: dict[str, Any],
                  progress: Callable[[int, int], None] | None = None, select: bool = True,
                  partial: bool | None = None) -> Detections:
    """Search every input for the board; videos contribute a spread subset of their frames
    (all searched frames with the board when ``select`` is False, as for stereo pairing).

    Images are searched in ``detection.workers`` processes. Unreadable images are listed (not
    fatal). Raises InputError when no input could be read at all or images differ in size, and
    DataError when no view has the board: "wrong board size" only when a verified grid of another
    size is in most views and the asked size in none; "every detection rejected" (with the checks
    that failed) when grids were found but none passed verification.
    """
    det_cfg = dict(cfg.get("detection", {}))
    ver_cfg = dict(cfg.get("verification", {}))
    vid_cfg = cfg.get("video", {})
    workers = int(det_cfg.get("workers", 2))
    if partial is None:
        partial = bool(det_cfg.get("partial", True))
    items = expand_inputs(inputs)
    out = Detections()
    first_image: str | None = None
    outcomes: list[tuple[str, Outcome]] = []

    def _size_check(name: str, size: tuple[int, int]) -> None:
        if out.image_size is None:
            out.image_size = size
        elif not _same_size(size, out.image_size):
            raise InputError(f"image size {size[0]}x{size[1]} differs from the first "
                             f"image's {out.image_size[0]}x{out.image_size[1]}; calibrate one camera at a time",
                             path=name)

    def _take(name: str, res: Result, key: int, bucket: list[View]) -> None:
        nonlocal first_image
        size, oc = res
        out.searched += 1
        if oc is None:
            out.unreadable.append(name)
            return
        if first_image is None:
            first_image = name
        _size_check(name, size)
        outcomes.append((name, oc))
        if oc.status == "found":
            oc.view.key = key
            bucket.append(oc.view)
        elif oc.status == "not_found":
            out.not_found.append(name)
        elif oc.status == "larger":
            out.larger.append((name, oc.grid))
        else:
            out.failed_verification.append((name, oc.reason))

    images = [(i, p) for i, (kind, p) in enumerate(items) if kind == "image"]
    n_items = len(items)
    done = 0
    if images:
        tasks = [(str(p), str(p), None) for _, p in images]
        for n, ((_, p), res) in enumerate(zip(images, search_all(tasks, board, det_cfg, ver_cfg, partial, workers,
                                                                 n_tasks=len(tasks)))):
            _take(str(p), res, n, out.views)
            done += 1
            if progress:
                progress(done, n_items)
    for kind, path in items:
        if kind != "video":
            continue
        vviews: list[View] = []
        frames = ((img, f"{path}#{idx}", idx) for idx, img in _video_frames(path, int(vid_cfg.get("candidate_frames", 150)),
                                                                     vid_cfg.get("topic")))
        # the frame index is the pairing key of stereo video views
        for (_, name, idx), res in _zip_tasks(frames, board, det_cfg, ver_cfg, partial, workers):
            _take(name, res, idx, vviews)
        if select:
            chosen, notes = select_spread(vviews, board, int(vid_cfg.get("max_frames", 30)),
                                          dict(vid_cfg.get("weights", {})),
                                          float(vid_cfg.get("min_sharpness_ratio", 0.5)))
            out.views.extend(chosen)
            out.notes.extend(f"{path}: {n}" for n in notes)
        else:
            out.views.extend(vviews)
        done += 1
        if progress:
            progress(done, n_items)
    if first_image is None:
        raise InputError(f"none of the {len(out.unreadable)} input image(s) could be read "
                         "(not an image, or damaged)", path=out.unreadable[0] if out.unreadable else None)
    out.detectors = dict(Counter(v.detector for v in out.views))
    _check_board_size(out, outcomes, board, first_image, cfg)
    return out


def _zip_tasks(frames, board, det_cfg, ver_cfg, partial, workers):
    """(task, result) pairs of a frame generator, searched in the worker pool in order."""
    buf: list = []

    def tasks():
        for t in frames:
            buf.append(t)
            yield t

    for res in search_all(tasks(), board, det_cfg, ver_cfg, partial, workers):
        yield buf.pop(0), res


def _size_text(s: tuple[int, int]) -> str:
    return f"{s[0]}x{s[1]}"


def _check_board_size(out: Detections, outcomes: list[tuple[str, Outcome]], board: Board, first: str,
                      cfg: dict[str, Any]) -> None:
    """The errors of a search that found nothing usable, and the note on larger grids."""
    asked = {board.pattern_size, board.pattern_size[::-1]}
    full = sum(1 for v in out.views if len(v.ids) == board.n_corners)
    verified = [oc.grid for _, oc in outcomes if oc.grid is not None]
    other = Counter(tuple(sorted(g, reverse=True)) for g in verified if tuple(g) not in asked)
    if board.kind == "chessboard" and full == 0 and other:
        size, n = other.most_common(1)[0]
        if n > 0.5 * len(outcomes):
            raise DataError(f"wrong board size: a verified {_size_text(size)} grid of inner corners is in {n} of "
                            f"{len(outcomes)} image(s) and the {board.cols}x{board.rows} board in none; --board counts "
                            f"inner corners (squares − 1 along each side): try --board {_size_text(size)}",
                            field="board")
    if out.larger:
        sizes = sorted({_size_text(g) for _, g in out.larger if g is not None})
        out.notes.append(f"a verified grid larger than {board.cols}x{board.rows} ({', '.join(sizes)}) in "
                         f"{len(out.larger)} image(s), not used: " + ", ".join(n for n, _ in out.larger))
    if out.views:
        return
    searched = len(outcomes)
    where = first if searched == 1 else f"{searched} images ({first}, ...)"
    if out.failed_verification or out.larger:
        reasons = Counter()
        for _, r in out.failed_verification:
            for part in r.split("; "):
                m = re.search(r"failed ([a-z ,0-9]+)\)", part)
                if m:
                    for kv in m.group(1).split(", "):
                        k, _, v = kv.partition(" ")
                        if v.isdigit():
                            reasons[k] += int(v)
                elif "only" in part:
                    reasons["too few corners"] += 1
        why = ", ".join(f"{k} ({v})" for k, v in reasons.most_common()) or "verification"
        extra = f"; {len(out.larger)} showed a larger verified grid" if out.larger else ""
        raise DataError(f"every detection was rejected: the grids found in {len(out.failed_verification)} of "
                        f"{searched} image(s) failed verification (corners failing: {why}){extra} — no grid is a "
                        f"plausible view of the {board.describe()}", field="board",
                        path=first if searched == 1 else None)
    hint = ""
    img = read_image(Path(first)) if "#" not in first else None
    if img is not None:
        hint = detector_for(board, cfg, True).size_hint(img)
    raise DataError(f"the {board.describe()} was not found in {where}{hint}",
                    path=first if searched == 1 else None, field="board")


def find_board_size(inputs: Iterable[str | Path], cfg: dict[str, Any]) -> tuple[tuple[int, int], int, int]:
    """``--board auto``: the inner-corner count (cols ≥ rows) of the chessboard in the images.

    Up to ``detection.auto_images`` evenly spaced images are searched with SB grown from a 3×3
    minimum (``CALIB_CB_LARGER``), each grid verified; the size verified in most of the images
    with a grid wins, if it is in more than half of them. Returns (size, images with that size,
    images searched); raises DataError when no size is seen in most views.
    """
    import cv2

    from vbm.calibrate.board import Board
    from vbm.calibrate.detection import BoardDetector, to_gray
    from vbm.calibrate.verify import grid_shape, verify_grid

    det_cfg, ver_cfg = dict(cfg.get("detection", {})), dict(cfg.get("verification", {}))
    paths = [p for kind, p in expand_inputs(inputs) if kind == "image"]
    if not paths:
        raise InputError("--board auto needs image files (give --board COLSxROWS for videos)", field="board")
    k = int(det_cfg.get("auto_images", 12))
    pick = [paths[i] for i in sorted(set(np.linspace(0, len(paths) - 1, min(k, len(paths))).round().astype(int)))]
    det = BoardDetector(Board("chessboard", 3, 3, 1.0), det_cfg, ver_cfg, partial=False)
    sizes: Counter = Counter()
    searched = 0
    for p in pick:
        img = read_image(p)
        if img is None:
            continue
        searched += 1
        gray = to_gray(img)
        scale = min(1.0, det.max_side / float(max(gray.shape)))
        small = gray if scale >= 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        ok, c = cv2.findChessboardCornersSB(small, (3, 3), flags=det.sb_flags | cv2.CALIB_CB_LARGER)
        if not ok or c is None or grid_shape(c) is None:
            continue
        cc, rr = grid_shape(c)
        c = (c.reshape(-1, 2).astype(np.float64) + 0.5) / scale - 0.5 if scale < 1.0 else c.reshape(-1, 2).astype(float)
        g = det._refine(gray, c.reshape(rr, cc, 2), "sb")
        chk = verify_grid(gray, g, ver_cfg)
        if chk.grid is not None:
            sizes[tuple(sorted((chk.grid.shape[1], chk.grid.shape[0]), reverse=True))] += 1
    if not sizes:
        raise DataError(f"--board auto: no verified chessboard grid in {searched} image(s); give --board COLSxROWS",
                        field="board")
    size, n = sizes.most_common(1)[0]
    if n <= 0.5 * sum(sizes.values()):
        seen = ", ".join(f"{a}x{b} in {m}" for (a, b), m in sizes.most_common(4))
        raise DataError(f"--board auto: no grid size is seen in most views ({seen} of {searched} images); "
                        "give --board COLSxROWS", field="board")
    return size, n, searched
