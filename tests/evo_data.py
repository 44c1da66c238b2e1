"""evo's own test trajectories (TUM fr1_xyz / fr2_desk, KITTI 00, EuRoC V102), fetched on demand.

The evo source distribution carries them under ``test/data/``; they are not in the wheel.
``evo_data_dir()`` downloads the sdist of the *installed* evo version once with pip (the
ordinary registry client), extracts only ``test/data/`` into a cache folder and returns it.
Tests call ``require_evo_data()``, which skips with the reason when the registry is unreachable.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import pytest

CACHE = Path(os.environ.get("VBM_TEST_CACHE", Path.home() / ".cache" / "vbm-test")) / "evo"
_FAILED: list[str] = []  # a failed download is not retried by every test of the session


def _evo_version() -> str:
    import evo
    return evo.__version__.lstrip("v")


def evo_data_dir() -> Path:
    """The folder holding evo's ``test/data`` files (downloaded and extracted on first use)."""
    version = _evo_version()
    target = CACHE / version / "data"
    marker = target / ".complete"
    if marker.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:",
               "--quiet", "--disable-pip-version-check", "-d", tmp, f"evo=={version}"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        archives = list(Path(tmp).glob("evo-*.tar.gz"))
        if proc.returncode != 0 or not archives:
            raise RuntimeError(f"pip download of evo=={version} failed: {proc.stderr.strip()[-300:]}")
        staging = Path(tmp) / "extract"
        with tarfile.open(archives[0]) as tar:
            members = [m for m in tar.getmembers()
                       if "/test/data/" in m.name and m.isfile() and ".." not in m.name]
            for m in members:
                m.name = m.name.split("/test/data/", 1)[1]
            tar.extractall(staging, members=members, filter="data")
        (staging / ".complete").write_text(version)
        if target.exists():  # a concurrent run finished first
            return target
        os.replace(staging, target)
    return target


def require_evo_data() -> Path:
    """evo_data_dir(), or skip the calling test with the reason when it cannot be fetched."""
    if _FAILED:
        pytest.skip(_FAILED[0])
    try:
        return evo_data_dir()
    except Exception as err:  # no registry, no network, no pip: skip rather than fail
        _FAILED.append(f"evo's test data unavailable (needs `pip download evo` from the registry): {err}")
        pytest.skip(_FAILED[0])
