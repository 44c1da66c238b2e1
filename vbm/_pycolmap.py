"""The one place vbm imports pycolmap.

pycolmap 4.x wheels export their own zlib symbols: if pycolmap is loaded before Python's
zlib (and PIL / libpng users), a later PNG or zlib write in the same process aborts with heap
corruption. Importing zlib (and PIL when present) first makes the process bind the system
zlib. Everything in vbm gets pycolmap through ``from vbm._pycolmap import pycolmap``.
"""
import zlib  # noqa: F401  (must precede pycolmap, see module docstring)

try:  # PIL is optional (matplotlib brings it); bind its zlib-using modules first too
    import PIL.Image  # noqa: F401
    import PIL.PngImagePlugin  # noqa: F401
except ImportError:  # pragma: no cover
    pass
import cv2  # noqa: F401,E402  (OpenCV's libpng also before pycolmap)
try:  # ISA-L's deflate (vbm.io.colmap_images' PNGs) loaded before it too
    from isal import isal_zlib  # noqa: F401,E402
except ImportError:  # pragma: no cover
    pass

import signal  # noqa: E402

# pycolmap's glog installs a SIGTERM handler that prints a native stack dump and exits without
# vbm's partial save; keep whatever handlers the process had (the CLI's: SIGTERM acts as Ctrl-C).
# A SIGTERM that arrives *during* the import (the library takes a second or more to load) would
# meet glog's handler before it is replaced, so SIGINT/SIGTERM are blocked in this thread until
# vbm's handlers are back; one that came meanwhile is delivered then, to vbm's handler.
_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
_blocked = signal.pthread_sigmask(signal.SIG_BLOCK, set(_handlers))
try:
    import pycolmap  # noqa: E402

    for _sig, _handler in _handlers.items():
        if _handler is not None:
            try:
                signal.signal(_sig, _handler)
            except ValueError:  # pragma: no cover  (imported outside the main thread: nothing to restore)
                pass
finally:
    signal.pthread_sigmask(signal.SIG_SETMASK, _blocked)

__all__ = ["pycolmap"]
