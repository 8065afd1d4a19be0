"""The code is part of every cache key: an upgraded library re-runs, unchanged code skips."""

from __future__ import annotations

import shutil

from pipeline import chain, provenance
from pipeline.steps import options as step_options


def _digest_of(pkg, monkeypatch) -> str:
    monkeypatch.setattr(provenance, "SOURCES", (pkg,))
    provenance.code_sha256.cache_clear()
    try:
        return provenance.code_sha256()
    finally:
        provenance.code_sha256.cache_clear()


def test_code_digest_follows_the_source_and_nothing_else(tmp_path, monkeypatch):
    pkg = tmp_path / "pipeline"
    shutil.copytree(provenance.SOURCES[0], pkg,
                    ignore=shutil.ignore_patterns("__pycache__", "synth", "report"))
    first = _digest_of(pkg, monkeypatch)
    assert _digest_of(pkg, monkeypatch) == first  # the same code: the same key
    (pkg / "__pycache__").mkdir(exist_ok=True)
    (pkg / "__pycache__" / "x.pyc").write_bytes(b"compiled")
    (pkg / "notes.txt").write_text("not code")
    assert _digest_of(pkg, monkeypatch) == first  # byte code and other files do not count
    src = pkg / "align.py"
    src.write_text(src.read_text() + "\n# one comment more\n")
    edited = _digest_of(pkg, monkeypatch)
    assert edited != first
    (pkg / "thresholds.toml").write_text((pkg / "thresholds.toml").read_text() + "\n")
    assert _digest_of(pkg, monkeypatch) != edited  # the shipped tables count too


def test_processing_key_changes_with_the_code(monkeypatch):
    options = chain.ChainOptions()
    key = chain.processing_key("0" * 64, options)
    assert chain.processing_key("0" * 64, options) == key
    monkeypatch.setattr(step_options, "code_sha256", lambda: "another library")
    assert chain.processing_key("0" * 64, options) != key
