"""The one error type a user sees: a one-line message and exit status 2, never a traceback."""


class UserError(Exception):
    """Bad input from a person (argument, config, file). The CLI prints `str(err)` and exits 2."""

    exit_code = 2
