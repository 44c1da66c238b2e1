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

import signal  # noqa: E402

# pycolmap's glog installs a SIGTERM handler that prints a native stack dump and exits without
# vbm's partial save; keep whatever handlers the process had (the CLI's: SIGTERM acts as Ctrl-C).
_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
import pycolmap  # noqa: E402

for _sig, _handler in _handlers.items():
    if _handler is not None:
        try:
            signal.signal(_sig, _handler)
        except ValueError:  # pragma: no cover  (imported outside the main thread: nothing to restore)
            pass

__all__ = ["pycolmap"]
