"""Kiln's exceptions.

`InputError` is what a user can cause and fix (a corrupt photo, too few photos, a bad parameter):
its message says what was wrong and what to do, and the API maps it to a 4xx. `TransientError`
is worth retrying (a lost connection, a busy store). Anything else is a bug.
"""


class KilnError(Exception):
    """Base of every error Kiln raises on purpose."""


class InputError(KilnError):
    """The user's input is wrong; the message says what and how to fix it."""


class ConfigError(InputError):
    """A configuration key or value is invalid."""


class TransientError(KilnError):
    """A failure that may go away when retried."""


class ArtifactNotFound(KilnError):
    """An artifact-store key does not exist."""

    def __init__(self, key: str):
        super().__init__(f"no artifact at {key!r}")
        self.key = key
