import subprocess
import sys

from gyrogate import __version__
from gyrogate.cli import main


def test_version(capsys):
    try:
        main(["--version"])
    except SystemExit as exc:
        assert exc.code == 0
    assert __version__ in capsys.readouterr().out


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_entry_point_runs_as_a_module():
    out = subprocess.run(
        [sys.executable, "-m", "gyrogate", "--help"], capture_output=True, text=True, check=True
    )
    assert "sim" in out.stdout and "demo" in out.stdout
