"""Small helpers shared by the subcommands: messages, progress, option types."""
from __future__ import annotations

import sys
from pathlib import Path
from contextlib import contextmanager
from typing import Any, Iterable, Iterator, TypeVar

import click

T = TypeVar("T")


def is_quiet(ctx: click.Context | None = None) -> bool:
    """True under ``vbm --quiet``."""
    ctx = ctx or click.get_current_context(silent=True)
    return bool(ctx and ctx.find_root().obj and ctx.find_root().obj.get("quiet"))


def is_verbose(ctx: click.Context | None = None) -> bool:
    """True under ``vbm --verbose``."""
    ctx = ctx or click.get_current_context(silent=True)
    return bool(ctx and ctx.find_root().obj and ctx.find_root().obj.get("verbose"))


def info(message: str) -> None:
    """An informational line on stderr, unless --quiet."""
    if not is_quiet():
        click.echo(message, err=True)


def warn(message: str) -> None:
    """A warning line on stderr (shown even with --quiet)."""
    click.echo(f"vbm: warning: {message}", err=True)


def progress(iterable: Iterable[T], total: int | None = None, desc: str = "",
             unit: str = "frame") -> Iterator[T]:
    """A tqdm progress bar on a terminal; plain iteration under --quiet or when not a TTY.

    The returned iterator has ``set_postfix_str`` when it is a bar, so callers can show state.
    """
    if is_quiet() or not sys.stderr.isatty():
        return iter(iterable)
    from tqdm import tqdm
    return tqdm(iterable, total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False)


@contextmanager
def frame_bar(desc: str, unit: str = "frame") -> Iterator[Any]:
    """A tqdm bar updated by a library's progress callback (None under --quiet or off a TTY);
    closed on the way out, Ctrl-C included, so the message that follows starts on a clean line."""
    bar = None
    if not is_quiet() and sys.stderr.isatty():
        from tqdm import tqdm
        bar = tqdm(desc=desc, unit=unit, dynamic_ncols=True, leave=False)
    try:
        yield bar
    finally:
        if bar is not None:
            bar.close()


def say_where_the_partial_run_is(out_dir: str | Path) -> None:
    """After Ctrl-C: where the tracked part went (beside an earlier complete run, which is kept)."""
    beside = Path(out_dir) / "interrupted"
    if beside.is_dir():
        info(f"interrupted: what was tracked so far is in {beside} (the earlier complete run in "
             f"{Path(out_dir)} is kept)")
    else:
        info(f"interrupted: what was tracked so far is in {Path(out_dir)}")
