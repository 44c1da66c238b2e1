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

import pycolmap  # noqa: E402

__all__ = ["pycolmap"]
