"""Deterministic fault injection for the crash tests, in the style of SQLite's and DuckDB's.

Armed, it counts the operations a crash could cut in two, on paths under a root folder:

* the file-system calls that commit or destroy (``os.replace``, ``os.rename``, ``os.fsync``,
  ``os.unlink``/``os.remove``, ``os.rmdir``, ``os.link``, ``os.symlink``, ``shutil.rmtree``),
  wrapped while armed (as a VFS shim would), whoever calls them;
* the explicit :func:`point` calls of :mod:`pipeline.fsio` where a new file's bytes start
  and are half written, and where a catalogue is being built.

Unarmed (the default) nothing is wrapped and :func:`point` is one attribute test. Armed by
``TRACKSTIFF_FAULT`` (with ``TRACKSTIFF_FAULT_ROOT``, at import) or :func:`arm`:

* ``kill:N``: the N-th point ends the process at once with ``os._exit(KILLED)``: no
  ``finally``, no ``atexit``, no flush, as ``kill -9`` would (tests/test_faults.py);
* ``census:FILE``: every point is appended to FILE, one a line: how many an operation has.
"""

from __future__ import annotations

import os
import shutil

KILLED = 137  # the exit status of a process ended by SIGKILL, as a shell reports it
ENV, ROOT_ENV = "TRACKSTIFF_FAULT", "TRACKSTIFF_FAULT_ROOT"
_WRAPPED = {os: ("replace", "rename", "fsync", "unlink", "remove", "rmdir", "link", "symlink"),
            shutil: ("rmtree",)}


class _State:
    armed = False
    kill_at = 0
    census: str | None = None
    root: str | None = None
    count = 0
    originals: dict = {}


_S = _State()


def arm(spec: str | None, root: str | os.PathLike | None = None) -> None:
    """Arm (``kill:N``, ``census:FILE``), counting only paths under ``root`` (None: all), or
    disarm (``spec`` None or ""). The count restarts."""
    _unwrap()
    _S.count, _S.kill_at, _S.census, _S.armed = 0, 0, None, False
    _S.root = os.path.abspath(root) + os.sep if root else None
    if not spec:
        return
    kind, _, arg = spec.partition(":")
    if kind == "kill" and arg.isdigit() and int(arg) > 0:
        _S.kill_at = int(arg)
    elif kind == "census" and arg:
        _S.census = arg
    else:
        raise ValueError(f"{ENV}={spec!r}: expected kill:N (N >= 1) or census:FILE")
    _S.armed = True
    _wrap()


def point(name: str, path: str | os.PathLike | int | None = None) -> None:
    """An injection point: ``name`` says what is about to happen, ``path`` on what."""
    if not _S.armed:
        return
    if isinstance(path, int):  # fsync of a descriptor: the file it is open on
        try:
            path = os.readlink(f"/proc/self/fd/{path}")
        except OSError:
            path = None
    if path is not None:
        path = os.path.abspath(os.fspath(path))
        if _S.root is not None and not path.startswith(_S.root):
            return
    _S.count += 1
    if _S.census is not None:
        where = "" if path is None else " " + path.removeprefix(_S.root or "")
        with open(_S.census, "a") as fh:
            fh.write(f"{name}{where}\n")
    elif _S.count == _S.kill_at:
        os._exit(KILLED)


def _wrap() -> None:
    for module, names in _WRAPPED.items():
        for name in names:
            original = getattr(module, name)
            _S.originals[(module, name)] = original

            def shim(*args, _f=original, _n=name, **kwargs):
                point(_n, args[-1] if _n in ("replace", "rename", "link", "symlink") and
                      len(args) >= 2 else args[0] if args else None)
                return _f(*args, **kwargs)

            setattr(module, name, shim)


def _unwrap() -> None:
    for (module, name), original in _S.originals.items():
        setattr(module, name, original)
    _S.originals.clear()


if os.environ.get(ENV):
    arm(os.environ[ENV], os.environ.get(ROOT_ENV))
