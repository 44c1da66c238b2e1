"""The ``vbm`` command group. Subcommands live one per module in ``cli/`` and load lazily,
so ``vbm --help`` is fast and a broken optional part cannot break the others."""
from __future__ import annotations

import errno
import importlib
import os
import sys

import click

from vbm import __version__
from vbm.errors import VbmError

# name -> (module, one-line help shown by `vbm --help`)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("cli.simulate", "Render a synthetic underwater dataset with exact ground truth."),
    "calibrate": ("cli.calibrate", "Calibrate a camera or stereo rig from board images, in air or under water."),
    "track": ("cli.track", "Track a dive video: camera path, 3D map, COLMAP export."),
    "rescale-camera": ("cli.rescale_camera", "Write a camera file for another image size (same field of view)."),
    "markers": ("cli.markers", "Fiducial-marker camera poses (ground truth) from a video."),
    "map": ("cli.map", "Dense cloud, mesh, orthomosaic, DEM and rugosity of a tracked run."),
    "evaluate": ("cli.evaluate", "Align a trajectory to ground truth (Sim(3)) and report APE, RPE, drift, map error."),
    "demo": ("cli.demo", "Run the whole chain on sample_data/ and print the results."),
    "batch": ("cli.batch", "Run a campaign of many dives, locally or on a Dask cluster."),
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported only when used."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(SUBCOMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in SUBCOMMANDS:
            return None
        module_name, short = SUBCOMMANDS[name]
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            return _missing_command(name, short)
        return module.command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, short) for name, (_, short) in SUBCOMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


def _missing_command(name: str, short: str) -> click.Command:
    @click.command(name=name, help=f"{short} (not yet available in this version)",
                   context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
    def stub() -> None:
        raise VbmError(f"'vbm {name}' is not available in vbm {__version__} yet")
    return stub


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]},
             epilog="Example: vbm demo   |   vbm track dive.mp4 --camera camera.yaml -o run/")
@click.version_option(__version__, "--version", prog_name="vbm")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars or info lines (errors still print).")
@click.option("-v", "--verbose", is_flag=True, help="Print more detail (per-stage timings, warnings).")
@click.pass_context
def vbm(ctx: click.Context, quiet: bool, verbose: bool) -> None:
    """vbm — underwater vision-based mapping.

    Calibrate a camera in its housing, track a dive video into a camera path and a 3D map
    of the seabed, and measure the accuracy against fiducial-marker ground truth.
    Units are metres and radians in every file; poses are camera-to-world.
    """
    ctx.ensure_object(dict)
    ctx.obj["quiet"] = quiet
    ctx.obj["verbose"] = verbose and not quiet


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vbm`` console script: user errors become one line and exit 2."""
    args = sys.argv[1:] if argv is None else argv
    if not {"-v", "--verbose"} & set(args):
        # OpenCV's and FFmpeg's own [WARN]/[ERROR] lines (a corrupt frame, a codec note) would
        # interleave with vbm's one-line messages; vbm reports what matters itself. Read once by
        # OpenCV at import (cv2 is imported lazily, after this), so a user's setting still wins.
        os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    from vbm.interrupts import install_sigterm_as_interrupt

    install_sigterm_as_interrupt()   # a scheduler's SIGTERM stops a run as Ctrl-C does: partial results kept
    try:
        rv = vbm.main(args=argv, prog_name="vbm", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("vbm: interrupted", err=True)
        return 130
    except click.ClickException as err:
        # one line, like every other vbm error: click's own usage block spans three or four
        message = " ".join(err.format_message().split()).rstrip(".")
        ctx = getattr(err, "ctx", None)
        hint = f" (see '{ctx.command_path} --help')" if isinstance(err, click.UsageError) and ctx else ""
        click.echo(f"vbm: error: {message}{hint}", err=True)
        return err.exit_code
    except VbmError as err:
        click.echo(f"vbm: error: {err}", err=True)
        return 2
    except KeyboardInterrupt:
        click.echo("vbm: interrupted", err=True)
        return 130
    except OSError as err:
        # a writer outside vbm.io.atomic (a video, an image, a plot) that hit the disk's limits
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            click.echo(f"vbm: error: disk full at {err.filename or 'an output file'} (no space left on the device)",
                       err=True)
            return 2
        if err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            click.echo(f"vbm: error: {err.filename or 'an output file'}: cannot write ({err.strerror})", err=True)
            return 2
        return _internal_error(err, args)
    except Exception as err:  # noqa: BLE001 - the last line of defence: never a bare traceback
        return _internal_error(err, args)
    return rv if isinstance(rv, int) else 0


def _internal_error(err: BaseException, args: list[str]) -> int:
    """An error vbm did not foresee (a bug, or input no check knew): one line and exit 1.

    The traceback is what a bug report needs, so it is not thrown away: with ``-v`` it is printed,
    otherwise written to a file in the temporary folder that the line names. Exit 1, not 2:
    a user error (exit 2) was explained; this one was not.
    """
    import tempfile
    import time
    import traceback

    text = "".join(traceback.format_exception(type(err), err, err.__traceback__))
    message = " ".join(str(err).split()) or "no message"
    if len(message) > 200:
        message = message[:197] + "..."
    if {"-v", "--verbose"} & set(args):
        click.echo(text, err=True, nl=False)
        where = "traceback above"
    else:
        try:
            fd, path = tempfile.mkstemp(prefix=time.strftime("vbm-error-%Y%m%d-%H%M%S-"), suffix=".txt")
            with os.fdopen(fd, "w") as fh:
                fh.write(f"vbm {__version__}: vbm {' '.join(args)}\n{text}")
            where = f"traceback in {path}"
        except OSError:
            where = "rerun with -v for the traceback"
    click.echo(f"vbm: internal error: {type(err).__name__}: {message} ({where}; please report it)", err=True)
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
