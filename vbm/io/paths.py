"""Guards on output paths: an output may never overwrite, or a run folder contain, an input.

``vbm markers VIDEO ... -o VIDEO`` would otherwise replace the dive video with a small CSV,
and a report folder holding the ground truth would have it replaced by a report file.
"""
from __future__ import annotations

import glob as _glob
import os
from pathlib import Path
from typing import Iterable, Mapping

from vbm.errors import InputError

InputPaths = Mapping[str, "str | Path | Iterable[str | Path] | None"]


def _is_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


def input_files(source: str | Path) -> list[Path]:
    """The files an input argument names: itself, a folder's files (not recursive), or a glob's matches."""
    p = Path(source).expanduser()
    if p.is_file():
        return [p]
    if p.is_dir():
        return [q for q in p.iterdir() if q.is_file()]
    if _is_glob(str(source)):
        return [Path(m) for m in _glob.glob(str(source), recursive=True) if Path(m).is_file()]
    return []


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return a.resolve() == b.resolve()


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def _flatten(inputs: InputPaths) -> list[tuple[str, Path]]:
    out: list[tuple[str, Path]] = []
    for name, value in inputs.items():
        if value is None:
            continue
        values = [value] if isinstance(value, (str, Path)) else list(value)
        for v in values:
            if v is None or "://" in str(v):
                continue
            out += [(name, f) for f in input_files(v)]
    return out


def _refuse_clash(output: str | Path, inputs: InputPaths, clash, message: str) -> None:
    """Raise InputError(message with the input's option name and file) for the first input that clashes."""
    out = Path(output).expanduser()
    if not out.exists():
        return
    for name, f in _flatten(inputs):
        if clash(out, f):
            raise InputError(message.format(name=name, file=f), path=output)


def check_output_file(output: str | Path, inputs: InputPaths) -> None:
    """Refuse ``output`` when it is the same file as any input (named by its option in the message)."""
    _refuse_clash(output, inputs, _same, "the output is the {name} input ({file}); writing it would destroy "
                  "the input — choose another output path")


def check_output_folder(folder: str | Path, inputs: InputPaths) -> None:
    """Refuse an output folder that is, or contains, an input (its files are replaced by the run's)."""
    _refuse_clash(folder, inputs, lambda out, f: _inside(f, out), "the output folder holds the {name} input "
                  "({file}); its files are replaced by the outputs — choose another output folder")
