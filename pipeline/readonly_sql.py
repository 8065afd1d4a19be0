"""``trackstiff sql``: one read-only statement over the warehouse's own views and files.

The guard is DuckDB's own, in layers (docs/reliability.md):

1. DuckDB's parser (``duckdb.extract_statements``) must find exactly one statement, and of a
   kind that only reads (``SELECT``, which covers ``FROM``, ``WITH``, ``SHOW``, ``DESCRIBE``
   and ``SUMMARIZE``, or ``EXPLAIN``). ``COPY``, ``EXPORT``, ``ATTACH``, ``CREATE``,
   ``INSERT``, ``DELETE``, ``SET``, ``LOAD``, ``CALL``, ``PRAGMA``... are refused unrun.
2. The catalogue is attached ``READ_ONLY`` in a fresh in-memory instance whose own
   in-memory database is detached: there is no writable catalogue to create anything in.
3. ``enable_external_access = false`` with ``allowed_directories`` = the warehouse's store
   and its ``data/`` mirror: no other file can be read (``read_csv('/etc/passwd')``,
   ``glob('/**')``, another database), nothing can be fetched or installed; extensions do
   not auto-load. ``lock_configuration = true``: no statement can give any of it back.
4. DuckDB's temporary files (a big sort's spill) go to a private folder outside the
   warehouse, removed afterwards.

Layer 1 alone stops every write; the others make a statement that slipped past it (a DuckDB
that parsed something new as ``SELECT``) still unable to read or write outside its files.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import duckdb

from pipeline.errors import TrackstiffError
from pipeline.warehouse import MIRROR, ROOT_VARIABLE, STORE, catalogue_path

READING = ("SELECT", "EXPLAIN")  # statement types that only read


def check_statement(query: str) -> None:
    """Refuse, in one line, anything but a single reading statement (DuckDB's parser)."""
    try:
        statements = duckdb.extract_statements(query)
    except duckdb.Error as exc:
        raise TrackstiffError(f"SQL error: {str(exc).splitlines()[0]}") from None
    if len(statements) != 1:
        raise TrackstiffError(f"the warehouse is read-only: one statement at a time "
                              f"(found {len(statements)})")
    kind = statements[0].type.name
    if kind not in READING:
        raise TrackstiffError(f"the warehouse is read-only: {kind} statements are not allowed "
                              "(one SELECT at a time)")


@contextmanager
def readonly_connection(warehouse: str | Path) -> Iterator[duckdb.DuckDBPyConnection]:
    """A connection that can read the warehouse's views and files and nothing else."""
    warehouse = Path(warehouse).resolve()
    path = catalogue_path(warehouse)
    spill = Path(tempfile.mkdtemp(prefix="trackstiff-sql-"))
    con = duckdb.connect(":memory:", config={
        "autoload_known_extensions": False, "autoinstall_known_extensions": False,
        "allow_community_extensions": False, "temp_directory": str(spill)})
    try:
        con.execute(f"ATTACH '{_esc(path)}' AS trackstiff (READ_ONLY)")
        con.execute("USE trackstiff")
        con.execute("DETACH memory")
        con.execute(f"SET VARIABLE {ROOT_VARIABLE} = '{_esc(warehouse)}'")
        allowed = ", ".join(f"'{_esc(warehouse / d)}/'" for d in (STORE, MIRROR))
        con.execute(f"SET allowed_directories = [{allowed}]")
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
        yield con
    finally:
        con.close()
        shutil.rmtree(spill, ignore_errors=True)


def _esc(path: Path | str) -> str:
    return str(path).replace("'", "''")


def run(con: duckdb.DuckDBPyConnection, query: str) -> duckdb.DuckDBPyRelation | None:
    """Run one checked statement; a refusal or an SQL error is one-line TrackstiffError."""
    check_statement(query)
    try:
        return con.sql(query)
    except duckdb.PermissionException as exc:
        raise TrackstiffError(f"not allowed: {str(exc).splitlines()[0]} (the warehouse is "
                              "read-only and only its own files can be read)") from None
    except duckdb.Error as exc:
        raise TrackstiffError(f"SQL error: {str(exc).splitlines()[0]}") from None
