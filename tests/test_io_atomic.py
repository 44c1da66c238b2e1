"""Atomic writes: whole or nothing, old file kept on failure, no temp files left behind."""
from __future__ import annotations

import os
import stat

import cv2
import numpy as np
import pytest

from vbm.errors import InputError
from vbm.io.atomic import atomic_write, atomic_write_bytes, atomic_write_text, write_image


def test_text_and_bytes_written_whole(tmp_path):
    p = atomic_write_text(tmp_path / "sub" / "a.txt", "héllo\nworld\n")
    assert p.read_text(encoding="utf-8") == "héllo\nworld\n"
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01\xff")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01\xff"
    assert sorted(q.name for q in tmp_path.rglob("*")) == ["a.txt", "b.bin", "sub"]


def test_failure_keeps_old_file_and_removes_temp(tmp_path):
    target = tmp_path / "result.csv"
    target.write_text("old content\n")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write("half of the new ")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old content\n"
    assert [q.name for q in tmp_path.iterdir()] == ["result.csv"]


def test_failure_without_old_file_leaves_nothing(tmp_path):
    with pytest.raises(ValueError):
        with atomic_write(tmp_path / "new.bin", "wb") as f:
            f.write(b"x")
            raise ValueError
    assert list(tmp_path.iterdir()) == []


def test_replace_existing_and_permissions(tmp_path):
    target = tmp_path / "x.txt"
    target.write_text("1")
    atomic_write_text(target, "2")
    assert target.read_text() == "2"
    # mkstemp's 0600 must not leak into results: they get what open() would give under the umask
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "y.txt", "3")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "y.txt").stat().st_mode) == 0o644


def test_bad_mode_rejected(tmp_path):
    with pytest.raises(ValueError):
        with atomic_write(tmp_path / "x", "a"):
            pass


def test_write_image_roundtrip_png_and_jpg(tmp_path, rng):
    img = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    write_image(tmp_path / "a.png", img)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a.png")), img)  # PNG is lossless
    write_image(tmp_path / "b.jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    back = cv2.imread(str(tmp_path / "b.jpg"))
    assert back.shape == img.shape
    grey16 = rng.integers(0, 65536, (10, 12), dtype=np.uint16)
    write_image(tmp_path / "c.png", grey16)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_UNCHANGED), grey16)


def test_write_image_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="noext"):
        write_image(tmp_path / "noext", np.zeros((2, 2), np.uint8))
    with pytest.raises(InputError, match=r"\.xyz"):
        write_image(tmp_path / "a.xyz", np.zeros((2, 2), np.uint8))
    assert list(tmp_path.iterdir()) == []
