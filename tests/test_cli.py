"""The console script exists, every subcommand has --help, and bad input exits 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from service.cli import COMMANDS


def run(*args):
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True, text=True)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help(name):
    r = run(name, "--help")
    assert r.returncode == 0, r.stderr
    assert "usage" in r.stdout


def test_unknown_command_exits_2():
    assert run("no-such-command").returncode == 2
