"""The project's base error for problems with a user's input.

The command-line entry points print a ``UserError`` as one line (``error: ...``) and exit with
code 2; anything else is a bug and keeps its traceback.
"""


class UserError(Exception):
    """A problem with the user's input (file, key, value): shown as one line, exit code 2."""
