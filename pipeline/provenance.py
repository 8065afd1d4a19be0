"""What a result depends on besides its data and options: the library's own code.

Every cache in a work folder (a publication's processing key, the diagnosis's model runs, the
registration linked into them) is keyed on this digest as well as on ``pipeline.__version__``,
so that a changed library re-runs what it may change instead of serving results the new code
would not give. Re-running unchanged code on unchanged data still skips everything.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import schemas

# the library and the table schemas its ingest validates against
SOURCES = (Path(__file__).resolve().parent, Path(schemas.__file__).resolve().parent)
_SUFFIXES = (".py", ".toml")  # the code and the tables shipped with it (thresholds.toml)


@functools.cache
def code_sha256() -> str:
    """SHA-256 (hex) of the ``pipeline`` and ``schemas`` packages' source files: their paths
    relative to the package and their bytes, in sorted order. Computed once per process (~1 MB,
    milliseconds)."""
    h = hashlib.sha256()
    for root in SOURCES:
        h.update(root.name.encode() + b"\0")
        for path in sorted(p for p in root.rglob("*") if p.suffix in _SUFFIXES
                           and "__pycache__" not in p.parts):
            h.update(path.relative_to(root).as_posix().encode() + b"\0")
            h.update(path.read_bytes() + b"\0")
    return h.hexdigest()
