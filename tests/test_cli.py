"""The `vbm` command group: help, version, and user errors as one line with exit code 2."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import types
from pathlib import Path

import click
import pytest

import vbm
from cli import main as cli_main
from vbm.errors import ConfigError, InputError

VBM_EXE = Path(sys.executable).parent / "vbm"


def run_vbm(*args: str) -> subprocess.CompletedProcess:
    cmd = [str(VBM_EXE), *args] if VBM_EXE.exists() else [sys.executable, "-m", "cli.main", *args]
    return subprocess.run(cmd, capture_output=True, text=True)


def test_help_lists_every_subcommand_with_its_line():
    proc = run_vbm("--help")
    assert proc.returncode == 0, proc.stderr
    out = " ".join(proc.stdout.split())  # click wraps long lines
    assert "Commands:" in proc.stdout
    for name, (_, short) in cli_main.SUBCOMMANDS.items():
        assert f"{name} {' '.join(short.split())}" in out, name
    for opt in ("--version", "--quiet", "--verbose"):
        assert opt in proc.stdout


def test_version():
    proc = run_vbm("--version")
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"vbm, version {vbm.__version__}"


def test_help_does_not_import_subcommands():
    code = textwrap.dedent("""
        import sys
        from cli.main import main, SUBCOMMANDS
        rc = main(["--help"])
        loaded = [m for m, _ in SUBCOMMANDS.values() if m in sys.modules]
        print("LOADED", loaded, rc)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "LOADED [] 0" in proc.stdout


def test_unknown_command_is_a_usage_error():
    proc = run_vbm("no-such-command")
    assert proc.returncode == 2
    assert "No such command" in proc.stderr and "Traceback" not in proc.stderr


def test_stub_command_prints_one_error_line_in_a_real_process():
    code = textwrap.dedent("""
        import sys
        from cli import main as m
        m.SUBCOMMANDS["later"] = ("cli._module_that_does_not_exist", "Lands later.")
        sys.exit(m.main(["later", "--whatever", "x"]))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vbm: error:") and "'vbm later' is not available" in lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""


@pytest.fixture
def fake_command(monkeypatch):
    """Register subcommand `fake` whose body raises the exception given to the returned setter."""
    box: dict = {}

    @click.command(name="fake")
    def fake() -> None:
        raise box["exc"]

    module = types.ModuleType("cli._fake_for_tests")
    module.command = fake
    monkeypatch.setitem(sys.modules, "cli._fake_for_tests", module)
    monkeypatch.setitem(cli_main.SUBCOMMANDS, "fake", ("cli._fake_for_tests", "A test command."))

    def set_exc(exc: BaseException) -> None:
        box["exc"] = exc
    return set_exc


@pytest.mark.parametrize("exc, line", [
    (ConfigError("expected a positive number, got -3.0", path="camera.yaml", field="fx"),
     "vbm: error: camera.yaml: field 'fx': expected a positive number, got -3.0"),
    (InputError("file not found", path="dive.mp4"), "vbm: error: dive.mp4: file not found"),
])
def test_user_error_is_one_line_exit_2(fake_command, capsys, exc, line):
    fake_command(exc)
    assert cli_main.main(["fake"]) == 2
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [line]
    assert captured.out == ""


def test_real_bug_is_not_swallowed(fake_command, capsys, tmp_path, monkeypatch):
    """A bug is not passed off as a user error (exit 2) nor as success: exit 1, named as an internal
    error, its traceback kept in a file (test_bad_input checks the file and -v)."""
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    fake_command(ZeroDivisionError("a bug"))
    assert cli_main.main(["fake"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("vbm: internal error: ZeroDivisionError: a bug (traceback in ")
    assert len(list(tmp_path.glob("vbm-error-*.txt"))) == 1


def test_quiet_and_verbose_flags_reach_context(monkeypatch):
    seen = {}

    @click.command(name="probe")
    @click.pass_context
    def probe(ctx: click.Context) -> None:
        from cli.common import is_quiet, is_verbose
        seen["quiet"], seen["verbose"] = is_quiet(ctx), is_verbose(ctx)

    module = types.ModuleType("cli._probe_for_tests")
    module.command = probe
    monkeypatch.setitem(sys.modules, "cli._probe_for_tests", module)
    monkeypatch.setitem(cli_main.SUBCOMMANDS, "probe", ("cli._probe_for_tests", "Probe."))
    assert cli_main.main(["-q", "probe"]) == 0 and seen == {"quiet": True, "verbose": False}
    assert cli_main.main(["-v", "probe"]) == 0 and seen == {"quiet": False, "verbose": True}
    assert cli_main.main(["-q", "-v", "probe"]) == 0 and seen == {"quiet": True, "verbose": False}
