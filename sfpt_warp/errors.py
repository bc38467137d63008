"""User-facing errors: one exception type that the CLI turns into a clear message and exit 2."""

from __future__ import annotations


class InputError(ValueError):
    """Bad user input: a missing or broken file, NaN coordinates, mismatched meshes, ...

    The message names the file (when there is one), says what is wrong and what to do.
    """

    def __init__(self, message: str, path: str | None = None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)
