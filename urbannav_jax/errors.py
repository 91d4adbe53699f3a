"""The project's base error for problems with a user's input, and how entry points show it.

The command-line entry points print a ``UserError`` as one line (``error: ...``) and exit with
code 2; anything else is a bug and keeps its traceback. ``--debug`` (or ``URBANNAV_DEBUG=1``)
shows the traceback of a user error too. Standard library only: every entry point imports this.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

DEBUG_FLAG = "--debug"
DEBUG_ENV = "URBANNAV_DEBUG"
EXIT_USER_ERROR = 2


class UserError(Exception):
    """A problem with the user's input (file, key, value): shown as one line, exit code 2."""


# An OS error about a path the user named (a missing run directory, an unreadable file) is the
# user's input too; its message already names the path.
PATH_ERRORS: tuple[type[OSError], ...] = (FileNotFoundError, NotADirectoryError, IsADirectoryError,
                                          PermissionError)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with its usage errors on one line: ``error: PROG: MESSAGE (see PROG --help)``.

    argparse prints the whole usage block (several lines for a command with many options) before
    its error; every command reports bad input as one line, exit 2, and this is that line for
    flags and positional arguments. Subparsers inherit the class.
    """

    def error(self, message: str) -> NoReturn:
        print(f"error: {self.prog}: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)


def one_line(error: BaseException) -> str:
    """The error's message on one line (a YAML parser's multi-line report joined with ' | ')."""
    if isinstance(error, OSError) and error.filename is not None and error.strerror:
        text = f"{error.filename}: {error.strerror}"
    else:
        text = str(error) or type(error).__name__
    return " | ".join(line.strip() for line in text.splitlines() if line.strip())


def debug_requested(argv: Sequence[str]) -> tuple[bool, list[str]]:
    """(show tracebacks?, argv without ``--debug``)."""
    argv = list(argv)
    flag = DEBUG_FLAG in argv
    env = os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")
    return flag or env, [a for a in argv if a != DEBUG_FLAG]


def run_command(main: Callable[[list[str]], int | None], argv: Sequence[str] | None = None) -> NoReturn:
    """Run a command's ``main(argv)`` and exit: its return code, or 2 with one ``error:`` line."""
    debug, argv = debug_requested(sys.argv[1:] if argv is None else argv)
    try:
        code = main(argv)
    except (UserError, *PATH_ERRORS) as e:
        if debug:
            raise
        print(f"error: {one_line(e)}", file=sys.stderr)
        sys.exit(EXIT_USER_ERROR)
    sys.exit(code or 0)
