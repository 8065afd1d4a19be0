"""Argument checks of the command line that run before any heavy module is imported.

A mistake in an option (an effect's name or parameter, a ``--hidden`` spec, a missing folder,
an unpublished survey id) is refused here in one line, in well under half a second: these
checks import the standard library, ``pipeline.errors``, ``pipeline.effects`` (numpy) and
``pipeline.synth.hidden`` at most, never polars, duckdb, numba, scipy or Prefect. The full
checks still run later; these only make the common mistakes fast.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from pipeline.errors import TrackstiffError


def default_warehouse() -> Path:
    """``$TRACKSTIFF_WAREHOUSE``, else ``./warehouse`` (``pipeline.warehouse.default_warehouse``
    without importing duckdb for every ``--help``)."""
    return Path(os.environ.get("TRACKSTIFF_WAREHOUSE", "warehouse"))


def effects(value: str | None, modules: list[str] | None = None) -> list[str]:
    """``--effects`` as specs (``pipeline.effects.split_specs``), every name and parameter
    checked against the catalogue and the user modules (TrackstiffError, one line)."""
    from pipeline.effects import make_effects, split_specs

    specs = split_specs(value)
    make_effects(specs, tuple(modules or ()))
    return specs


def candidates(value: str | None) -> tuple[str, ...] | None:
    """``diagnose --candidates``: catalogue names only (no parameters: the diagnosis fits them)."""
    if not value:
        return None
    from pipeline.effects import available

    names = tuple(n.strip() for n in value.split(",") if n.strip())
    known = available()
    for n in names:
        if n not in known:
            raise TrackstiffError(f"--candidates: unknown effect {n!r} "
                                  f"(available: {', '.join(known)})")
    return names


def hidden(values: list[str] | None) -> tuple[list[str] | None, dict | None]:
    """``synth --hidden`` (repeatable) -> (effect names, their parameters by name), each in the
    ``--effects`` syntax or the older ``EFFECT=k=v`` one."""
    if not values:
        return None, None
    from pipeline.synth.hidden import parse_hidden

    try:
        specs = [parse_hidden(v) for v in values]
    except ValueError as exc:
        raise TrackstiffError(f"--hidden: {exc}") from None
    names = [name for name, _ in specs]
    if len(set(names)) < len(names):
        raise TrackstiffError(f"--hidden: an effect given twice ({', '.join(names)})")
    return names, {name: p for name, p in specs}


def folder(path: Path, what: str) -> Path:
    if not path.exists():
        raise TrackstiffError(f"{path}: no such {what}")
    if not path.is_dir():
        raise TrackstiffError(f"{path}: not a folder ({what} expected)")
    return path


def survey_folder(path: Path) -> Path:
    folder(path, "survey folder")
    if not (path / "survey.toml").is_file():
        raise TrackstiffError(f"{path}: not a survey folder (no survey.toml; docs/inputs.md)")
    return path


def output_file(path: Path) -> Path:
    if not path.parent.is_dir():
        raise TrackstiffError(f"{path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise TrackstiffError(f"{path}: is a folder, not a file")
    return path


def published(warehouse: Path, survey_id: str) -> None:
    """Refuse an unpublished survey id from ``manifest.json`` alone (no duckdb). Anything this
    reading does not understand is left to the full check that follows."""
    path = Path(warehouse) / "manifest.json"
    if not Path(warehouse).is_dir():
        raise TrackstiffError(f"no warehouse at {warehouse} (publish a survey with "
                              "`trackstiff run`, or give --warehouse)")
    try:
        surveys = json.loads(path.read_text())["surveys"]
        ids = sorted(surveys)
    except (OSError, ValueError, KeyError, TypeError):
        return
    if survey_id not in surveys:
        listed = ", ".join(ids[:10]) + (", ..." if len(ids) > 10 else "")
        raise TrackstiffError(f"survey {survey_id!r} is not published in {warehouse} "
                              f"(published: {listed or 'none'})")


def in_range(name: str, value: float, lo: float, hi: float | None = None) -> None:
    if not (value >= lo and (hi is None or value <= hi)):
        bound = f"{lo:g} to {hi:g}" if hi is not None else f"at least {lo:g}"
        raise TrackstiffError(f"{name} {value:g}: choose {bound}")


def effects_epilog(synth: bool = False) -> str:
    """The effects' names, where they act and their parameters (unit, default, bounds), for
    ``--help``; ``synth``: the hidden effects of ``trackstiff synth`` instead."""
    if synth:
        from pipeline.synth.hidden import ALL_EFFECTS, CATALOGUE_NAMES, PARAMS

        lines = ["hidden effects (--hidden NAME[:key=value,...]; docs/synth.md):"]
        for name in ALL_EFFECTS:
            alias = {v: k for k, v in CATALOGUE_NAMES.get(name, {}).items()}
            ps = ", ".join(f"{alias.get(k, k)} ({unit}, {lo:g}-{hi:g})"
                           for k, (unit, lo, hi, _) in PARAMS[name].items())
            lines.append(f"  {name:<17} {ps or 'no parameters'}")
        return "\n".join(lines) + "\n"
    import textwrap

    from pipeline.effects import available

    lines = ["effects (--effects NAME[:key=value,...],...; docs/physics.md):"]
    for name, cls in available().items():
        ps = ", ".join(f"{p.name} = {p.default:g}{(' ' + p.unit) if p.unit else ''} "
                       f"in [{p.bounds[0]:g}, {p.bounds[1]:g}]" for p in cls.params)
        text = (f"{name}: {cls.description} (acts on {' and '.join(cls.acts_on)})"
                + (f"; {ps}" if ps else "; no parameters"))
        lines.append(textwrap.fill(text, 79, initial_indent="  ", subsequent_indent="      "))
    return "\n".join(lines) + "\n"


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) and, where asked, the effects listed in --help."""

    def __init__(self, *args, effects_help: str | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.effects_help = effects_help  # None, "effects" or "synth"

    def format_help(self) -> str:
        text = super().format_help()
        if self.effects_help:
            text += "\n" + effects_epilog(synth=self.effects_help == "synth")
        return text

    def error(self, message: str) -> None:  # argparse's usage block, in one line
        sys.stderr.write(f"{self.prog}: {message} (see {self.prog} --help)\n")
        sys.exit(2)
