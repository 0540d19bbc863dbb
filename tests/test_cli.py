"""The command line: every command has --help; user errors are one line, non-zero, no traceback."""

import subprocess
import sys

import pytest

from experiments.cli import COMMANDS, SIMULATE, build_parser, main

ALL_COMMANDS = [[name] for name in COMMANDS] + [["simulate", name] for name in SIMULATE]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for name in [*COMMANDS, "simulate"]:
        assert name in out


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=" ".join)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_unknown_command_is_one_line_error():
    result = run_cli("fly-to-the-moon")
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_parser_builds_without_side_effects(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    build_parser()
    assert list(tmp_path.iterdir()) == []
