"""The one error type for a user's mistake in an input file or argument."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad user input: names the file, the JSON path (or field) and what was expected.

    The command line prints ``str(error)`` on one line and exits with code 2.
    """

    def __init__(self, file: str | Path | None, path: str, message: str):
        self.file = None if file is None else str(file)
        self.path = path
        self.message = message
        where = self.file or "<input>"
        if path:
            where += f": {path}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self) -> tuple[type, tuple[str | None, str, str]]:
        # Rebuilt from its three fields, so the error crosses a process pool (popup evaluate's workers).
        return (type(self), (self.file, self.path, self.message))
