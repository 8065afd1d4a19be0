"""Shared fixtures. Prefect gets its own home and no telemetry (README "Running offline")."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

_PREFECT_HOME = tempfile.mkdtemp(prefix="trackstiff-prefect-")
os.environ.setdefault("PREFECT_HOME", _PREFECT_HOME)
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
os.environ.setdefault("TRACKSTIFF_CACHE", str(Path(tempfile.gettempdir()) / "trackstiff-cache"))

import json  # noqa: E402

import pytest  # noqa: E402

# Prefect loaded now, while pytest's session-wide capture is sys.stderr: its console log handler
# keeps the stream it was made with, and a test's capsys stream is closed after that test (a
# later flow's log line would then fail on "I/O operation on closed file", and recurse)
import flows.survey  # noqa: E402,F401

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "tests" / "fixtures" / "outside"  # tests/fixtures/outside/README.md
EXAMPLE_ID = "HO-A6687EE305"


@pytest.fixture(scope="session")
def example_dir() -> Path:
    """The outside generator's survey (a fixture the project did not write), carried in the
    repository so that every test runs on every clone."""
    path = EXAMPLES / EXAMPLE_ID
    if not (path / "survey.toml").is_file():
        pytest.fail(f"{path}: the outside fixture is missing from this checkout")
    return path


@pytest.fixture(scope="session")
def example_truth(example_dir: Path) -> dict:
    return json.loads((example_dir.parent / f"{EXAMPLE_ID}.truth.json").read_text())


@pytest.fixture(scope="session")
def prefect_harness():
    """One temporary Prefect backend for the whole session (12-15 s once)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield
