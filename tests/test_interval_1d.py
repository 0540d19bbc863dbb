"""``skyscene interval`` (experiments.interval_1d): bad input ends in one line and a non-zero exit."""

from __future__ import annotations

import subprocess
import sys

import pytest

from experiments.cli import main


@pytest.mark.parametrize("argv, needle", [
    (["--particles", "0"], "--particles"),
    (["--draws", "-1"], "--draws"),
    (["--chains", "two"], "--chains"),
    (["--bogus"], "--bogus"),
])
def test_bad_option_is_one_line_and_exit_2(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["interval", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    # argparse reports unknown options from the top-level parser ("skyscene: error: ...").
    assert err.count("\n") == 1 and needle in err and err.startswith("skyscene") and "error:" in err


def test_out_that_is_a_file_is_a_user_error(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("not a folder")
    assert main(["interval", "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a directory" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # nothing else written


def test_process_exit_without_traceback():
    proc = subprocess.run([sys.executable, "-m", "experiments.cli", "interval", "--particles", "0"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.strip().count("\n") == 0
    assert proc.stdout == ""


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["interval", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in ("--particles", "--draws", "--warmup", "--chains", "--seed", "--out"):
        assert option in out
