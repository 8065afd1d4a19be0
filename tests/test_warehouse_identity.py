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
    """Bit for bit where the reference was made with these libraries and this CPU; elsewhere
    (a user's clone) the non-float columns exactly and each float column's moments to a
    relative 1e-7: a fastmath kernel's last bits may differ, a changed number does not hide.
    Never skipped."""
    ref = json.loads(REFERENCE.read_text())
    exact = ref["environment"] == environment()
    assert differences(fresh[part], ref[part], exact=exact) == []


def test_the_near_comparison_catches_a_changed_number(fresh):
    """The comparison a user's clone makes (moments, ``exact=False``) fails on one published
    float moved by 1e-5 relative, and passes the reference itself."""
    ref = json.loads(REFERENCE.read_text())["samples"]
    assert differences(fresh["samples"], ref, exact=False) == []
    view = next(v for v, d in ref.items() if d.get("moments"))
    col = next(iter(ref[view]["moments"]))
    bumped = json.loads(json.dumps(ref))
    m = bumped[view]["moments"][col]
    m[1] = m[1] * (1 + 1e-5) + 1e-5
    assert differences(fresh["samples"], bumped, exact=False) == [
        f"{view}: rows differ (columns {col})"]
