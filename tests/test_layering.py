"""The import layering (``tests/layering.py``: seven layers, lowest first) holds: no module
imports a higher layer, no unit is left unplaced, there are no cycles between units nor between
the modules of ``pipeline.steps``, whose shared modules import no step; no private name
crosses modules; and docs/architecture.md lists the layering as it is."""

from __future__ import annotations

import layering
import pytest


def test_no_import_runs_upward():
    assert layering.upward_imports() == []


def test_every_unit_is_placed_in_a_layer_once():
    placed = [u for _, _, units in layering.LAYERS for u in units]
    assert len(placed) == len(set(placed))
    assert sorted(set(layering.unit_graph()) - set(placed)) == []


def test_no_cycles_between_units_or_between_steps():
    assert layering.cycles(layering.unit_graph()) == []
    assert layering.cycles(layering.steps_graph()) == []


def test_the_steps_shared_modules_import_no_step():
    graph = layering.steps_graph()
    assert {m: sorted(graph[m] - set(layering.STEPS_SHARED))
            for m in layering.STEPS_SHARED} == {m: [] for m in layering.STEPS_SHARED}


@pytest.mark.parametrize("importers", [("pipeline", "flows", "trackstiff"), ("tests", "bench")])
def test_no_private_name_crosses_modules(importers):
    """A helper another module calls has a public name (``from x import _y``, ``x._y`` and
    ``x._private_module`` are refused; a package's own modules may import its private
    modules)."""
    assert layering.private_uses(importers) == []


def test_the_checks_catch_what_they_refuse(tmp_path, monkeypatch):
    """On a small tree: an upward import, a private name imported and one used as an
    attribute, a private module imported from outside its package."""
    for rel, text in {
        "pipeline/__init__.py": "",
        "pipeline/errors.py": "import flows.x\n\n\ndef _helper():\n    pass\n",
        "pipeline/ingest/__init__.py": "from pipeline.ingest._pipe import Background\n",
        "pipeline/ingest/_pipe.py": "class Background:\n    pass\n",
        "pipeline/survey.py": "from pipeline import errors\nfrom pipeline.errors import _helper"
                              "\nfrom pipeline.ingest._pipe import Background\nerrors._helper()\n",
        "flows/__init__.py": "", "flows/x.py": "",
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    monkeypatch.setattr(layering, "REPO", tmp_path)
    assert layering.upward_imports() == [
        "pipeline/errors.py:1 imports flows.x (flows)",
        "pipeline/survey.py:3 imports pipeline.ingest._pipe (measurements)"]
    assert layering.private_uses(("pipeline",)) == [
        "pipeline/survey.py:2 imports pipeline.errors._helper",
        "pipeline/survey.py:3 imports from pipeline.ingest._pipe",
        "pipeline/survey.py:4 uses pipeline.errors._helper"]


def test_architecture_md_lists_the_layering_as_it_is():
    """Regenerate with ``.venv/bin/python tests/layering.py``."""
    assert layering.documented() == layering.render()
