"""Shared pytest fixtures: paths to the third-party data and small generated inputs."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = (REPO.parent / "shared" / "data").resolve()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (the third-party test data); skips when it is absent (e.g. a bare clone)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"third-party data folder {SHARED_DATA} not present")
    return SHARED_DATA


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator, so a failing case reproduces."""
    return np.random.default_rng(12345)


@pytest.fixture
def tiny_video(tmp_path: Path) -> Path:
    """A 20-frame 64×48 mp4 (mp4v, 10 fps); frame i is flat grey level 10*i."""
    import cv2

    path = tmp_path / "tiny.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    assert w.isOpened()
    for i in range(20):
        w.write(np.full((48, 64, 3), 10 * i, np.uint8))
    w.release()
    return path


@pytest.fixture(scope="module")
def one_numba_thread():
    """numba kernels on one thread for a module's tests (as RT-3DP runs them: configs/rt3dp.yaml threads: 1)."""
    import numba
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)
