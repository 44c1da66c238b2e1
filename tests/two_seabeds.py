"""A synthetic clip that makes two maps that never meet (shared by the atlas and refinement tests)."""
from __future__ import annotations

import numpy as np

from vbm.slam.synthetic import PlanarClip, SynthFrame


class TwoSeabeds:
    """A re-readable clip: one seabed, a dark stretch, then an unrelated seabed."""

    def __init__(self, cam, T: np.ndarray, switch: int, dark_until: int):
        self.a = PlanarClip(cam, T, texture_size=1024, seed=0)
        self.b = PlanarClip(cam, T, texture_size=1024, seed=5)
        self.n, self.switch, self.dark_until = len(T), switch, dark_until
        self.failed: list[int] = []

    def __iter__(self):
        for i in range(self.n):
            img = self.a.render(i) if i < self.switch else self.b.render(i)
            if self.switch <= i < self.dark_until:
                img = (img * 0.02).astype(np.uint8)
            yield SynthFrame(i, i / 30.0, img)
