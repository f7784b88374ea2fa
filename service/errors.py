"""Errors the shell turns into a one-line message and exit status 2."""

from __future__ import annotations

__all__ = ["CliError"]


class CliError(Exception):
    """A bad argument or a bad input file: the message names the problem.

    ``splinegon`` prints ``splinegon <command>: error: <message>`` and exits 2.
    """
