"""Errors the command line turns into exit code 2 with a one-line reason."""


class UsageError(Exception):
    """Bad arguments, a bad file or a bad configuration: the user can fix it."""
