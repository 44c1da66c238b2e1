"""The ideal pinhole camera: K only, no distortion."""
from __future__ import annotations

from typing import Any

from vbm.camera import _lens_kernels as K
from vbm.camera._central import INTRINSIC_KEYS, KernelCamera, check_dict, intrinsics_from_dict


class PinholeCamera(KernelCamera):
    """Pinhole intrinsics fx fy cx cy; u = fx x/z + cx, v = fy y/z + cy."""

    model_name = "pinhole"
    _code = K.PINHOLE

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model_name, **self.intrinsics_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PinholeCamera":
        check_dict(d, cls.model_name, INTRINSIC_KEYS)
        return cls(**intrinsics_from_dict(d))
