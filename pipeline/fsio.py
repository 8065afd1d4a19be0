"""File operations that a crash cannot leave half done: write a new file, then rename it.

Every writer of the warehouse and of the work folders goes through here, so that

* a file at its final name is always whole: it is written under a temporary name in the same
  folder (``.<name>.<random>.tmp``) and renamed over the final name, never rewritten in place;
* durable steps (the store, the generations) are fsynced, the file before its rename and the
  folder after it, so that a power cut cannot leave a committed name over missing bytes
  (``TRACKSTIFF_FSYNC=0`` turns fsync off, e.g. on a scratch disk; process crashes are safe
  without it);
* each step is a fault-injection point (:mod:`pipeline.faults`) for the crash tests: the
  renames, fsyncs and deletes are counted where the OS is called, the writes here.

Temporary files left by a killed process are recognised by :func:`is_tmp` and removed by the
next writer that holds the lock over their folder (``pipeline.warehouse``, ``pipeline.gc``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

from pipeline.faults import point

CHUNK = 8 << 20  # bytes read, hashed and written at a time (8 MiB)


def _fsync_on() -> bool:
    return os.environ.get("TRACKSTIFF_FSYNC", "1") != "0"


def tmp_name(path: Path) -> Path:
    """A fresh temporary name beside ``path`` (same folder, so the rename is atomic)."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")


def is_tmp(path: Path) -> bool:
    """A temporary file of this module or of an older writer (``*.tmp``)."""
    return path.name.endswith(".tmp")


def fsync_file(path: Path) -> None:
    """Flush a written file's bytes to the disk."""
    if not _fsync_on():
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (a rename or new name in it) to the disk."""
    if not _fsync_on():
        return
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def replace(src: Path, dst: Path) -> None:
    """Rename ``src`` over ``dst`` (atomic on one file system)."""
    os.replace(src, dst)


@contextlib.contextmanager
def new_file(path: Path, *, durable: bool = False) -> Iterator[Path]:
    """Write ``path`` as a new file: yield a temporary name beside it, rename it over ``path``
    when the block ends without error (``durable``: fsync first, and the folder after). On an
    error the temporary file is removed and ``path`` is as it was."""
    path = Path(path)
    tmp = tmp_name(path)
    point("write", path)
    try:
        yield tmp
        if durable:
            fsync_file(tmp)
        replace(tmp, path)
        if durable:
            fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: Path, data: bytes, *, durable: bool = False) -> None:
    """``path``'s new content, written as a new file."""
    with new_file(path, durable=durable) as tmp:
        tmp.write_bytes(data)


def write_page(text: str, path: str | Path) -> Path:
    """An HTML page (or any text a user opens) written atomically: the old file or the new
    one at ``path``, never half of one. A missing folder or a refusing file system is one
    line (``TrackstiffError``)."""
    from pipeline.errors import TrackstiffError

    path = Path(path)
    if not path.parent.is_dir():
        raise TrackstiffError(f"{path}: folder {path.parent} does not exist")
    try:
        write_bytes(path, text.encode("utf-8"))
    except OSError as exc:
        raise TrackstiffError(f"{path}: cannot write ({exc.strerror})") from None
    return path


def write_json(path: Path, obj: object, *, durable: bool = False) -> None:
    """``obj`` as indented JSON, written as a new file."""
    write_bytes(path, json.dumps(obj, indent=1, default=str).encode(), durable=durable)


def sha256_file(path: Path) -> tuple[str, int]:
    """(SHA-256 hex, size in bytes) of a file, read a chunk at a time."""
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as fh:
        while chunk := fh.read(CHUNK):
            h.update(chunk)
            n += len(chunk)
    return h.hexdigest(), n


def copy_hashed(src: Path, dst: Path, *, durable: bool = True) -> tuple[str, int]:
    """Copy ``src`` to a new file ``dst`` (never a link: the copy shares no bytes with the
    source) and return the copy's (SHA-256, size), hashed from the file written."""
    return copy_many([(Path(src), Path(dst))], durable=durable)[0]


def copy_many(pairs: list[tuple[Path, Path]], *, durable: bool = True) -> list[tuple[str, int]]:
    """:func:`copy_hashed` for many files: the kernel copies each (``copy_file_range``, no
    bytes through Python) while a helper thread hashes the one copied before and a second
    one fsyncs it, so copying, hashing and flushing overlap. Every ``dst`` is renamed into
    place only once whole (and fsynced, with ``durable``)."""
    from concurrent.futures import ThreadPoolExecutor

    tmps = [tmp_name(dst) for _, dst in pairs]
    try:
        with ThreadPoolExecutor(2, thread_name_prefix="copy-hash") as pool:
            hashed, flushed = [], []
            for (src, dst), tmp in zip(pairs, tmps, strict=True):
                point("write", dst)
                _kernel_copy(src, tmp, dst)
                hashed.append(pool.submit(sha256_file, tmp))
                if durable:
                    flushed.append(pool.submit(fsync_file, tmp))
            sums = [f.result() for f in hashed]
            for f in flushed:
                f.result()
        for (_, dst), tmp in zip(pairs, tmps, strict=True):
            replace(tmp, dst)
        if durable:
            for folder in sorted({dst.parent for _, dst in pairs}):
                fsync_dir(folder)
        return sums
    finally:
        for tmp in tmps:
            tmp.unlink(missing_ok=True)


def _kernel_copy(src: Path, tmp: Path, dst: Path) -> None:
    """Copy the bytes in the kernel (a plain read/write loop where it cannot)."""
    with open(src, "rb") as fin, open(tmp, "wb") as fout:
        left = os.fstat(fin.fileno()).st_size
        half = left // 2
        try:
            while left > 0:
                n = os.copy_file_range(fin.fileno(), fout.fileno(), min(left, 1 << 30))
                if n == 0:
                    break
                left -= n
                if left <= half < left + n:
                    point("half written", dst)
        except OSError:  # not supported between these file systems
            fin.seek(0)
            fout.seek(0)
            fout.truncate()
            shutil.copyfileobj(fin, fout, CHUNK)


def symlink(target: str, link: Path) -> None:
    """Point ``link`` at ``target`` (relative), replacing what was there in one rename."""
    tmp = tmp_name(link)
    os.symlink(target, tmp)
    try:
        replace(tmp, link)
    finally:
        if tmp.is_symlink():
            tmp.unlink()


def remove(path: Path) -> None:
    """Delete a file or a symlink (nothing if absent)."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()


def rmtree(path: Path) -> None:
    """Delete a folder and everything in it (nothing if absent)."""
    shutil.rmtree(path, ignore_errors=True)


def remove_tmp(root: Path, *, skip: tuple[str, ...] = ()) -> list[Path]:
    """Delete every temporary file (:func:`is_tmp`) under ``root``, except below the folders
    named in ``skip``; returns them. Only for a caller holding the lock over ``root``: a
    temporary file there is then a leftover of a killed writer, never one being written."""
    found = []
    if not root.is_dir():
        return found
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if d not in skip]
        for name in filenames:
            p = Path(dirpath) / name
            if is_tmp(p):
                found.append(p)
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
        for name in list(dirnames):  # a temporary symlink to a folder
            p = Path(dirpath) / name
            if is_tmp(p) and p.is_symlink():
                found.append(p)
                p.unlink()
                dirnames.remove(name)
    return found
