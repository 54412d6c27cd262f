"""The one exception type a user sees.

Every user-facing failure is raised as :class:`HippolocError` with a message that names the
file (and key or line) and the problem; the command line prints it as one line and exits
non-zero, never with a traceback.
"""

from __future__ import annotations

from pathlib import Path


class HippolocError(Exception):
    """A problem with the user's input, reported as one line."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        super().__init__(f"{self.path}: {message}" if path is not None else message)
