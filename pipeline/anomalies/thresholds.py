"""Thresholds of the anomaly tables: ``pipeline/thresholds.toml`` read and checked.

Every entry is ``{value, unit, source}``. Each anomaly kind is one module of this package,
named as its section of the shipped thresholds.toml: the sections of that file, in its order,
are the kinds (:func:`kinds`). A kind module declares ``KIND`` (its section), ``UNIT`` (of its
rows' value and threshold), ``ROUTE`` (``"stiffness"`` or ``"loads"``: which read it shares),
``Limits`` (a frozen dataclass of :class:`Threshold` fields, each with its unit, see
:func:`entry`, with ``checks()`` and ``lengths()``), ``severity(limits)`` and the detectors
``detect`` and ``detect_polars`` (``pipeline.anomalies.routes`` calls them). A new kind is one
module and its section in thresholds.toml.
"""

from __future__ import annotations

import functools
import importlib
import tomllib
from dataclasses import dataclass, field, fields, make_dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from pipeline.errors import SurveyError

DEFAULT_THRESHOLDS = Path(__file__).resolve().parent.parent / "thresholds.toml"
FEATURE = "feature"  # the one section that is not a kind: how far a feature is named


@dataclass(frozen=True)
class Threshold:
    """One number of thresholds.toml: ``value`` in ``unit``, and where it comes from."""

    value: float
    unit: str
    source: str


def entry(unit: str):
    """A ``Limits`` field: a :class:`Threshold` that thresholds.toml must give in ``unit`` (a
    file that changes a unit is refused, not reinterpreted)."""
    return field(metadata={"unit": unit})


@dataclass(frozen=True)
class FeatureReach:
    """[feature]: how far from a stretch a feature is named, and what counts as equally near."""

    reach: Threshold = entry("m")
    tie: Threshold = entry("m")

    def checks(self) -> list[tuple[bool, str]]:
        return []

    def lengths(self) -> list[float]:
        return [self.reach.value, self.tie.value]


@functools.cache
def kinds() -> tuple[ModuleType, ...]:
    """The anomaly kind modules, in the order of the shipped thresholds.toml's sections."""
    names = [s for s in tomllib.loads(DEFAULT_THRESHOLDS.read_text()) if s != FEATURE]
    return tuple(importlib.import_module(f"pipeline.anomalies.{name}") for name in names)


@functools.cache
def thresholds_class() -> type:
    """``Thresholds``: a frozen dataclass with one field per kind (its ``Limits``), then
    ``feature``; made from the kinds, so that a new kind needs no edit here."""
    cls = make_dataclass(
        "Thresholds", [(k.KIND, k.Limits) for k in kinds()] + [(FEATURE, FeatureReach)],
        frozen=True)
    cls.__module__ = __name__  # found again by name (pickle, reprs): see __getattr__
    cls.__doc__ = "Every threshold and detector length of the anomaly tables (load_thresholds)."
    return cls


def __getattr__(name: str):
    if name == "Thresholds":  # made on first use (importing the kinds imports this module)
        return thresholds_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load_thresholds(path: str | Path | None = None):
    """Read thresholds.toml (default: the one shipped in ``pipeline/``) into ``Thresholds``.

    Each entry is ``{value, unit, source}``; a missing or unknown entry, a unit other than the
    expected one, a non-numeric value or an empty source raises ``SurveyError`` (one line).
    """
    path = Path(path) if path is not None else DEFAULT_THRESHOLDS
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SurveyError(path, "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise SurveyError(path, f"not valid TOML: {exc}") from None
    cls = thresholds_class()
    types = {f.name: f.type for f in fields(cls)}
    unknown = sorted(set(doc) - set(types))
    if unknown:
        raise SurveyError(path, f"unknown section [{unknown[0]}]")
    sections = {}
    for name, limits in types.items():
        table = doc.get(name)
        if not isinstance(table, dict):
            raise SurveyError(path, f"section [{name}] missing")
        sections[name] = limits(**_read_section(path, name, table, limits))
    th = cls(**sections)
    _check_order(path, th)
    return th


def _read_section(path: Path, name: str, table: dict, limits: type) -> dict[str, Threshold]:
    units = {f.name: f.metadata["unit"] for f in fields(limits)}
    extra = sorted(set(table) - set(units))
    if extra:
        raise SurveyError(path, f"[{name}] unknown entry {extra[0]!r}")
    out = {}
    for key, unit in units.items():
        entry = table.get(key)
        where = f"[{name}] {key}"
        if not isinstance(entry, dict):
            raise SurveyError(path, f"{where} missing (expected {{ value, unit, source }})")
        value = entry.get("value")
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not np.isfinite(value):
            raise SurveyError(path, f"{where}: value must be a finite number")
        if entry.get("unit") != unit:
            raise SurveyError(path, f"{where}: unit must be {unit!r}, not {entry.get('unit')!r}")
        source = entry.get("source")
        if not isinstance(source, str) or not source.strip():
            raise SurveyError(path, f"{where}: source (citation or rationale) is empty")
        out[key] = Threshold(float(value), unit, source.strip())
    return out



def _check_order(path: Path, th) -> None:
    """Severity cut points must lie past the threshold, in order; lengths positive."""
    sections = [getattr(th, f.name) for f in fields(th)]
    checks = [c for s in sections for c in s.checks()]
    checks.append((min(v for s in sections for v in s.lengths()) >= 0,
                   "lengths must not be negative"))
    for ok, what in checks:
        if not ok:
            raise SurveyError(path, f"inconsistent thresholds: need {what}")
