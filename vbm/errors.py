"""User-facing errors: one clear line naming the file, the field and what was expected."""
from __future__ import annotations

from pathlib import Path


class VbmError(Exception):
    """A problem with the user's input or settings, not a bug.

    The CLI prints ``str(err)`` on one line and exits non-zero, without a traceback.
    """

    def __init__(self, message: str, path: str | Path | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        parts = []
        if self.path:
            parts.append(self.path)
        if field:
            parts.append(f"field '{field}'")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class InputError(VbmError):
    """A file that is missing, unreadable or malformed."""


class ConfigError(VbmError):
    """A setting or camera/config field with a wrong value or type."""


class DataError(VbmError):
    """Input that is well-formed but cannot give a result (no board found, no matching timestamps...)."""
