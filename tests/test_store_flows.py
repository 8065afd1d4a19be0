"""The store through the Prefect flow and the CLI process: the same survey run twice at once,
``--force`` after damage, SIGTERM and ``kill -9`` of a run."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import polars as pl
import pytest

from flows import cleanup
from pipeline.verify import repair, verify
from pipeline.warehouse import connect_readonly, read_manifest

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "data_samples" / "TS-CLEAN"


def _stiffness(wh: Path) -> pl.DataFrame:
    con = connect_readonly(wh)
    try:
        return con.sql("select rail, sample, u_MPa, KE_kN_per_mm from stiffness order by all"
                       ).pl()
    finally:
        con.close()


@pytest.mark.usefixtures("prefect_harness")
def test_same_survey_twice_at_once_then_force_after_damage(tmp_path):
    """Two runs of one survey at once: the second waits for the first, then finds it
    published (no "Couldn't deserialize thrift"). Then the published file and its work copy
    are damaged: ``--force`` recomputes from the raw inputs, and the publication is whole."""
    from flows.survey import process_survey

    wh = tmp_path / "wh"
    states = []

    def one():
        states.append(process_survey(str(SAMPLE), str(wh), simulate=False, return_state=True))

    threads = [threading.Thread(target=one) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    assert all(not s.is_failed() for s in states), [s.message for s in states]
    assert sorted(s.result()["status"] for s in states) == ["published", "skipped"]
    clean = _stiffness(wh)
    entry = read_manifest(wh)["surveys"]["TS-CLEAN"]
    f = entry["files"]["stiffness"][0]
    for path in (wh / f["path"], wh / f["source"]):  # the published copy and the work file
        data = bytearray(path.read_bytes())
        data[len(data) // 2: len(data) // 2 + 64] = bytes(64)  # 64 zeroed bytes
        path.write_bytes(bytes(data))
    assert [p.kind for p in verify(wh)] == ["damaged"]
    state = process_survey(str(SAMPLE), str(wh), simulate=False, force=True, return_state=True)
    assert state.result()["status"] == "published"
    assert _stiffness(wh).equals(clean)
    old = f"_store/TS-CLEAN/{entry['publication']}/"  # kept for open readers, still damaged
    assert [p.path for p in verify(wh)] == [f"{old}stiffness.parquet"]
    # its work file, recomputed by --force, has the recorded bytes again: put back
    assert repair(wh).restored == [f"{old}stiffness.parquet"]
    assert verify(wh) == []
    assert sorted(p.name for p in (wh / "_work" / "TS-CLEAN").iterdir()) == [entry["key"][:16]]


def _start_run(tmp_path: Path) -> tuple[subprocess.Popen, int]:
    """``trackstiff run`` in its own process and Prefect home; returns it and its server."""
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect")}
    env.pop("PREFECT_API_URL", None)
    proc = subprocess.Popen([sys.executable, "-m", "trackstiff.cli", "run", str(SAMPLE),
                             "--warehouse", str(tmp_path / "wh")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                e = cleanup.process_environ(int(entry.name))
                if (e.get(cleanup.OWNER_ENV) == str(proc.pid)
                        and e.get("PREFECT__SERVER_EPHEMERAL") == "1"):
                    return proc, int(entry.name)
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.kill()
    pytest.fail("the run's temporary Prefect server never appeared")


def _gone(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not cleanup.alive(pid) or Path(f"/proc/{pid}/status").read_text().find(
                "State:\tZ") >= 0:
            return True
        time.sleep(0.2)
    return False


def test_sigterm_stops_the_run_and_its_prefect_server(tmp_path):
    proc, server = _start_run(tmp_path)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert "trackstiff: interrupted (SIGTERM)" in err.decode().splitlines()
    assert _gone(server, 20)


def test_kill_9_leftovers_are_reaped_at_the_next_start(tmp_path, monkeypatch):
    proc, server = _start_run(tmp_path)
    proc.kill()
    proc.wait(30)
    assert cleanup.alive(server)  # kill -9 skips every cleanup: the server is left running
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    assert cleanup.leftover_servers() == [server]
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "another-home"))
    assert cleanup.leftover_servers() == []  # another home's servers are not ours to stop
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    assert cleanup.reap_leftovers() == [server]
    assert _gone(server, 20)
    shutil.rmtree(tmp_path / "wh", ignore_errors=True)
