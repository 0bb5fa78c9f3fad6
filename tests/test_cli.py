import subprocess
import sys

from closecap import cli
from closecap.errors import CloseCapError


def test_help_lists_program(capsys):
    assert cli.main([]) == 2
    assert "closecap" in capsys.readouterr().out


def test_user_error_is_one_line_and_nonzero(monkeypatch, capsys):
    def boom(args):
        raise CloseCapError("no such file", path="x.json", fix="check the path")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    sub = next(a for a in parser._actions if a.dest == "command")
    p = sub.add_parser("boom")
    p.set_defaults(func=boom)
    assert cli.main(["boom"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "x.json" in err and "check the path" in err


def test_module_entry_point_runs():
    out = subprocess.run(
        [sys.executable, "-m", "closecap", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "closecap" in out.stdout


def test_run_help_has_no_none_defaults(capsys):
    """--help of run shows no "(default: None)" (issue #19): unset options say nothing."""
    import pytest

    from closecap import cli

    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = capsys.readouterr().out
    assert "default: None" not in text and "default: False" not in text
    assert "--keep-people" in text
