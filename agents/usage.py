"""User errors of the ``auvform evaluate`` / ``auvform report`` commands: one line on stderr, exit status 2.

A :class:`UserError` (or an argparse error, through :class:`ArgumentParser`) raised by a command's
body becomes ``PROG: error: MESSAGE`` and exit status 2, with no traceback unless ``--debug``.
"""

from __future__ import annotations

import argparse
import sys


class UserError(ValueError):
    """A bad argument or input file of a command (not a bug): one line on stderr, exit status 2."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors raise :class:`UserError` instead of printing usage and exiting."""

    def error(self, message):
        raise UserError(message)


def run_cli(prog: str, argv, body) -> int:
    """``body(argv)``; a :class:`UserError` prints one ``PROG: error: ...`` line and returns 2 (``--debug``: raise)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return body(argv)
    except UserError as exc:
        if "--debug" in argv:
            raise
        print(f"{prog}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
