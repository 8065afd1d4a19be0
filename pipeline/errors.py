"""User-facing errors: each renders as one line naming the file, and the row and column if any."""

from __future__ import annotations

import errno
from pathlib import Path


class TrackstiffError(Exception):
    """An error caused by the input or the command line, reported as one line, no traceback."""


class SurveyError(TrackstiffError):
    """A survey that cannot be processed at all.

    ``file`` is the offending file (or folder); ``row`` is its line number (header = 1).
    """

    def __init__(
        self,
        file: str | Path,
        message: str,
        row: int | None = None,
        column: str | None = None,
    ) -> None:
        self.file = str(file)
        self.message = message
        self.row = row
        self.column = column
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.file
        if self.row is not None:
            where += f", line {self.row}"
        if self.column is not None:
            where += f", column {self.column}"
        return f"{where}: {self.message}"


class FileSystemError(TrackstiffError):
    """The file system refused a write: read-only or not permitted (``exit_code`` 2, the
    user's to fix: another warehouse), or full (1: the survey could not be processed)."""

    def __init__(self, message: str, exit_code: int) -> None:
        self.exit_code = exit_code
        super().__init__(message)


_REFUSED = {errno.EROFS: True, errno.EACCES: True, errno.EPERM: True, errno.ENOSPC: False,
            errno.EDQUOT: False, errno.EFBIG: False}
_SAYS = {"Read-only file system": True, "Permission denied": True,
         "No space left on device": False, "Disk quota exceeded": False}


def system_problem(exc: BaseException) -> FileSystemError | None:
    """``exc`` as one line if it is the file system refusing a write (an ``OSError`` with its
    errno, or a DuckDB / Arrow error that says so), else None (a bug: let it show)."""
    if isinstance(exc, OSError) and exc.errno in _REFUSED:
        where = f"{exc.filename}: " if exc.filename else ""
        return FileSystemError(f"{where}{exc.strerror}", 2 if _REFUSED[exc.errno] else 1)
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    for says, refused in _SAYS.items():
        if says in text:
            return FileSystemError(text, 2 if refused else 1)
    return None
