"""Searching many images for the board in parallel worker processes.

Each image is searched independently (``BoardDetector.search``), so the results do not depend
on the number of workers; they come back in input order. Workers read image files themselves
(only the path crosses the process boundary); video frames, decoded by the caller, are sent
as arrays. Workers never raise for a bad image: an unreadable file comes back as ``None``.
"""
from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from itertools import islice
from pathlib import Path
from typing import Any, Iterable, Iterator

import cv2
import numpy as np

from vbm.calibrate.board import Board
from vbm.calibrate.detection import BoardDetector, Outcome

# (image size (w, h) or None when unreadable, outcome or None)
Result = tuple[tuple[int, int] | None, Outcome | None]

_worker_detector: BoardDetector | None = None


def read_image(path: Path) -> np.ndarray | None:
    """The image at ``path`` as stored (8/16-bit, grey/colour), or None when it cannot be decoded."""
    try:
        data = np.fromfile(str(path), dtype=np.uint8) if path.stat().st_size else np.zeros(0, np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    try:
        return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error:
        return None


def search_one(detector: BoardDetector, item: str | Path | np.ndarray, name: str,
               frame: int | None) -> Result:
    """Read ``item`` (a path) or take it (an image) and search it."""
    img = read_image(Path(item)) if isinstance(item, (str, Path)) else item
    if img is None or img.size == 0:
        return None, None
    return (int(img.shape[1]), int(img.shape[0])), detector.search(img, name, frame)


def _init(board: Board, det_cfg: dict[str, Any], ver_cfg: dict[str, Any], partial: bool) -> None:
    global _worker_detector
    cv2.setNumThreads(1)          # one image per process; OpenCV's own threads would oversubscribe
    _worker_detector = BoardDetector(board, det_cfg, ver_cfg, partial)


def _work(task: tuple[str | np.ndarray, str, int | None]) -> Result:
    return search_one(_worker_detector, *task)


def search_all(tasks: Iterable[tuple[str | np.ndarray, str, int | None]], board: Board,
               det_cfg: dict[str, Any], ver_cfg: dict[str, Any], partial: bool, workers: int,
               n_tasks: int | None = None, min_tasks: int = 4, chunk: int = 16) -> Iterator[Result]:
    """Results of ``(path or image, name, frame)`` tasks in their order. ``workers`` > 1 uses a
    process pool (spawned: safe beside other threads) unless fewer than ``min_tasks`` tasks are
    known to come; tasks are taken ``chunk`` at a time, so video frames are never all in memory."""
    it = iter(tasks)
    if workers <= 1 or (n_tasks is not None and n_tasks < min_tasks):
        det = BoardDetector(board, det_cfg, ver_cfg, partial)
        for t in it:
            yield search_one(det, *t)
        return
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx, initializer=_init,
                             initargs=(board, det_cfg, ver_cfg, partial)) as pool:
        while True:
            batch = list(islice(it, chunk))
            if not batch:
                break
            yield from pool.map(_work, batch)


def detector_for(board: Board, cfg: dict[str, Any], partial: bool) -> BoardDetector:
    """The detector of configs/calibrate.yaml's ``detection:`` and ``verification:`` sections."""
    return BoardDetector(board, cfg.get("detection", {}), cfg.get("verification", {}), partial)

