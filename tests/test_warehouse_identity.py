"""The published warehouse of the bundled samples is row for row what the reference code
published (issue 14: a refactor keeps behaviour): every view's rows, sorted, hash to the
committed fingerprint (``tests/warehouse_fingerprint.py`` says what is left out and why).

After an intended change of published numbers, regenerate the reference and say why in the
commit: ``.venv/bin/python tests/warehouse_fingerprint.py tests/data/samples_fingerprint.json``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from warehouse_fingerprint import differences, environment

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "data" / "samples_fingerprint.json"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> dict:
    """The fingerprint of the samples processed by this checkout, in a child process (which
    puts polars on one thread and numba's cache in an empty folder before they load)."""
    out = tmp_path_factory.mktemp("fingerprint") / "fingerprint.json"
    subprocess.run([sys.executable, str(HERE / "warehouse_fingerprint.py"), str(out)],
                   check=True, cwd=HERE.parent, timeout=1800)
    return json.loads(out.read_text())


@pytest.mark.parametrize("part", ["samples", "variants"])
def test_published_rows_equal_the_reference(fresh, part):
    ref = json.loads(REFERENCE.read_text())
    if ref["environment"] != environment():
        pytest.skip(f"reference made with {ref['environment']}, this is {environment()}: "
                    "floats are comparable bit for bit on the same libraries and CPU only")
    assert differences(fresh[part], ref[part]) == []
