"""The `dpn` command: every subcommand is listed and answers --help."""

from __future__ import annotations

import subprocess
import sys

import pytest

from dpn.cli import registry


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dpn", *args], capture_output=True, text=True, timeout=120)


def test_help_lists_every_subcommand() -> None:
    result = run("--help")
    assert result.returncode == 0
    for name in registry():
        assert name in result.stdout


@pytest.mark.parametrize("name", sorted(registry()))
def test_each_subcommand_has_help(name: str) -> None:
    result = run(name, "--help")
    assert result.returncode == 0, result.stderr
    assert "usage" in result.stdout.lower()


def test_unknown_subcommand_is_a_clear_error() -> None:
    result = run("frobnicate")
    assert result.returncode == 2
    assert "invalid choice" in result.stderr and "Traceback" not in result.stderr
