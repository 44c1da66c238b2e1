"""Calibration inputs: image files, folders, globs and videos → board detections.

From a video, a well-spread subset of frames is chosen automatically: the board's position
in the image, its apparent size (distance) and tilt should vary, and blurred frames are
dropped (variance of the Laplacian), so that the fit sees the whole field and all depths.
"""
from __future__ import annotations

import glob as globmod
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np

from vbm.calibrate.board import Board
from vbm.calibrate.detection import BoardDetector, Detections, View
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


def _read_image(path: Path) -> np.ndarray | None:
    data = np.fromfile(str(path), dtype=np.uint8) if path.stat().st_size else np.zeros(0, np.uint8)
    if data.size == 0:
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)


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


def detect_inputs(inputs: Iterable[str | Path], board: Board, cfg: dict[str, Any],
                  progress: Callable[[int, int], None] | None = None, select: bool = True) -> Detections:
    """Search every input for the board; videos contribute a spread subset of their frames
    (all searched frames with the board when ``select`` is False, as for stereo pairing).

    Unreadable images are listed (not fatal); raises DataError when no view has the board and
    InputError when no input could be read at all, or images differ in size.
    """
    det_cfg = cfg.get("detection", {})
    vid_cfg = cfg.get("video", {})
    detector = BoardDetector(board, det_cfg)
    items = expand_inputs(inputs)
    out = Detections()
    first_image: np.ndarray | None = None
    first_name = ""

    def _size_check(view: View) -> None:
        if out.image_size is None:
            out.image_size = view.image_size
        elif view.image_size != out.image_size:
            raise InputError(f"image size {view.image_size[0]}x{view.image_size[1]} differs from the first "
                             f"image's {out.image_size[0]}x{out.image_size[1]}; calibrate one camera at a time",
                             path=view.name)

    n_images = 0
    for k, (kind, path) in enumerate(items):
        if kind == "image":
            n_images += 1
            try:
                img = _read_image(path)
            except OSError:
                img = None
            out.searched += 1
            if img is None:
                out.unreadable.append(str(path))
                continue
            if first_image is None:
                first_image, first_name = img, str(path)
            view = detector.detect(img, str(path))
            if view is None:
                out.not_found.append(str(path))
                if out.image_size is None:
                    out.image_size = (img.shape[1], img.shape[0])
            else:
                _size_check(view)
                view.key = n_images - 1
                out.views.append(view)
        else:
            vviews: list[View] = []
            for idx, img in _video_frames(path, int(vid_cfg.get("candidate_frames", 150)), vid_cfg.get("topic")):
                out.searched += 1
                if first_image is None:
                    first_image, first_name = img, f"{path}#{idx}"
                view = detector.detect(img, f"{path}#{idx}", frame=idx)
                if view is None:
                    out.not_found.append(f"{path}#{idx}")
                    continue
                _size_check(view)
                view.key = idx
                vviews.append(view)
            if select:
                chosen, notes = select_spread(vviews, board, int(vid_cfg.get("max_frames", 30)),
                                              dict(vid_cfg.get("weights", {})),
                                              float(vid_cfg.get("min_sharpness_ratio", 0.5)))
                out.views.extend(chosen)
                out.notes.extend(f"{path}: {n}" for n in notes)
            else:
                out.views.extend(vviews)
        if progress:
            progress(k + 1, len(items))
    if first_image is None:
        raise InputError(f"none of the {len(out.unreadable)} input image(s) could be read "
                         "(not an image, or damaged)", path=out.unreadable[0] if out.unreadable else None)
    if detector.size_mismatch:
        n = sorted(set(detector.size_mismatch.values()))
        out.notes.append(f"a larger board ({'/'.join(map(str, n))} inner corners, not {board.n_corners}) in "
                         f"{len(detector.size_mismatch)} image(s): " + ", ".join(detector.size_mismatch))
        if len(detector.size_mismatch) >= len(out.views):
            raise DataError(f"wrong board size: the board in {len(detector.size_mismatch)} image(s) has "
                            f"{'/'.join(map(str, n))} inner corners, not {board.cols}x{board.rows} = {board.n_corners}; "
                            "--board counts inner corners (squares − 1 along each side)", field="board",
                            path=next(iter(detector.size_mismatch)))
    if not out.views:
        where = first_name if out.searched == 1 else f"{out.searched} images ({first_name}, ...)"
        raise DataError(f"the {board.describe()} was not found in {where}"
                        f"{detector.size_hint(first_image)}", path=first_name if out.searched == 1 else None,
                        field="board")
    return out
