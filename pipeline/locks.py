"""Locks of a warehouse: one for its writers, one per survey for the work on that survey.

Both are ``flock`` locks on files that are never deleted (deleting a lock file someone waits
on would let a third process lock a new file beside them). The kernel drops a lock when its
holder dies, even by ``kill -9``, so no lock outlives its process.

* ``<W>/.lock``: publish, gc and repair hold it exclusively; verify holds it shared.
* ``<W>/_work/.locks/<survey_id>.lock``: a run (or diagnose) of one survey holds it from its
  start to its publication; a second run of the same survey waits for it (saying so once), so
  the two never write the same work files.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Callable, Iterator
from pathlib import Path

WRITER_LOCK = ".lock"


def _open(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    return open(path, "a")


@contextlib.contextmanager
def _flock(path: Path, mode: int, *, wait: bool = True,
           on_wait: Callable[[], None] | None = None) -> Iterator[bool]:
    """Hold ``flock(mode)`` on ``path``; yields False at once if ``wait`` is False and the lock
    is held elsewhere. ``on_wait`` is called once before blocking."""
    with _open(path) as fh:
        try:
            fcntl.flock(fh, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            if not wait:
                yield False
                return
            if on_wait is not None:
                on_wait()
            fcntl.flock(fh, mode)
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@contextlib.contextmanager
def writer_lock(warehouse: Path, *, shared: bool = False) -> Iterator[None]:
    """The warehouse's writer lock (``shared``: a verifier's, excluding writers only)."""
    Path(warehouse).mkdir(parents=True, exist_ok=True)
    mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    with _flock(Path(warehouse) / WRITER_LOCK, mode):
        yield


def survey_lock_path(warehouse: Path, survey_id: str) -> Path:
    return Path(warehouse) / "_work" / ".locks" / f"{survey_id}.lock"


@contextlib.contextmanager
def survey_lock(warehouse: Path, survey_id: str, *, wait: bool = True,
                on_wait: Callable[[], None] | None = None) -> Iterator[bool]:
    """One survey's lock: yields True once held (False at once if ``wait`` is False and another
    process holds it). ``on_wait`` is told once if it has to wait."""
    with _flock(survey_lock_path(warehouse, survey_id), fcntl.LOCK_EX, wait=wait,
                on_wait=on_wait) as held:
        yield held


def is_locked(path: Path) -> bool:
    """Whether another open file description holds a lock on ``path`` (for the leak checks)."""
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
