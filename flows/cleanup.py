"""Prefect's temporary server: stopped when a command is interrupted, reaped when killed.

Without a configured server, a flow run starts Prefect's temporary one, a ``uvicorn``
subprocess that Prefect stops at interpreter exit (``atexit``). SIGTERM's default action and
``kill -9`` skip that, leaving the server running. So the commands that start flows:

* :func:`guard` first marks the environment with ``TRACKSTIFF_OWNER_PID`` (the server
  inherits it) and reaps leftovers: a temporary Prefect server whose owner process is gone
  and that uses this process's Prefect home, i.e. one a killed trackstiff left behind;
* SIGTERM then raises ``KeyboardInterrupt`` as SIGINT does, and :func:`stop_servers` stops the
  temporary server before the command exits (the CLI's interrupt path).

Temporary files a killed run leaves are removed by the next writer holding their lock
(``pipeline.warehouse.recover``, the survey lock in ``flows.survey``).
"""

from __future__ import annotations

import contextlib
import os
import signal
from pathlib import Path

OWNER_ENV = "TRACKSTIFF_OWNER_PID"


def process_environ(pid: int) -> dict[str, str]:
    try:
        raw = Path(f"/proc/{pid}/environ").read_bytes()
    except OSError:
        return {}
    out = {}
    for item in raw.split(b"\0"):
        key, sep, value = item.partition(b"=")
        if sep:
            out[key.decode(errors="replace")] = value.decode(errors="replace")
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prefect_home() -> str:
    return os.environ.get("PREFECT_HOME", str(Path.home() / ".prefect"))


def leftover_servers() -> list[int]:
    """Pids of temporary Prefect servers left by dead trackstiff processes of this Prefect
    home (nothing another live process owns, nothing of another home)."""
    found = []
    home = _prefect_home()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        env = process_environ(int(entry.name))
        owner = env.get(OWNER_ENV, "")
        if (env.get("PREFECT__SERVER_EPHEMERAL") == "1" and owner.isdigit()
                and env.get("PREFECT_HOME", str(Path.home() / ".prefect")) == home
                and int(owner) != os.getpid() and not alive(int(owner))):
            found.append(int(entry.name))
    return found


def reap_leftovers() -> list[int]:
    """Stop the leftover servers (SIGTERM); returns their pids."""
    pids = leftover_servers()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    return pids


def _sigterm(signum, frame) -> None:
    raise KeyboardInterrupt("SIGTERM")


def guard() -> list[int]:
    """Before a command starts flows: own the servers it starts, reap a killed run's, and
    make SIGTERM interrupt like SIGINT. Returns the pids reaped."""
    os.environ[OWNER_ENV] = str(os.getpid())
    reaped = reap_leftovers()
    with contextlib.suppress(ValueError):  # not the main thread (a test's): leave it
        signal.signal(signal.SIGTERM, _sigterm)
    return reaped


def stop_servers() -> None:
    """Stop every temporary Prefect server this process started."""
    import sys

    server_mod = sys.modules.get("prefect.server.api.server")
    if server_mod is None:  # Prefect never started one
        return
    for server in list(server_mod.SubprocessASGIServer._instances.values()):
        with contextlib.suppress(Exception):
            server.stop()
