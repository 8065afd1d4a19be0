"""The published warehouse of the bundled samples is row for row what the reference code
published (issue 14: a refactor keeps behaviour): every view's rows, sorted, hash to the
committed fingerprint (``tests/warehouse_fingerprint.py`` says what is left out and why).

After an intended change of published numbers, regenerate the reference and say why in the
commit: ``POLARS_MAX_THREADS=1 .venv/bin/python tests/warehouse_fingerprint.py
tests/data/samples_fingerprint.json``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from warehouse_fingerprint import differences, environment

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "data" / "samples_fingerprint.json"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> dict:
    """The fingerprint of the samples processed by this checkout, in a child process: polars
    on one thread there (it reads POLARS_MAX_THREADS once, when it loads)."""
    out = tmp_path_factory.mktemp("fingerprint") / "fingerprint.json"
    env = {**os.environ, "POLARS_MAX_THREADS": "1"}
    subprocess.run([sys.executable, str(HERE / "warehouse_fingerprint.py"), str(out)],
                   check=True, env=env, cwd=HERE.parent, timeout=900)
    return json.loads(out.read_text())


@pytest.mark.parametrize("part", ["samples", "variants"])
def test_published_rows_equal_the_reference(fresh, part):
    ref = json.loads(REFERENCE.read_text())
    if ref["environment"] != environment():
        pytest.skip(f"reference made with {ref['environment']}, this is {environment()}: "
                    "floats are comparable bit for bit on the same libraries and CPU only")
    assert differences(fresh[part], ref[part]) == []
