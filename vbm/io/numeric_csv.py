"""A fast writer for big numeric tables (CSV or TUM lines of a million poses in about a second).

pandas formats ~1 µs per value (17 s for a 1,000,000 × 17 table; ``float_format="%.9g"`` also
keeps only 9 significant digits, so a Unix timestamp loses its sub-seconds); this numba kernel prints
fixed-point numbers with a given number of decimals per column (trailing zeros dropped, NaN as
an empty field), about 50× faster. Values are printed exactly to the chosen decimals (integer and
fractional parts are split before scaling, so large timestamps keep their nanoseconds).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numba
import numpy as np

_MAX_ABS = 9.0e18  # int64 range for the integer part


@numba.njit(cache=True)
def _format_rows(values: np.ndarray, decimals: np.ndarray, sep: int, out: np.ndarray) -> int:
    """Write rows of ``values`` [N,C] as lines (fields split by the byte ``sep``) into ``out``; returns the bytes."""
    pos = 0
    n, c = values.shape
    digits = np.empty(24, dtype=np.uint8)
    for r in range(n):
        for j in range(c):
            if j > 0:
                out[pos] = sep
                pos += 1
            v = values[r, j]
            if not np.isfinite(v):
                continue
            d = decimals[j]
            neg = v < 0.0
            a = -v if neg else v
            ipf = np.floor(a)
            scale = 10.0 ** d
            fp = np.int64(np.round((a - ipf) * scale))
            ip = np.int64(ipf)
            if fp >= np.int64(scale):
                ip += 1
                fp = 0
            if neg and (ip > 0 or fp > 0):
                out[pos] = 45  # '-'
                pos += 1
            k = 0
            if ip == 0:
                digits[0] = 48
                k = 1
            while ip > 0:
                digits[k] = 48 + ip % 10
                ip //= 10
                k += 1
            for m in range(k - 1, -1, -1):
                out[pos] = digits[m]
                pos += 1
            if fp > 0:
                while fp % 10 == 0:  # drop trailing zeros
                    fp //= 10
                    d -= 1
                out[pos] = 46  # '.'
                pos += 1
                for m in range(d - 1, -1, -1):
                    out[pos + m] = 48 + fp % 10
                    fp //= 10
                pos += d
        out[pos] = 10  # '\n'
        pos += 1
    return pos


def write_numeric_csv(f, header: Sequence[str] | str | None, columns: Sequence[np.ndarray],
                      decimals: Sequence[int], chunk: int = 200_000, sep: str = ",") -> None:
    """Write a header line and numeric ``columns`` (each [N]) to the binary file ``f``.

    ``header``: column names joined by ``sep``, a ready line (str, e.g. a TUM ``# ...`` comment)
    or None for none. ``decimals[k]`` fixed decimals for column k (0 for integers). Falls back to
    Python's formatting for a chunk whose values are beyond int64 range.
    """
    if header is not None:
        f.write(((header if isinstance(header, str) else sep.join(header)) + "\n").encode())
    if not columns:
        return
    n = len(columns[0])
    dec = np.asarray(decimals, dtype=np.int64)
    width = int(np.sum(22 + dec) + len(columns) + 1)  # sign + 19 int digits + '.' + decimals + ','
    for start in range(0, n, chunk):
        block = np.column_stack([np.asarray(c[start:start + chunk], dtype=float) for c in columns])
        finite = np.isfinite(block)
        if np.any(np.abs(block[finite]) >= _MAX_ABS):
            lines = [sep.join("" if not np.isfinite(x) else repr(float(x)) for x in row) for row in block]
            f.write(("\n".join(lines) + "\n").encode())
            continue
        buf = np.empty(len(block) * width, dtype=np.uint8)
        used = _format_rows(block, dec, ord(sep), buf)
        f.write(buf[:used].tobytes())


def save_numeric_csv(path: str | Path, header: Sequence[str] | str | None, columns: Sequence[np.ndarray],
                     decimals: Sequence[int], sep: str = ",") -> Path:
    """:func:`write_numeric_csv` into ``path`` atomically."""
    from vbm.io.atomic import atomic_write

    with atomic_write(path, "wb") as f:
        write_numeric_csv(f, header, columns, decimals, sep=sep)
    return Path(path)
