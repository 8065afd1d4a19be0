"""The anomaly kinds' contract (``pipeline.anomalies.thresholds``): one module a kind, named as
its section of thresholds.toml, declaring what the routes and the thresholds loader use. A new
kind is one module and one section; these checks say what the module must hold."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import tomllib
from dataclasses import fields

import pytest

import pipeline.anomalies as anomalies
from pipeline.anomalies.thresholds import DEFAULT_THRESHOLDS, FEATURE, Threshold, kinds

KINDS = kinds()


def test_the_kinds_are_the_sections_of_thresholds_toml_in_order():
    sections = [s for s in tomllib.loads(DEFAULT_THRESHOLDS.read_text()) if s != FEATURE]
    assert [k.KIND for k in KINDS] == sections
    declaring = {m.name for m in pkgutil.iter_modules(anomalies.__path__)
                 if hasattr(importlib.import_module(f"pipeline.anomalies.{m.name}"), "KIND")}
    assert declaring == set(sections)  # no kind module left out of the file


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.KIND)
def test_a_kind_module_declares_what_the_routes_and_the_loader_use(kind):
    assert kind.__name__ == f"pipeline.anomalies.{kind.KIND}"
    assert kind.ROUTE in ("stiffness", "loads") and kind.UNIT in ("MPa", "ratio", "u/u_local", "kN")
    limits = getattr(anomalies.load_thresholds(), kind.KIND)
    assert isinstance(limits, kind.Limits)
    for f in fields(kind.Limits):  # every entry with the unit the file must give it in
        assert f.metadata["unit"] == getattr(limits, f.name).unit
        assert isinstance(getattr(limits, f.name), Threshold)
    medium, high = kind.severity(limits)
    assert isinstance(medium, float) and isinstance(high, float)
    assert all(ok for ok, _ in limits.checks()) and min(limits.lengths(), default=0) >= 0
    params = {"stiffness": ["bins", "samples", "th", "chunk_rows"],
              "loads": ["measured", "constant", "th"]}[kind.ROUTE]
    assert list(inspect.signature(kind.detect).parameters) == params
    assert list(inspect.signature(kind.detect_polars).parameters) == params[:3]
