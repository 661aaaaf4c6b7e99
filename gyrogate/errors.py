"""The root of the project's exceptions, and the errors the command line turns into exit code 2.

Every error gyrogate raises on purpose derives from `GyrogateError`, so a caller that wants
"anything of ours, not a bug" has one type to name. Families keep a builtin second base where
callers of the standard library already expect one (a checksum failure is a `ValueError`, a
modem socket failure an `OSError`), so the root adds a type without taking one away.
"""


class GyrogateError(Exception):
    """Base of every error gyrogate raises on purpose."""


class UsageError(GyrogateError):
    """Bad arguments, a bad file or a bad configuration: the user can fix it."""
