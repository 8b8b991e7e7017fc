"""The command line: help on every subcommand, clear errors without tracebacks."""

import subprocess
import sys

import pytest

from skyfix.cli import build_parser, main


def subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_top_level_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for name in ("validate", "plan"):
        assert name in out


@pytest.mark.parametrize("name", subcommands())
def test_every_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    assert "usage: skyfix " + name in capsys.readouterr().out


def test_user_error_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "survey.toml"
    bad.write_text("name = 3\n")
    r = subprocess.run([sys.executable, "-m", "skyfix", "validate", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert f"{bad}: key 'name': expected a string, got 3" in r.stderr


def test_plan_prints_a_grid_that_grows_away_from_the_sites(capsys):
    assert main(["plan", "--site", "0,0", "--site", "150,0", "--step-m", "500", "--extent-m", "1000"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    centre_row = [float(x) for x in rows[2][1:]]
    assert centre_row[2] < centre_row[1] < centre_row[0]
