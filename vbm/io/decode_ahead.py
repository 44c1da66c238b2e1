"""Decode ahead: frames read (and optionally resized) in a background thread.

OpenCV's decoders and ``cv2.resize`` release the GIL, so a thread that decodes the next
frames while the tracker works on the current one overlaps the two on a second core. The
queue is bounded (``depth`` frames) so memory stays a few frames' worth; an error in the
thread is re-raised in the consumer at the frame where it happened.
"""
from __future__ import annotations

import queue
import threading
from typing import Any, Callable, Iterable, Iterator

_END = object()


class _Failure:
    """An exception raised in the thread, carried to the consumer."""

    def __init__(self, err: BaseException):
        self.err = err


class DecodeAhead:
    """Iterate ``frames`` (any iterable of objects with ``.image``) from a background thread.

    ``transform(frame) -> frame`` runs in the thread too (e.g. resizing to the processing
    size). Each iteration starts a new pass over ``frames``; leaving the loop early (break,
    an exception, Ctrl-C) stops the thread within one frame.
    """

    def __init__(self, frames: Iterable[Any], transform: Callable[[Any], Any] | None = None, depth: int = 8):
        if int(depth) < 1:
            raise ValueError(f"expected a queue depth >= 1, got {depth!r}")
        self.frames = frames
        self.transform = transform
        self.depth = int(depth)
        self._started: tuple[queue.Queue, threading.Event, threading.Thread] | None = None

    def __getattr__(self, name: str) -> Any:   # .failed, .fps, .source ... of the wrapped reader
        if name in ("frames", "transform", "depth", "_started"):
            raise AttributeError(name)
        return getattr(self.frames, name)

    def start(self) -> None:
        """Begin the next pass now, before it is iterated: its first ``depth`` frames are decoded
        while the caller sets up (``track_video``: pycolmap's import, the kernels' loading), and the
        next ``iter`` takes them. ``close()`` ends a pass that is then never iterated."""
        if self._started is None:
            self._started = self._launch()

    def close(self) -> None:
        """Stop a pass begun by ``start`` and not iterated (harmless otherwise)."""
        started, self._started = self._started, None
        if started is not None:
            started[1].set()
            started[2].join(timeout=2.0)

    def __iter__(self) -> Iterator[Any]:
        started, self._started = self._started, None
        return self._consume(*started) if started is not None else self._lazy()

    def _lazy(self) -> Iterator[Any]:
        """A pass begun at its first ``next`` (an iterator never advanced starts no thread)."""
        yield from self._consume(*self._launch())

    def _launch(self) -> tuple[queue.Queue, threading.Event, threading.Thread]:
        """The producer thread of one pass, started, with its queue and stop flag."""
        q: queue.Queue = queue.Queue(maxsize=self.depth)
        stop = threading.Event()

        def put(item: Any) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def work() -> None:
            try:
                for fr in self.frames:
                    if self.transform is not None:
                        fr = self.transform(fr)
                    if not put(fr):
                        return
                put(_END)
            except BaseException as err:  # handed to the consumer, raised there
                put(_Failure(err))

        t = threading.Thread(target=work, name="vbm-decode-ahead", daemon=True)
        t.start()
        return q, stop, t

    @staticmethod
    def _consume(q: queue.Queue, stop: threading.Event, t: threading.Thread) -> Iterator[Any]:
        try:
            while True:
                item = q.get()
                if item is _END:
                    return
                if isinstance(item, _Failure):
                    raise item.err
                yield item
        finally:
            # The producer's puts time out every 0.1 s and then see ``stop``: nothing to drain.
            # Draining would take the queue's lock, which a Ctrl-C / SIGTERM raised inside
            # ``q.get`` can leave held (a with-statement is not signal-safe: the KeyboardInterrupt
            # may land between the lock's acquire and the block), and the interrupted run then
            # hung here instead of saving (CI, test_sigterm_stops_track_like_ctrl_c). A producer
            # stuck on such a lock is a daemon thread: the join gives up on it.
            stop.set()
            t.join(timeout=2.0)
