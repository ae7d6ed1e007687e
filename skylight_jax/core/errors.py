"""The package's one user-error type.

`ConfigError` is raised for anything a user can fix: an unknown key, a value out of range, a
configuration that cannot fit in memory or in int32 indices, an output location that cannot be
written or must not be replaced. The CLI turns it (and only it) into one line on stderr and
exit status 2; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A key, value or output location that cannot be used; the message is one line."""


class OutputExistsError(ConfigError):
    """The output location exists and may not be replaced."""


def one_line(e: BaseException | str) -> str:
    """`e`'s message with every run of whitespace (newlines included) collapsed to a space."""
    return " ".join(str(e).split())
