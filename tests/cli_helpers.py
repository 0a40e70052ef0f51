"""Shared by the CLI tests: run ``gdna`` in-process and check the one-line error contract."""

from typer.testing import CliRunner

from gdna_cli.cli import app

runner = CliRunner()
ERROR_PREFIX = "gdna: error:"  # cli.fail


def run(*args):
    """Invoke the app with these arguments (any objects, passed as strings). Returns (exit code, output)."""
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def assert_one_line_error(code, out, needle, prefix=ERROR_PREFIX):
    """Exit code 2, no traceback, and exactly one line that starts with ``prefix`` and contains ``needle``."""
    assert code == 2, out
    assert "Traceback" not in out
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, out
    assert lines[0].startswith(prefix) and needle in lines[0], out
