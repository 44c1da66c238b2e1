"""Atomic file writes: a result is on disk whole or not at all.

Each write goes to a temporary file in the destination folder (so the final ``os.replace``
is a same-filesystem rename), is flushed and fsync'ed, then renamed over the target. If the
writer raises, the temporary file is removed and any previous file at the target is untouched.
"""
from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from vbm.errors import InputError


def _fsync_dir(folder: Path) -> None:
    # Make the rename itself durable; not possible on every platform/filesystem, so best effort.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8",
                 newline: str | None = None) -> Iterator[IO]:
    """Context manager yielding a file object whose content replaces ``path`` on success.

    ``mode`` is ``"w"`` (text) or ``"wb"`` (binary). The parent folder is created if needed.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the output folder: {err.strerror}", path=folder) from err
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as err:
        raise InputError(f"cannot write here: {err.strerror}", path=path) from err
    tmp = Path(tmp_name)
    try:
        if mode == "wb":
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding, newline=newline)
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        publish(tmp, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        if isinstance(err, OSError) and err.errno in DISK_FULL:
            raise disk_full(path) from None
        raise
    _fsync_dir(folder)


# "No space left on device" and "Disk quota exceeded"
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def disk_full(path: str | Path) -> InputError:
    """The one-line error for a write that ran out of space (the partial file is already removed)."""
    return InputError(f"disk full at {Path(path).resolve()} (no space left on the device); "
                      "free some space and run again — earlier files are unchanged")


def check_writable(folder: str | Path) -> None:
    """Refuse an output folder that cannot be written, before any work is done.

    Creates the folder (and parents) if needed, then creates and removes a probe file in it,
    so a read-only mount, a missing permission or a full disk are reported up front.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError("exists and is not a folder", path=folder) from None
    except OSError as err:
        raise InputError(f"cannot create the output folder: {err.strerror}", path=folder) from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".vbm-write-check.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        if err.errno in DISK_FULL:
            raise disk_full(folder) from None
        raise InputError(f"cannot write in the output folder: {err.strerror}", path=folder) from None


def publish(tmp: str | Path, path: str | Path) -> None:
    """Give a finished temp file the permissions a normal ``open()`` would, then rename it into place."""
    umask = os.umask(0)  # mkstemp creates 0600; read the umask without changing it
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "w", encoding=encoding, newline="") as f:
        f.write(text)
    return Path(path)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_image(path: str | Path, img: np.ndarray, params: list[int] | None = None) -> Path:
    """Encode ``img`` (BGR/grey uint8 or uint16) with cv2 by the file extension and write it atomically.

    ``params`` are cv2.imencode flags (e.g. ``[cv2.IMWRITE_JPEG_QUALITY, 95]``).
    """
    import cv2

    path = Path(path)
    ext = path.suffix.lower()
    if not ext:
        raise InputError("image file name needs an extension (.png, .jpg, ...)", path=path)
    img = np.asarray(img)
    try:
        ok, buf = cv2.imencode(ext, img, params or [])
    except cv2.error as err:
        raise InputError(f"cannot encode a {img.dtype} image of shape {img.shape} as '{ext}': {err}",
                         path=path) from err
    if not ok:
        raise InputError(f"cannot encode a {img.dtype} image of shape {img.shape} as '{ext}'", path=path)
    return atomic_write_bytes(path, buf.tobytes())
